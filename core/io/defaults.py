"""The cloud stage's documented default options and their check (core.io.clouds); plain
data, so the presets import no numpy.
"""

import math
from collections.abc import Mapping

from core.errors import InvalidInputError

MAX_POINTS = 50_000_000      # default limit on a loaded (thinned) cloud's points

# map build's "cloud" stage (core.build.presets.STAGE_DEFAULTS): how the scene's cloud is loaded
CLOUD: dict[str, object] = {
    "voxel_size": None,          # m; thin the cloud on load to one point per voxel (None: off)
    "max_points": MAX_POINTS,    # a loaded (thinned) cloud with more points is refused
}


def check_config(cfg: Mapping[str, object], where: str = "config.cloud") -> None:
    """InvalidInputError for a voxel size that is not a positive number of metres (or null)
    or a point limit that is not a positive integer."""
    v, n = cfg["voxel_size"], cfg["max_points"]
    if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                          or not (math.isfinite(v) and v > 0)):
        raise InvalidInputError(f"{where}.voxel_size must be a positive number of metres or "
                                f"null, got {v!r}")
    integral = isinstance(n, int) or (isinstance(n, float) and n.is_integer())  # JSON 1.0
    if isinstance(n, bool) or not integral or n < 1:  # type: ignore[operator]
        raise InvalidInputError(f"{where}.max_points must be a positive integer, got {n!r}")


# JSON Schema of what check_config refuses (the POST /maps config schema shows it)
SCHEMA: dict[str, object] = {
    "voxel_size": {"anyOf": [{"type": "number", "exclusiveMinimum": 0.0}, {"type": "null"}]},
    "max_points": {"type": "integer", "minimum": 1},
}
