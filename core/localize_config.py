"""Query-time options of core.localize (kept apart so presets import no heavy code)."""

from typing import Any

DEFAULT_CONFIG: dict[str, Any] = {
    "min_probability": 0.5,   # forest confidence a match must exceed (paper: 0.5)
    "two_way": True,          # keep only two-way best matches (paper)
    "coarse_on_candidates": True,  # run the coarse tree on shortlisted pairs too
    "max_image_side": 0,      # downscale larger queries before SIFT (0 = never); K follows
}
