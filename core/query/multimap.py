"""One query in several maps: localize in each, answer with the best-supported pose.

What an AR client that does not know which of a site's maps (floors, rooms, buildings) it is
in sends: ``localize_in_maps`` runs ``core.query.localize.localize_image`` in every map with one
SIFT extraction shared by the maps of the same features2d config and query scale
(core.features.features2d.FeatureCache), and ``best`` picks the answer: a success before any
failure, then the higher confidence (each map's is its own calibrated probability that the
pose is within 10 cm and 5 deg, so they compare), then more inliers, then the earlier map.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from core.errors import InvalidInputError
from core.features.features2d import FeatureCache
from core.geometry import Camera

if TYPE_CHECKING:
    from core.map.mapio import Map
    from core.query.localize import LocalizationResult

# (map, image, camera, **options) -> result: core.query.localize.localize_image or a stand-in
Localizer = Callable[..., "LocalizationResult"]


@dataclass(frozen=True)
class MapAttempt:
    """How one of the maps answered: ``confidence`` in [0, 1], ``num_inliers`` pose inliers,
    ``reason`` why it failed (None on success)."""

    map_id: str
    success: bool
    confidence: float
    num_inliers: int
    reason: str | None

    def to_dict(self) -> dict[str, Any]:
        return {"map_id": self.map_id, "success": self.success,
                "confidence": self.confidence, "num_inliers": self.num_inliers,
                "reason": self.reason}


@dataclass(frozen=True)
class MultiMapResult:
    """``results[i]`` is the answer of ``map_ids[i]``; ``chosen`` the index of the best."""

    map_ids: tuple[str, ...]
    results: tuple[LocalizationResult, ...]
    chosen: int

    @property
    def result(self) -> LocalizationResult:
        return self.results[self.chosen]

    @property
    def map_id(self) -> str:
        return self.map_ids[self.chosen]

    def attempts(self) -> list[MapAttempt]:
        return [MapAttempt(i, r.success, float(r.confidence), int(r.num_inliers), r.reason)
                for i, r in zip(self.map_ids, self.results, strict=True)]


def best(results: Sequence[LocalizationResult]) -> int:
    """Index of the best-supported result: successes first, then the higher confidence,
    then more inliers, then the earlier one."""
    if not results:
        raise InvalidInputError("no results to choose from")

    def rank(i: int) -> tuple[bool, float, int, int]:
        r = results[i]
        conf = float(r.confidence) if np.isfinite(r.confidence) else 0.0
        return (bool(r.success), conf, int(r.num_inliers), -i)

    return max(range(len(results)), key=rank)


def localize_in_maps(maps: Sequence[Map], image: np.ndarray, camera: Camera,
                     localize: Localizer | None = None, **options: Any) -> MultiMapResult:
    """Localize the (H, W, 3) BGR uint8 ``image`` (intrinsics ``camera``) in each of ``maps``
    (distinct map ids, at least one) with ``localize`` (default
    core.query.localize.localize_image) and the same ``options`` (overrides, prior, distortion),
    sharing the image's SIFT between maps where their features2d config and query scale
    agree."""
    if not maps:
        raise InvalidInputError("no map to localize in")
    ids = tuple(m.map_id for m in maps)
    if len(set(ids)) != len(ids):
        raise InvalidInputError(f"a map is named twice: {', '.join(ids)}")
    if localize is None:
        from core.query.localize import localize_image

        localize = localize_image
    features = FeatureCache()
    results = tuple(localize(m, image, camera, features=features, **options) for m in maps)
    return MultiMapResult(ids, results, best(results))
