"""Query-time options of core.query.localize (kept apart so presets import no heavy code)."""

import math
from collections.abc import Mapping
from typing import Any

from core.config import merge_config
from core.errors import InvalidInputError, MapFormatError
from core.features.defaults import FEATURES2D
from core.matching.defaults import CANDIDATES, MATCHER_CUT
from core.pose.defaults import POSE, REFINE, RETIRED

DEFAULT_CONFIG: dict[str, Any] = {
    "min_probability": 0.5,   # forest confidence a match must exceed (paper: 0.5; >= 0.5)
    "two_way": True,          # keep only two-way best matches (paper)
    "coarse_on_candidates": True,  # run the coarse tree on shortlisted pairs too
    "max_image_side": 0,      # downscale larger queries before SIFT (0 = never); K follows
    # "image": queries resampled by max_image_side alone; "map": to the map's own pixel size
    # (its training focal length), so zoomed / cropped / other-resolution photos are matched
    # at the scale the matcher learned (core.query.localize.query_scale)
    "match_scale": "image",
    "max_upscale": 2.0,       # "map": enlarge at most this much (longer side max_image_side x it)
    "min_image_side": 256,    # "map": the longer side not below this (px; nor above the input's)
    # intrinsics "approximate": relative sigma of the prior on the sent focal length
    "focal_prior_sigma": 0.1,
    "estimate_k1": True,      # intrinsics approximate / unknown: estimate radial k1 too
    "k1_prior_sigma": 0.1,    # sigma of the zero-mean prior on k1
    # intrinsics approximate / unknown: sigma of the prior on the principal point around the
    # sent one (or the centre), relative to the longer image side; 0 = held as sent (chosen
    # on the validation split: docs/benchmarks/cameras.md)
    "principal_prior_sigma": 0.0,
    # a principal point the matches move farther than this (relative to the longer side, and
    # 4 sigma) from the sent one: a warning and no success (a rotated photo sent with the
    # stored pixels' cx, cy); 0 = off
    "principal_tolerance": 0.08,
    # intrinsics "exact": a pose whose matches fit a focal length more than this far
    # (relative, and 4 sigma) from the sent one is not a success, with a warning (0 = off)
    "focal_tolerance": 0.04,
    # ... nor one whose matches fit a radial distortion k1 this far (and 4 sigma) from the
    # map's own images' (a strong lens distortion the request did not send; 0 = off)
    "k1_tolerance": 0.15,
    # confidence a pose needs to be a success; None = the map's calibrated threshold
    # (core.build.calibrate), or 0.5 for maps without a calibration
    "min_confidence": None,
    # with a pose prior (core.pose.prior): 3D keypoints farther than this from the prior's ball are
    # not matched (metres; the range at which a camera still finds keypoints)
    "prior_max_distance_m": 10.0,
}

# the bounds check_config enforces on the camera options (SCHEMA declares the same)
CAMERA_BOUNDS: dict[str, tuple[float, float]] = {
    "max_upscale": (1.0, 8.0), "focal_prior_sigma": (1e-4, 10.0), "k1_prior_sigma": (1e-4, 10.0),
    "focal_tolerance": (0.0, 1.0), "k1_tolerance": (0.0, 1.0),
    "principal_prior_sigma": (0.0, 1.0),
    "principal_tolerance": (0.0, 1.0)}
MIN_IMAGE_SIDE_BOUNDS = (16, 100_000)
MATCH_SCALES = ("image", "map")



# JSON Schema of what check_config refuses, per option (the POST /maps config schema shows it)
SCHEMA: dict[str, Any] = {
    "min_probability": {"type": "number", "minimum": MATCHER_CUT, "exclusiveMaximum": 1.0},
    "min_confidence": {"anyOf": [{"type": "number", "minimum": 0.0, "maximum": 1.0},
                                 {"type": "null"}]},
    "prior_max_distance_m": {"type": "number", "exclusiveMinimum": 0.0},
    "match_scale": {"enum": list(MATCH_SCALES)}, "estimate_k1": {"type": "boolean"},
    "min_image_side": {"type": "integer", "minimum": MIN_IMAGE_SIDE_BOUNDS[0],
                       "maximum": MIN_IMAGE_SIDE_BOUNDS[1]},
    **{k: {"type": "number", "minimum": lo, "maximum": hi}
       for k, (lo, hi) in CAMERA_BOUNDS.items()},
}


def check_config(config: Mapping[str, Any], where: str = "config.localize") -> None:
    """Raise InvalidInputError for options of a merged localize config that cannot work."""
    v = config["min_probability"]
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or not MATCHER_CUT <= v < 1.0:
        raise InvalidInputError(
            f"{where}.min_probability must be a number in [{MATCHER_CUT}, 1), got {v!r}: the "
            f"matcher only keeps pairs whose forest probability exceeds {MATCHER_CUT} (its "
            f"trees stop scoring a pair once it cannot), so a lower threshold would have no "
            f"effect", field=f"{where}.min_probability")
    d = config["prior_max_distance_m"]
    if isinstance(d, bool) or not isinstance(d, int | float) or not d > 0:
        raise InvalidInputError(f"{where}.prior_max_distance_m must be a positive number, "
                                f"got {d!r}", field=f"{where}.prior_max_distance_m")
    if config["match_scale"] not in MATCH_SCALES:
        raise InvalidInputError(f"{where}.match_scale must be 'image' or 'map', got "
                                f"{config['match_scale']!r}", field=f"{where}.match_scale")
    for key, (low, high) in CAMERA_BOUNDS.items():
        v = config[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not low <= v <= high:
            raise InvalidInputError(f"{where}.{key} must be a number in [{low:g}, {high:g}], "
                                    f"got {v!r}", field=f"{where}.{key}")
    v = config["min_image_side"]
    lo, hi = MIN_IMAGE_SIDE_BOUNDS
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise InvalidInputError(f"{where}.min_image_side must be an integer in [{lo}, {hi}], "
                                f"got {v!r}", field=f"{where}.min_image_side")
    if not isinstance(config["estimate_k1"], bool):
        raise InvalidInputError(f"{where}.estimate_k1 must be true or false",
                                field=f"{where}.estimate_k1")
    c = config["min_confidence"]
    if c is not None and (isinstance(c, bool) or not isinstance(c, int | float)
                          or not 0.0 <= c <= 1.0):
        raise InvalidInputError(f"{where}.min_confidence must be null or a number in [0, 1], "
                                f"got {c!r}", field=f"{where}.min_confidence")


def map_config(stored: Mapping[str, Any]) -> dict[str, Any]:
    """The config a query on a map runs with: the map's build options (``Map.config``, as
    map.json stores them) with the query-time stages' current defaults filling in options
    added since the map was built. MapFormatError for a stored config those stages cannot use.
    """
    cfg = dict(stored)
    for stage, keys in RETIRED.items():
        if isinstance(cfg.get(stage), Mapping):
            cfg[stage] = {k: v for k, v in cfg[stage].items() if k not in keys}
    stages = {"features2d": FEATURES2D, "candidates": CANDIDATES, "pose": POSE,
              "refine": REFINE, "localize": DEFAULT_CONFIG}
    try:
        for stage, defaults in stages.items():
            cfg[stage] = merge_config(defaults, cfg.get(stage), f"map config.{stage}")
        check_config(cfg["localize"], "map config.localize")
    except (InvalidInputError, TypeError, AttributeError) as e:
        raise MapFormatError(f"map config is invalid: {e}") from e
    return cfg
