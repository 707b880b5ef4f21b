"""The pose stages' documented default options: the robust estimate (core.pose.estimate) and
the guided refinement (core.pose.refine); plain data.
"""

from typing import Any

# core.pose.estimate
POSE: dict[str, Any] = {
    "method": "mlesac",  # "mlesac" (paper: MLESAC + P3P) | "poselib" (LO-RANSAC) | "magsac"
    "threshold_px": 8.0,  # inlier threshold on reprojection error, px; MLESAC sigma = thr/2.448
    "max_iterations": 10000,  # cap on minimal samples drawn
    "min_iterations": 100,  # minimal samples drawn at least (before adaptive stop)
    "confidence": 0.9999,  # probability of drawing one all-inlier sample (adaptive stop)
    "sampling": "uniform",  # MLESAC samples: "uniform" (paper) | "guided" (by match prior)
    "guided_floor": 0.01,  # guided: weight = max(prior - 0.5, 0) + floor
    # "lm": robust Levenberg-Marquardt (PoseLib's refine_absolute_pose, Huber) on the inliers
    # + inlier re-selection, repeated | "none"
    "refine": "lm",
    "min_inliers": 12,  # fewer inliers => no pose (None)
    "seed": 0,  # RNG seed for the sampler (all methods)
}


# core.pose.refine
REFINE: dict[str, Any] = {
    "enabled": False,        # off in the paper preset (the method as published)
    "views": 8,              # training views whose lifted keypoints are matched
    "max_view_angle_deg": 50.0,  # optical axes at most this far from the coarse pose's
    "angle_weight_m": 1.0,   # view distance = centre distance + this many m per rad of axis angle
    "radius_px": 12.0,       # search radius around each projection under the coarse pose, px
    "neighbours": 16,        # lifted projections considered per query keypoint (nearest first)
    "ratio": 0.85,           # best / second-best descriptor distance (second from elsewhere)
    "distinct_m": 0.03,      # lifted points closer than this are the same place (no ratio test)
    "max_descriptor_distance": 0.8,  # L2 distance of unit SIFT descriptors, at most
    "threshold_px": 3.0,     # inlier threshold of the refined pose, px
    "max_iterations": 1000,  # LO-RANSAC samples at most
    "min_inliers": 20,       # fewer guided inliers: keep the coarse pose
    "view_offsets": False,   # solve the pose with one 2D offset per training view (zero-sum)
    # > 0: the final solve also fits the learned matches within their threshold of the
    # RANSAC pose (no view offset: they come from the cloud, not from a training pose), each
    # weighted this much against a guided match (0 = the guided matches alone; measured:
    # docs/decisions/0006)
    "learned_weight": 0.0,
    "seed": 0,
}


# Options that existed once and were retired (never set by a preset, a test or a user we know
# of: issue 34); maps built with them still load (core.query.config.map_config drops them)
RETIRED: dict[str, tuple[str, ...]] = {
    "refine": ("rounds", "learned_threshold_px", "max_view_offset_px")}
