"""Voxel grids and Gaussian scale space of point data (used by ``core.features.features3d``).

Points are binned into cubic voxel cells (``cells``, ``cell_sums``, ``voxelize``) and
per-point values are smoothed with Gaussians on dense grids that cover only the occupied
part of space, tiled into blocks of at most ``MAX_CELLS`` voxels (``blocks``,
``smooth_points``); the tiling is exact, so results do not depend on the block size.
Lengths are metres unless a docstring says grid units (one unit = one voxel edge).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import numpy as np
from scipy.ndimage import gaussian_filter

MAX_CELLS = 1 << 26  # voxels per dense block of the scale space (256 MB of float32)


def cells(xyz: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel cells of edge h metres of points xyz (N, 3) metres.

    Returns the cell of each point (N,) int64 in 0..M-1 (cells ordered by their grid
    index, x slowest) and the number of points per occupied cell (M,) int64.
    """
    q = np.floor(xyz / h).astype(np.int64)
    q -= q.min(axis=0)
    dims = q.max(axis=0) + 1
    flat = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, inv, cnt = np.unique(flat, return_inverse=True, return_counts=True)
    return inv.ravel(), cnt


def cell_sums(inv: np.ndarray, m: int, values: np.ndarray) -> np.ndarray:
    """Per-cell sums (M, C) float64 of values (N, C), given the cell inv (N,) in 0..m-1 of
    each row (as returned by ``cells``) and the number of cells m."""
    return np.stack([np.bincount(inv, values[:, c], m) for c in range(values.shape[1])], 1)


def voxelize(xyz: np.ndarray, rgb: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel averaging of a coloured cloud (xyz (N, 3) metres, rgb (N, 3) uint8) into cells
    of edge h metres: centroids (M, 3) float64 metres and their mean intensity
    0.299 R + 0.587 G + 0.114 B (M,) float64 in [0, 1]."""
    inv, cnt = cells(xyz, h)
    inten = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0
    sums = cell_sums(inv, cnt.size, np.column_stack([xyz, inten])) / cnt[:, None]
    return sums[:, :3], sums[:, 3]


def blocks(base: np.ndarray, halo: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Tile integer grid cells base (M, 3) >= 0 (grid units) into occupied blocks.

    The grid is halved along its longest axis until a block grown by its halo (and zero
    padding) fits ``MAX_CELLS`` voxels. Yields, per occupied block, the indices into base
    of the points inside it and of the points within halo cells of it (a superset).
    """
    edge = base.max(axis=0) + 1
    while np.prod(edge + 4 * halo) > MAX_CELLS and edge.max() > 2 * halo:  # + zero padding
        edge[np.argmax(edge)] = (edge.max() + 1) // 2
    for b, own, src in occupied_blocks(base // edge):
        inside = np.all((base[src] >= b * edge - halo) & (base[src] < (b + 1) * edge + halo), 1)
        yield own, src[inside]


def occupied_blocks(blk: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Points grouped by block: blk (M, 3) int64 >= 0, each point's block index. Yields, per
    occupied block in the order of its flat index, the block (3,), the indices of its points
    (ascending) and those of the points in it and its 26 neighbours (block by block)."""
    dims = tuple(int(v) for v in blk.max(axis=0) + 1)
    key = np.ravel_multi_index(tuple(blk.T), dims)
    order = np.argsort(key, kind="stable")
    ukey, start = np.unique(key[order], return_index=True)
    stop = np.append(start[1:], len(order))
    near = np.array([[i // 9 - 1, i // 3 % 3 - 1, i % 3 - 1] for i in range(27)])
    for k in range(len(ukey)):
        b = np.array(np.unravel_index(ukey[k], dims))
        nb = b + near
        nb = nb[np.all((nb >= 0) & (nb < dims), axis=1)]
        keys = np.ravel_multi_index(tuple(nb.T), dims)
        pos = np.minimum(np.searchsorted(ukey, keys), len(ukey) - 1)
        pos = pos[ukey[pos] == keys]
        yield b, order[start[k]:stop[k]], np.concatenate([order[start[p]:stop[p]] for p in pos])


def smooth_points(pos: np.ndarray, counts: np.ndarray, sums: np.ndarray,
                  sigmas: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """Normalised Gaussian smoothing of point data on dense grids (occupied blocks only).

    pos (M, 3) positions in grid units; counts (M,) weights; sums (M, C) weighted values;
    sigmas (S,) increasing, in grid units. Points are splatted trilinearly, blurred (cascade
    of separable Gaussians, truncated at 3 sigma; the two tents' variance 1/3 is taken off)
    and read back trilinearly. Returns (S, M, C) float32 estimates of
    sum_j G(p_i - p_j) sums_j / sum_j G(p_i - p_j) counts_j. The grid's nodes are at
    ``origin`` (3,) plus whole grid units, origin <= every pos; default: the points' minimum
    (a tile of a cloud passes the whole cloud's, core.features.tiles, to get its values).
    """
    m, c = sums.shape
    out = np.empty((len(sigmas), m, c), np.float32)
    var = np.maximum(np.asarray(sigmas, np.float64) ** 2 - 1.0 / 3.0, 0.04)
    steps = np.sqrt(np.diff(np.concatenate([[0.0], var])))
    reach = int(np.sum((3.0 * steps + 0.5).astype(int)))  # support of the cascade (ndimage radii)
    pos = pos - (pos.min(axis=0) if origin is None else np.asarray(origin, np.float64))
    base = np.floor(pos).astype(np.int64)
    frac, vals = pos - base, np.column_stack([counts, sums])
    corner = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])

    def taps(idx: np.ndarray, origin: np.ndarray, shape: tuple[int, ...]
             ) -> tuple[np.ndarray, np.ndarray]:
        """Flat grid indices (n, 8) and trilinear weights (n, 8) of points idx."""
        f = frac[idx, None, :]
        w = np.prod(np.where(corner[None] == 1, f, 1.0 - f), axis=2)
        cell = (base[idx, None, :] - origin + corner[None]).reshape(-1, 3)
        return np.ravel_multi_index(tuple(cell.T), shape).reshape(-1, 8), w

    for dst, src in blocks(base, reach + 2):
        # zero padding by the reach keeps what the cascade spreads outwards: exact blur
        origin = base[src].min(axis=0) - reach
        shape = tuple(int(v) for v in base[src].max(axis=0) - origin + 2 + reach)
        fs, ws = taps(src, origin, shape)
        fd, wd = taps(dst, origin, shape)

        # the grids are independent and ndimage releases the GIL: one thread per grid (the
        # same arithmetic in the same order, so the same values whatever the thread count)
        run = partial(_cascade, fs=fs, ws=ws, fd=fd, wd=wd, shape=shape, steps=steps)
        with ThreadPoolExecutor(max(1, min(c + 1, os.cpu_count() or 1))) as pool:
            got = list(pool.map(run, [vals[src, g] for g in range(c + 1)]))
        for s in range(len(steps)):
            out[s, dst] = np.column_stack([got[g][s] for g in range(1, c + 1)]) / got[0][s][:, None]
    return out


def _cascade(values: np.ndarray, fs: np.ndarray, ws: np.ndarray, fd: np.ndarray,
             wd: np.ndarray, shape: tuple[int, ...], steps: np.ndarray) -> list[np.ndarray]:
    """One grid of ``smooth_points``: ``values`` (n,) of the block's points splatted at their
    taps (fs, ws: (n, 8)), blurred through every step of the cascade (in place: ndimage
    filters line by line through a buffer) and read back at the taps fd, wd (m, 8) after
    each: a list of len(steps) arrays (m,)."""
    grid = (np.bincount(fs.ravel(), (ws * values[:, None]).ravel(), int(np.prod(shape)))
            .astype(np.float32).reshape(shape))
    reads = []
    for step in steps:
        gaussian_filter(grid, step, output=grid, mode="constant", truncate=3.0)
        reads.append((grid.ravel()[fd] * wd).sum(axis=1))
    return reads
