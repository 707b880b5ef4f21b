"""Voxel cells, block tiling and Gaussian smoothing of point data (core.features.scalespace)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from core.features import scalespace


def test_voxelize_averages_points_and_intensity_per_cell() -> None:
    xyz = np.array([[0.01, 0.01, 0.01], [0.09, 0.05, 0.03], [0.25, 0.01, 0.01],
                    [-0.05, 0.0, 0.0]])
    rgb = np.array([[255, 255, 255], [0, 0, 0], [255, 0, 0], [0, 255, 0]], np.uint8)
    inv, cnt = scalespace.cells(xyz, 0.1)
    assert inv.tolist() == [1, 1, 2, 0]
    assert cnt.tolist() == [1, 2, 1]
    ctr, inten = scalespace.voxelize(xyz, rgb, 0.1)
    np.testing.assert_allclose(ctr, [[-0.05, 0, 0], [0.05, 0.03, 0.02], [0.25, 0.01, 0.01]])
    np.testing.assert_allclose(inten, [0.587, 0.5, 0.299])


def test_blocks_partition_points_and_cover_their_halo(monkeypatch: pytest.MonkeyPatch) -> None:
    base = np.random.default_rng(0).integers(0, 40, (2000, 3))
    halo = 3
    monkeypatch.setattr(scalespace, "MAX_CELLS", 20 ** 3)
    tiles = list(scalespace.blocks(base, halo))
    assert len(tiles) > 8
    dst_all = np.concatenate([dst for dst, _ in tiles])
    assert np.array_equal(np.sort(dst_all), np.arange(len(base)))  # each point in one block
    cheb = np.abs(base[:, None] - base[None]).max(axis=2)
    for dst, src in tiles:
        assert set(dst) <= set(src)
        assert set(np.flatnonzero((cheb[dst] <= halo).any(axis=0))) <= set(src)


def test_smooth_points_matches_brute_force_gaussian() -> None:
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 25, (1500, 3))
    cnt = rng.integers(1, 4, len(pos)).astype(np.float64)
    val = np.sin(pos[:, 0] / 4) + pos[:, 1] / 25
    sigmas = np.array([1.5, 2.5, 4.0])
    out = scalespace.smooth_points(pos, cnt, np.column_stack([cnt * val, cnt]), sigmas)
    assert out.shape == (3, len(pos), 2)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[:, :, 1], 1.0, rtol=1e-5)  # normalised: constants stay
    d2 = cdist(pos, pos, "sqeuclidean")
    for s, sigma in enumerate(sigmas):
        w = np.exp(-d2 / (2 * sigma * sigma)) * cnt
        ref = w @ val / w.sum(axis=1)
        assert np.abs(ref - val).max() > 0.2  # the blur is visible...
        np.testing.assert_allclose(out[s, :, 0], ref, atol=0.04)  # ...and the right one


def test_smooth_points_tiling_is_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(1)
    pos = rng.uniform(0, 30, (3000, 3))
    cnt, sums = np.ones(len(pos)), rng.normal(size=(len(pos), 2))
    one = scalespace.smooth_points(pos, cnt, sums, np.array([1.0, 2.0]))
    monkeypatch.setattr(scalespace, "MAX_CELLS", 12 ** 3)
    assert len(list(scalespace.blocks(np.floor(pos).astype(np.int64), 8))) > 1
    np.testing.assert_array_equal(scalespace.smooth_points(pos, cnt, sums, np.array([1.0, 2.0])),
                                  one)
