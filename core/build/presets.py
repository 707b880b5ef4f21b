"""The full pipeline config: every stage's documented DEFAULT_CONFIG, and named presets.

- ``paper``: the paper's method as published: exhaustive two-stage matching of every
  (2D, 3D) pair (coarse tree over the N2 x N3 product, forest on survivors), confidence
  > 0.5, two-way best matches, MLESAC + P3P, refinement.
- ``fast`` (service default): a shortlist of candidate 3D keypoints per query keypoint in
  front of the same Descriptor-Matcher, a smaller forest trained with hard negatives.
- ``demo``: ``fast`` with fixed matcher hyper-parameters (no grid search), for the demo map.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from core.build import defaults as build
from core.config import merge_config, overlay
from core.errors import InvalidInputError
from core.features import defaults as features
from core.io import defaults as io
from core.matching import defaults as matching
from core.pose import defaults as pose
from core.query import config as query

STAGE_DEFAULTS: dict[str, dict[str, Any]] = {
    "cloud": io.CLOUD,
    "features2d": features.FEATURES2D,
    "features3d": features.FEATURES3D,
    "trainingset": matching.TRAININGSET,
    "matcher": matching.MATCHER,
    "candidates": matching.CANDIDATES,
    "pose": pose.POSE,
    "lift": build.LIFT,
    "refine": pose.REFINE,
    "calibrate": build.CALIBRATE,
    "localize": query.DEFAULT_CONFIG,
}

# JSON Schema of the option values each stage's own check refuses when a config is built
# (build_config); POST /maps declares them (app.schemas.config_schema)
STAGE_SCHEMAS: dict[str, dict[str, Any]] = {
    "localize": query.SCHEMA, "cloud": io.SCHEMA, "matcher": matching.MATCHER_SCHEMA}

# 3D-SIFT tuned on the 7-Scenes kitchen (Kinect colour): a lower contrast threshold and no
# edge / border rejection give ~10k keypoints there instead of ~3k (measured).
_DENSE_SIFT3D = {"sift3d": {"min_contrast": 0.003, "edge_ratio": 0.0, "max_border_offset": 10.0}}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "features3d": _DENSE_SIFT3D,
        "matcher": {"fine": {"n_trees": [30, 60], "max_splits": [4095, 16383],
                             "positive_weight": [1.0]}},
    },
    "fast": {
        "features3d": _DENSE_SIFT3D,
        "trainingset": {"hard_negatives_per_positive": 2},
        # successive halving over the same grid (core.matching.search): on the 7-Scenes dev,
        # mirrored and validation scenes it picks the grid's points (matcher.npz bitwise the
        # same) with the search 3.8x shorter (47-52 s vs 180-348 s, measured)
        # the coarse tree binned (core.matching.binned): on the 7-Scenes every-5th scene's
        # rows 5.7 s instead of 25 s per fit, validation F2 0.561 vs 0.559 (measured)
        # the forest binned too (core.matching.binnedforest): on those rows 30 trees of 8,191
        # splits in 5-6 s instead of 22 s, validation F0.5 0.693 vs 0.687 (measured)
        "matcher": {
            "search": "halving",
            "coarse": {"builder": "binned"},
            "fine": {"n_trees": [30], "max_splits": [2047, 8191], "positive_weight": [1.0, 2.0],
                     "builder": "binned"},
        },
        # every training descriptor of each 3D keypoint in the shortlist index (median 17, at
        # most 318 per keypoint on 7-Scenes redkitchen) rather than 6: more true matches reach
        # the forest; ef_search 24: HNSW recall@8 0.95 of exact search on that 168k-entry
        # index (16: 0.92, 32: 0.96), accuracy as with 48 (measured)
        "candidates": {"enabled": True, "ef_search": 24, "max_per_keypoint": 0},
        # Guided-MLESAC by the forest's match probability, at most 2,500 samples: measured on
        # the 7-Scenes development queries, pose p95 104 -> 47 ms at the same accuracy.
        # threshold 15 px (at the 512-px query scale): Kinect colour frames carry several
        # pixels of colour-depth registration and reference-pose error (README), and the
        # wider band lets the robust refinement use more of the correct matches; measured on
        # 140 development queries, median position 4.02 -> 3.54 cm over 8 px (12 px: 3.69,
        # 18 px: 3.64, 22 px: 3.75)
        "pose": {"sampling": "guided", "max_iterations": 2500, "threshold_px": 15.0},
        # SIFT on queries scaled to 512 px (K follows): measured on the 7-Scenes development
        # queries, latency -20 % at the same accuracy (fewer, steadier keypoints)
        # queries resampled to the map's own pixel size (zoomed, cropped, other-resolution
        # photos): chosen on the validation split, docs/benchmarks/cameras.md
        "localize": {"max_image_side": 512, "match_scale": "map"},
        # guided refinement around the pose (core.pose.refine), beyond the paper: one 2D offset
        # per training view, 16 views, 5 px. Chosen on validation splits held out of the report
        # splits: realistic synthetic room seed 11 (median 0.90 cm / 0.25 deg without it, 1.83 /
        # 0.35 plain, 0.49 / 0.15 so) and 7-Scenes frames 455-549 / 3 of a map of frames 0-449
        # (3.07 cm / 0.79 deg without it, 3.86 / 1.79 plain, 3.47 / 1.27 so, against ICP
        # references: there it does not help; README)
        "refine": {"enabled": True, "view_offsets": True, "views": 16, "threshold_px": 5.0},
        # calibrated confidence and success gating (core.build.calibrate), beyond the paper
        "calibrate": {"enabled": True},
    },
}
# The embedded demo map (`make serve`, the Docker image): the fast preset with its matcher
# hyper-parameters fixed to the values its grid search picks on 7-Scenes, so that the first
# start builds in a few minutes instead of running the whole grid.
PRESETS["demo"] = overlay(PRESETS["fast"], {"matcher": {
    "coarse": {"max_splits": [1023], "positive_weight": [16.0], "builder": "binned"},
    "fine": {"n_trees": [30], "max_splits": [8191], "positive_weight": [2.0],
             "builder": "binned"}}})


def build_config(preset: str = "paper", overrides: Mapping[str, Any] | None = None
                 ) -> dict[str, Any]:
    """Defaults of every stage, then the preset, then ``overrides`` (unknown keys and
    unusable values, e.g. localize.min_probability < 0.5, raise)."""
    if preset not in PRESETS:
        raise InvalidInputError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    cfg = merge_config(STAGE_DEFAULTS, PRESETS[preset], "preset")
    cfg = merge_config(cfg, overrides, "config")
    query.check_config(cfg["localize"])
    io.check_config(cfg["cloud"])
    matching.check_matcher_config(cfg["matcher"])
    return cfg
