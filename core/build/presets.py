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
    "views": build.VIEWS,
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

# 3D-SIFT tuned on the 7-Scenes kitchen (Kinect colour): ~10k keypoints there instead of ~3k
_DENSE_SIFT3D = {"sift3d": {"min_contrast": 0.003, "edge_ratio": 0.0, "max_border_offset": 10.0}}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "features3d": _DENSE_SIFT3D,
        "matcher": {"fine": {"n_trees": [30, 60], "max_splits": [4095, 16383],
                             "positive_weight": [1.0]}},
    },
    # every value below was measured against the alternatives, on validation splits where
    # chosen: docs/decisions/0018 (matcher), 0015 (shortlist, pose, query scale), 0011 (512 px),
    # 0007 / 0008 (refinement), docs/benchmarks/cameras.md (match_scale)
    "fast": {
        "features3d": _DENSE_SIFT3D,
        "trainingset": {"hard_negatives_per_positive": 2},
        # successive halving over the same grid; the coarse tree and the forest binned
        "matcher": {
            "search": "halving",
            "coarse": {"builder": "binned"},
            "fine": {"n_trees": [30], "max_splits": [2047, 8191], "positive_weight": [1.0, 2.0],
                     "builder": "binned"},
        },
        # every training descriptor of each 3D keypoint in the shortlist index
        "candidates": {"enabled": True, "ef_search": 24, "max_per_keypoint": 0},
        # Guided-MLESAC by the forest's match probability; 15 px at the 512-px query scale
        "pose": {"sampling": "guided", "max_iterations": 2500, "threshold_px": 15.0},
        # SIFT on queries scaled to 512 px, resampled to the map's own pixel size
        "localize": {"max_image_side": 512, "match_scale": "map"},
        # the guided refinement (core.pose.refine), beyond the paper
        "refine": {"enabled": True, "view_offsets": True, "views": 16, "threshold_px": 5.0},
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
