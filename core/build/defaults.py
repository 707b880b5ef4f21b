"""The build-only stages' documented default options: lifting training keypoints
(core.build.lift) and calibrating the confidence (core.build.calibrate); plain data.
"""

from typing import Any

# core.build.lift
LIFT: dict[str, Any] = {
    "window_px": 5,        # block around a keypoint whose z-buffer depths are read (odd)
    "front_rel": 0.03,     # depths within 3 % of the nearest one form the front surface
    "edge_rel": 0.09,      # block median this far (relative) behind the front: depth edge, skip
    "min_support": 3,      # front-surface pixels needed in the block
    "correct_poses": False,  # re-estimate each view's pose from its training pairs first
    "max_correction_m": 0.05,    # ... a larger correction is refused (written pose kept)
    "max_correction_deg": 2.0,
}


# core.build.calibrate
CALIBRATE: dict[str, Any] = {
    "enabled": False,          # paper preset: the heuristic confidence (queries cost ~20 s there)
    "holdout_fraction": 0.2,   # training images held out of the fold map
    "min_holdout": 4,
    "max_holdout": 30,
    "holdout_blocks": 3,       # the held-out images form this many runs of consecutive images
    # training views nearer a held-out image than this (centre distance in m + 1 m per radian
    # between optical axes) are left out of the fold map too (not localized): a query is
    # rarely taken where a training image was (0 = off; at most max_gap_fraction of the views).
    # Off: at 0.3 the fold map is so much weaker that the threshold refuses correct queries
    # (docs/decisions/0012)
    "holdout_gap_m": 0.0,
    "max_gap_fraction": 0.3,   # share of the training images the gap may leave out, at most
    "fit_max_samples": 200_000,  # rows of the fold matcher's fit
    "crops_per_image": 3,
    "crop_fraction": [0.3, 0.6],  # crop side / image side, uniform in this range
    "degraded_per_image": 3,
    "degrade_blur_px": [1.5, 3.0],  # Gaussian blur sd range of a degraded copy, pixels
    "degrade_exposure": [0.45, 0.8],  # its brightness gain range
    "occluded_per_image": 3,
    "occlude_fraction": [0.4, 0.7],  # share of the image's area an occluder covers
    "shuffles_per_image": 1,
    # other cameras than the scan's: a zoomed view (a crop of 1 / m of the side resampled to
    # the full size) and the whole view sent with a focal length off by a relative error.
    # Off: their wrong poses look like good ones to every evidence measured, and the threshold
    # they set refuses most correct queries (docs/decisions/0024)
    "zoomed_per_image": 0,
    "zoom_magnification": [1.3, 2.5],
    "misreported_per_image": 0,
    "focal_error": [0.02, 0.12],
    "tiles": 8,                # shuffle grid: tiles x tiles blocks
    "foreign_images": 40,      # synthetic rooms of other seeds, 10 views per room
    # the pose stage's min_inliers while calibrating: below the query's (12), so that weakly
    # supported (mostly wrong) poses are seen and the model learns where evidence runs out
    "min_inliers": 6,
    "regularization": 1.0,     # C of the logistic regression (inverse strength)
    "max_false_success": 0.01,  # success threshold: share of wrong poses among successes
    "seed": 0,
}


# core.build.viewcheck: do the training poses agree with the cloud? Checked right after the
# cloud is loaded, before any expensive stage. Each view's photo is compared with the cloud
# rendered at its pose (colour normalised cross-correlation at agreement_size pixels or half
# of it, the better: a coarse cloud's colours are smooth). A correct pose scored 0.21-0.9 on
# the 7-Scenes kitchen, the demo and realistic rooms, a pose of another view or rolled 90 deg
# -0.3-0.3, median about 0.
VIEWS: dict[str, Any] = {
    "check": True,
    "min_agreement": 0.15,     # a view whose photo agrees less with the cloud is weak
    "min_coverage": 0.2,       # ... or whose rendering covers less of its image
    "allow_weak": False,       # True: the map is built without the weak views (map.json lists them)
    "agreement_size": [40, 30],  # width, height of the comparison, pixels
    "max_points": 200_000,     # cloud points rendered (a fixed random subset)
}
