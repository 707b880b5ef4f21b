"""core/query/multimap.py: the choice among maps and the SIFT shared between them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from core.errors import InvalidInputError
from core.features.features2d import FeatureCache, Features2D
from core.geometry import Camera
from core.query.localize import LocalizationResult
from core.query.multimap import best, localize_in_maps

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)


def _res(success: bool, conf: float, inliers: int = 10) -> LocalizationResult:
    return LocalizationResult(success, None, 100, 10, 20, inliers, conf, None, {})


@pytest.mark.parametrize(("results", "chosen"), [
    ([_res(False, 0.9), _res(True, 0.6)], 1),            # a success beats any failure
    ([_res(True, 0.7), _res(True, 0.8)], 1),             # then the higher confidence
    ([_res(True, 0.8, 50), _res(True, 0.8, 60)], 1),     # then more inliers
    ([_res(True, 0.8, 60), _res(True, 0.8, 60)], 0),     # then the earlier map
    ([_res(False, float("nan")), _res(False, 0.1)], 1),  # a NaN confidence counts as 0
    ([_res(False, 0.0)], 0),
])
def test_best(results: list[LocalizationResult], chosen: int) -> None:
    assert best(results) == chosen


def test_best_of_nothing_is_an_error() -> None:
    with pytest.raises(InvalidInputError):
        best([])


@dataclass(frozen=True)
class FakeMap:
    map_id: str


def test_every_map_gets_the_same_options_and_feature_cache() -> None:
    seen: list[tuple[str, Any, dict[str, Any]]] = []

    def localize(m: FakeMap, image: np.ndarray, camera: Camera, **kw: Any) -> LocalizationResult:
        seen.append((m.map_id, kw.pop("features"), kw))
        return _res(m.map_id == "b", 0.7)

    image = np.zeros((480, 640, 3), np.uint8)
    got = localize_in_maps([FakeMap("a"), FakeMap("b")], image, CAM,  # type: ignore[list-item]
                           localize, overrides={"x": 1}, prior=None)
    assert got.map_id == "b"
    assert got.result is got.results[1]
    assert [a.map_id for a in got.attempts()] == ["a", "b"]
    assert [a.success for a in got.attempts()] == [False, True]
    assert [s[0] for s in seen] == ["a", "b"]
    assert isinstance(seen[0][1], FeatureCache)
    assert seen[0][1] is seen[1][1]
    assert seen[0][2] == seen[1][2] == {"overrides": {"x": 1}, "prior": None}


def test_map_lists_are_checked() -> None:
    image = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(InvalidInputError, match="no map"):
        localize_in_maps([], image, CAM, lambda *a, **k: _res(True, 1.0))
    with pytest.raises(InvalidInputError, match="named twice"):
        localize_in_maps([FakeMap("a"), FakeMap("a")], image, CAM,  # type: ignore[list-item]
                         lambda *a, **k: _res(True, 1.0))


def test_feature_cache_computes_once_per_config_and_scale() -> None:
    calls: list[int] = []

    def compute() -> Features2D:
        calls.append(1)
        return Features2D(np.array([[0.0, 0.0], [511.0, 383.0]]),
                          np.zeros((2, 128), np.float32), np.array([2.0, 4.0], np.float32),
                          np.zeros(2, np.float32))

    cache = FeatureCache()
    a = cache.get({"n": 1}, (512, 384), compute)
    assert cache.get({"n": 1}, (512, 384), compute) is a
    cache.get({"n": 2}, (512, 384), compute)
    cache.get({"n": 1}, (640, 480), compute)
    assert len(calls) == 3
    assert len(cache) == 3
    # a size within 2 % (maps whose training cameras differ by a few per mille) shares it,
    # rescaled about OpenCV's pixel centres
    near = cache.get({"n": 1}, (514, 385), compute)
    assert len(calls) == 3
    np.testing.assert_allclose(near.keypoints[1], [(511.5 * 514 / 512) - 0.5,
                                                   (383.5 * 385 / 384) - 0.5])
    np.testing.assert_allclose(near.keypoints[0], [0.5 * 514 / 512 - 0.5, 0.5 * 385 / 384 - 0.5])
    assert near.descriptors is a.descriptors
    assert near.scales[1] > a.scales[1]
