"""The matching stages' documented default options: the training set
(core.matching.trainingset), the Descriptor-Matcher (core.matching.matcher) and the
candidate shortlist (core.matching.candidates); plain data.
"""

from collections.abc import Mapping
from typing import Any

from core.errors import InvalidInputError

MAX_BINS = 65_536     # matcher.fine.bins at most (check_matcher_config)
# The Descriptor-Matcher's decision (paper: confidence 0.5): the coarse tree passes a pair whose
# probability exceeds it, and the forest scores a pair with an early exit at it (a pair leaves
# the forest once its mean can no longer exceed the cut; core.matching.treekernels) and keeps
# p > MATCHER_CUT. A lower localize.min_probability would keep nothing more (refused).
MATCHER_CUT = 0.5

# core.matching.trainingset
TRAININGSET: dict[str, Any] = {
    "alpha_px": 5.0,              # max 2D distance of a positive pair (paper: 5 px)
    "beta_m": 0.5,                # negatives: min distance between 3D keypoints (paper: 0.5)
    "gamma": 0.3,                 # negatives: min L2 distance of 3D descriptors (paper: 0.3)
    "tau_px": 7,                  # Depth Block Filtering block size, pixels (odd)
    "phi_m": 0.05,                # DBF depth tolerance beyond the block's nearest depth, metres
    "negatives_per_positive": 4,  # random negatives drawn per positive
    "hard_negatives_per_positive": 0,  # extra negatives from nearest 2D-descriptor neighbours
    "seed": 0,
}


# core.matching.matcher
MATCHER: dict[str, Any] = {
    "val_fraction": 0.2,           # the paper's 8:2 split for the grid search
    "grid_max_samples": 120_000,   # rows used for the grid search (subsampled, stratified)
    "fit_max_samples": 600_000,    # rows used for the final fit on all data (cap for memory)
    # "grid": every grid point fitted on the 8:2 split; "halving": successive halving over the
    # same grid and split, one fit per positive weight scoring every size (core.matching.search)
    "search": "grid",
    "halving": {"eta": 3, "min_rows": 10_000},  # keep 1/eta per rung; at least min_rows rows
    "coarse": {
        "max_splits": [255, 1023, 4095],      # grid: max splits (leaves - 1)
        "positive_weight": [1.0, 4.0, 16.0],  # grid: cost of missing a positive
        # "exact": scikit-learn's tree (the paper's); "binned": the same best-first Gini tree
        # over <= 255 quantile thresholds per feature (core.matching.binned), 4-5x faster
        "builder": "exact",
    },
    "fine": {
        "n_trees": [50, 100],
        "max_splits": [4095, 16383],
        "positive_weight": [0.5, 1.0],
        "max_features": "sqrt",
        "min_samples_leaf": 1,
        # "exact": scikit-learn's random forest (the paper's); "binned": the same forest over
        # <= 255 thresholds per feature (core.matching.binnedforest), 4-8x faster
        "builder": "exact",
        # binned builder: codes per feature of the image descriptor's columns and of the scan
        # descriptor's (each 2-65,536; over 256 the codes take two bytes)
        "bins": [256, 256],
    },
    "n_jobs": -1,
    "seed": 0,
}


# core.matching.candidates
CANDIDATES: dict[str, Any] = {
    "enabled": False,          # paper preset: no shortlist (exhaustive product matching)
    "k": 8,                    # nearest training descriptors per query keypoint
    "max_per_keypoint": 6,     # training descriptors kept per 3D keypoint (0 = all)
    "index": "hnsw",           # "hnsw" (faiss IndexHNSWFlat) or "flat" (exact)
    "hnsw_m": 32,
    "ef_construction": 80,
    "ef_search": 48,
    "seed": 0,
}


SEARCHES = ("grid", "halving")
# matcher.coarse.builder (core.matching.binned), matcher.fine.builder (.binnedforest)
BUILDERS = ("exact", "binned")


def check_matcher_config(cfg: Mapping[str, Any]) -> None:
    """Raise InvalidInputError unless ``matcher.search``, ``matcher.halving`` and
    ``matcher.coarse.builder`` / ``matcher.fine.builder`` are usable."""
    if cfg.get("search") not in SEARCHES:
        raise InvalidInputError(f"matcher.search must be one of {list(SEARCHES)}, "
                                f"got {cfg.get('search')!r}")
    for stage in ("coarse", "fine"):
        builder = cfg.get(stage, {}).get("builder", "exact")
        if builder not in BUILDERS:
            raise InvalidInputError(f"matcher.{stage}.builder must be one of "
                                    f"{list(BUILDERS)}, got {builder!r}")
    bins = cfg.get("fine", {}).get("bins", [256, 256])
    if not (isinstance(bins, list | tuple) and len(bins) == 2 and all(
            not isinstance(b, bool) and isinstance(b, int | float) and float(b).is_integer()
            and 2 <= b <= MAX_BINS for b in bins)):
        raise InvalidInputError(f"matcher.fine.bins must be two integers in [2, {MAX_BINS}] "
                                f"(codes per image / scan descriptor feature), got {bins!r}")
    h = cfg.get("halving", {})
    for key, lo in (("eta", 2), ("min_rows", 1)):
        v = h.get(key)
        integral = isinstance(v, int) or (isinstance(v, float) and v.is_integer())  # JSON 2.0
        if isinstance(v, bool) or not integral or v < lo:
            raise InvalidInputError(f"matcher.halving.{key} must be an integer >= {lo}, "
                                    f"got {v!r}")


# JSON Schema of what check_matcher_config refuses (the POST /maps config schema shows it)
MATCHER_SCHEMA: dict[str, Any] = {
    "search": {"enum": list(SEARCHES)},
    "halving": {"type": "object", "additionalProperties": False, "properties": {
        "eta": {"type": "integer", "minimum": 2}, "min_rows": {"type": "integer", "minimum": 1}}},
    "coarse": {"properties": {"builder": {"enum": list(BUILDERS)}}},
    "fine": {"properties": {"builder": {"enum": list(BUILDERS)}, "bins": {
        "type": "array", "minItems": 2, "maxItems": 2,
        "items": {"type": "integer", "minimum": 2, "maximum": MAX_BINS}}}},
}
