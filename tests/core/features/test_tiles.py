"""Tiled 3D features (core.features.tiles) give exactly the untiled keypoints and descriptors."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from core.errors import InvalidInputError
from core.features import features3d as f3
from core.features import tiles
from tests.core.features.test_features3d import CFG, blob_plane

pytestmark = pytest.mark.slow  # 3D features of clouds tile by tile: ~20 s

# one octave keeps the margin (the scale space's cascaded blur reach) at 0.25 m
ONE_OCTAVE: dict[str, Any] = {**CFG, "sift3d": {**CFG["sift3d"], "n_octaves": 1}}


def _cloud() -> tuple[np.ndarray, np.ndarray]:
    """The blob plane (0.5 m square, where the 0.26 / 0.4 m tiles cut blobs) with a strip
    raised by 0.3 m, so tiles also split it along z."""
    xyz, rgb, _ = blob_plane(size=0.5)
    xyz[xyz[:, 1] > 0.35, 2] += 0.3
    return xyz, rgb


def _boxes(xyz: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add the surfaces of two 0.12 m cubes (corners for Harris), one across x = 0.3 m."""
    g = np.arange(0.0025, 0.12, 0.005)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    faces = []
    for ax in range(3):
        for side in (0.0, 0.12):
            f = np.insert(np.column_stack([u, v]), ax, side, axis=1)
            faces.append(f)
    # jittered as real scans are: on an exact grid, equidistant neighbours at the kNN caps
    # (30 for normals, 64 for Harris) are picked by the k-d tree's layout, tile or not
    cube = np.concatenate(faces) + np.random.default_rng(3).normal(0.0, 3e-4, (len(u) * 6, 3))
    pts = np.concatenate([xyz, cube + np.array([0.25, 0.1, 0.0]),
                          cube + np.array([0.35, 0.4, 0.3])])
    grey = np.full((len(pts) - len(xyz), 3), 128, np.uint8)
    return pts, np.concatenate([rgb, grey])


def _same(a: f3.Keypoints3D, b: f3.Keypoints3D) -> None:
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.scale, b.scale)
    np.testing.assert_array_equal(a.response, b.response)


@pytest.mark.parametrize("tile_m", [0.26, 0.4])
def test_tiled_equals_untiled_bitwise(tile_m: float) -> None:
    xyz, rgb = _cloud()
    whole = f3.extract_3d(xyz, rgb, ONE_OCTAVE)
    assert len(whole) > 12
    cut = tiles.extract_3d_tiled(xyz, rgb, ONE_OCTAVE, tile_m)
    _same(whole, cut)
    # tile edges (multiples of tile_m) pass through keypoint-dense regions
    near = np.abs(whole.xyz[:, :2] / tile_m - np.round(whole.xyz[:, :2] / tile_m)) * tile_m
    assert (near.min(axis=1) < 0.05).sum() >= 3


def test_cap_and_config_option_and_harris() -> None:
    xyz, rgb = _cloud()
    capped = {**ONE_OCTAVE, "max_keypoints": 10}
    whole = f3.extract_3d(xyz, rgb, capped)
    assert len(whole) == 10
    stages: list[str] = []
    via_cfg = tiles.extract(xyz, rgb, {**capped, "tile_m": 0.4},
                            progress=lambda s, _f: stages.append(s))
    _same(whole, via_cfg)  # the global cap is applied after merging, as untiled
    assert stages[0].startswith("tile 1/")
    assert stages[-1] == "done"
    harris = {**CFG, "detector": "harris3d", "harris3d": {"threshold": 1e-4}}
    xyz, rgb = _boxes(xyz, rgb)
    h_whole = f3.extract_3d(xyz, rgb, harris)
    assert len(h_whole) > 5
    _same(h_whole, tiles.extract_3d_tiled(xyz, rgb, harris, 0.3))


def test_margin_is_enforced_and_empty_tiles_are_fine() -> None:
    xyz, rgb = _cloud()
    margin = tiles.margin_m(ONE_OCTAVE)
    assert 0.2 < margin < 0.3  # blur reach of the largest sigma, RIFT radius + fits
    assert tiles.margin_m(CFG) > 2 * margin  # coarser octaves reach further
    with pytest.raises(InvalidInputError, match="at least the margin"):
        tiles.extract_3d_tiled(xyz, rgb, ONE_OCTAVE, margin * 0.9)
    with pytest.raises(InvalidInputError, match="tile_m"):
        f3.extract_3d(xyz, rgb, {**ONE_OCTAVE, "tile_m": -1.0})
    # two far-apart patches: the tiles between them are empty, a patch alone in its tile
    # (no keypoints in some tiles) is fine
    part = (xyz[:, 0] < 0.3) & (xyz[:, 1] < 0.3)
    far = np.concatenate([xyz[part], xyz[:2000] + np.array([5.0, 0.0, 0.0])])
    frgb = np.concatenate([rgb[part], rgb[:2000]])
    _same(f3.extract_3d(far, frgb, ONE_OCTAVE),
          tiles.extract_3d_tiled(far, frgb, ONE_OCTAVE, 0.4))


def test_too_small_a_margin_is_visible(monkeypatch: pytest.MonkeyPatch) -> None:
    """The equality above is not vacuous: with a 3 cm margin (< RIFT's 6 cm radius) the tile
    cores' descriptors lose the points across the seams."""
    xyz, rgb = _cloud()
    whole = f3.extract_3d(xyz, rgb, ONE_OCTAVE)
    monkeypatch.setattr(tiles, "margin_m", lambda _cfg: 0.03)
    cut = tiles.extract_3d_tiled(xyz, rgb, ONE_OCTAVE, 0.26)
    assert len(cut) != len(whole) or np.abs(cut.descriptors - whole.descriptors).max() > 0.1


def test_tiles_on_worker_processes_are_the_same() -> None:
    from core.parallel import Parallel

    xyz, rgb = _cloud()
    whole = f3.extract_3d(xyz, rgb, ONE_OCTAVE)
    seen: list[str] = []
    with Parallel(jobs=2) as par:
        cut = tiles.extract(xyz, rgb, ONE_OCTAVE | {"tile_m": 0.26}, par=par,
                            progress=lambda stage, frac: seen.append(stage))
    _same(whole, cut)
    n = int(seen[0].split("/")[1])
    assert n > 1
    assert seen == [f"tile {t}/{n}" for t in range(1, n + 1)] + ["done"]
