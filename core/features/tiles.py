"""3D keypoints and RIFT descriptors tile by tile: the same output as the whole cloud at once
(``core.features.features3d.extract_3d``), with working memory bounded by a tile.

The cloud is cut into cubic tiles of edge ``tile_m`` metres on the world voxel grid (a
point belongs to the tile of its voxel, half-open, so every voxel is in exactly one tile's
core). Each tile is processed with a margin of ``margin_m(cfg)`` metres: at least the
largest distance over which any step reads the cloud (normals, the scale space's cascaded
blur, extremum and border neighbourhoods, snapping, duplicate merging; Harris windows and
suppression; RIFT's support plus the gradient and normal fits at its edge). Only keypoints
whose voxel is in the tile's core are kept. The untiled code's global steps are reproduced:
the number of octaves (PCL stops at the first octave with < 25 cells in the whole cloud) is
decided over the whole cloud first, so is the origin of each octave's smoothing grid (the
minimum of the cloud's octave-cell centroids, from cells complete within a tile's margin), and
the strongest-first sort with its tie order (detection order) and the ``max_keypoints`` cap
are applied after merging. Points keep their original relative order inside a tile, so the
voxel sums are bitwise those of the whole cloud.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from core.errors import InvalidInputError
from core.features import features3d as f3
from core.features import scalespace
from core.parallel import Parallel


def margin_m(config: Mapping[str, Any] | None) -> float:
    """Margin (metres) a tile needs so that keypoints and descriptors in its core are those of
    the whole cloud: the largest support any keypoint's detection or descriptor reads."""
    cfg = f3.resolve_config(config)
    vox, nr = float(cfg["voxel_size"]), float(cfg["normal_radius"])
    rc = cfg["rift"]
    # RIFT reads points within its radius, each with a gradient fit and a normal around it
    desc = float(rc["radius"]) + max(float(rc["gradient_radius"]), nr)
    if cfg["detector"] == "harris3d":
        hc = cfg["harris3d"]
        # response: normals within radius (each a PCA within normal_radius); suppression
        # compares with responses within nms_radius
        det = float(hc["radius"]) + nr + float(hc["nms_radius"])
    else:
        sc = cfg["sift3d"]
        reach = []
        for h, sigmas in f3.octave_grids(sc, vox):
            s = sigmas / h  # as scalespace.smooth_points: cascade support in grid cells
            var = np.maximum(s ** 2 - 1.0 / 3.0, 0.04)
            steps = np.sqrt(np.diff(np.concatenate([[0.0], var])))
            blur = (int(np.sum((3.0 * steps + 0.5).astype(int))) + 2) * h  # + trilinear taps
            n = int(sc["n_scales_per_octave"])
            look = max(1.5 * h, 2.0 * float(sigmas[n]))  # extremum / border neighbourhoods
            # snap (<= a cell diagonal) + neighbourhood + blur + a cell's extent twice (its
            # centroid vs its points; a cell cut by the margin's edge)
            reach.append(np.sqrt(3) * h + look + blur + 2 * np.sqrt(3) * h)
        det = max(reach) + _curv(sc, nr) + f3.DEDUPE_VOXELS * vox  # + duplicate merging
    return float(max(det, desc))


def _curv(sc: Mapping[str, Any], normal_radius: float) -> float:
    """Extra support of the curvature channel (a PCA within normal_radius per voxel)."""
    return normal_radius if sc["channel"] in ("curvature", "both") else 0.0


def _tiles(cell: np.ndarray, edge: int, halo: int
           ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Occupied tiles of edge cells of voxel cells cell (N, 3) int64: per tile its lower corner
    (3,) in cells, and the indices (ascending) of the points in its core and in its core grown
    by halo <= edge cells."""
    t = np.floor_divide(cell, edge)
    lo = t.min(axis=0)
    for b, own, src in scalespace.occupied_blocks(t - lo):
        corner = (b + lo) * edge
        inside = np.all((cell[src] >= corner - halo) & (cell[src] < corner + edge + halo), 1)
        yield corner, np.sort(own), np.sort(src[inside])


def _voxels(xyz: np.ndarray, inten: np.ndarray, cell: np.ndarray, vox: float
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As scalespace.voxelize (bitwise), from per-point intensity, plus each voxel's world
    cell (M, 3) int64."""
    inv, cnt = scalespace.cells(xyz, vox)
    sums = scalespace.cell_sums(inv, cnt.size, np.column_stack([xyz, inten])) / cnt[:, None]
    vcell = np.empty((cnt.size, 3), np.int64)
    vcell[inv] = cell
    return sums[:, :3], sums[:, 3], vcell


def _whole_cloud(cfg: Mapping[str, Any], xyz: np.ndarray, inten: np.ndarray, cell: np.ndarray,
                 edge: int, tiles: Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]
                 ) -> tuple[int, list[np.ndarray]]:
    """What the untiled 3D-SIFT decides over the whole cloud, in one pass over the tiles:
    the octaves it runs (PCL stops at the first octave with < 25 cells, counted on the tiles'
    core voxels, which are whole there) and, per octave, its smoothing-grid origin (3,) in grid
    units (features3d.grid_origin of the whole voxelised cloud): the minimum over the tiles of
    the centroids of the octave cells holding a core voxel. Such a cell lies within the tile's
    margin (larger than a cell), so its voxels, their order and its centroid are those of the
    whole cloud."""
    vox = float(cfg["voxel_size"])
    grids = f3.octave_grids(cfg["sift3d"], vox)
    seen: list[set[tuple[int, ...]] | None] = [set() for _ in grids]  # None: >= 25 cells
    best = [np.full(3, np.inf) for _ in grids]
    for corner, _, ext in tiles:
        vx, _, vcell = _voxels(xyz[ext], inten[ext], cell[ext], vox)
        core = np.all((vcell >= corner) & (vcell < corner + edge), axis=1)
        for o, (h, _) in enumerate(grids):
            best[o] = np.minimum(best[o], f3.grid_origin(vx, h, core))
            got = seen[o]
            if got is None:
                continue
            u = np.unique(np.floor(vx[core] / h).astype(np.int64), axis=0)
            got.update(map(tuple, u[:25].tolist()))
            if len(got) >= 25:
                seen[o] = None
    n_oct = next((o for o, s in enumerate(seen) if s is not None), len(grids))
    return n_oct, best


def _tile_task(item: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
               cfg: Mapping[str, Any], n_oct: int | None,
               origins: list[np.ndarray] | None, edge: int, cap: int
               ) -> tuple[np.ndarray, ...]:
    """One tile: item = (lower corner (3,) in voxel cells, its extended points' xyz (M, 3),
    intensity (M,), voxel cells (M, 3)) -> its core's keypoints (xyz, RIFT, scale, response,
    score, sort key), its strongest ``cap`` first (0 = all)."""
    corner, xyz, inten, cell = item
    vox = float(cfg["voxel_size"])
    vx, vin, vcell = _voxels(xyz, inten, cell, vox)
    normals, curv = f3.normals_curvature(vx, float(cfg["normal_radius"]))
    c = f3.candidates(vx, vin, normals, curv, cfg, n_oct, origins)
    wc = vcell[c.voxel]
    core = np.all((wc >= corner) & (wc < corner + edge), axis=1)
    sort = np.column_stack([c.key[core], wc[core]])
    order = _order(c.score[core], sort)[:cap or None]  # a tile's share of the global cap
    kxyz = c.xyz[core][order]
    desc = f3.describe_rift(vx, vin, normals, kxyz, cfg)
    return (kxyz, desc, c.scale[core][order], c.response[core][order], c.score[core][order],
            sort[order])


def extract(xyz: np.ndarray, rgb: np.ndarray, config: Mapping[str, Any] | None = None,
            progress: Callable[[str, float], None] | None = None,
            par: Parallel | None = None) -> f3.Keypoints3D:
    """The map build's 3D features: ``features3d.extract_3d`` over the whole cloud, or with
    config "tile_m" set ``extract_3d_tiled`` (the same keypoints, the tiles run by ``par``)."""
    cfg = f3.resolve_config(config)
    if cfg["tile_m"] is None:
        return f3.extract_3d(xyz, rgb, cfg, progress)
    return extract_3d_tiled(xyz, rgb, cfg, float(cfg["tile_m"]), progress, par)


def extract_3d_tiled(xyz: np.ndarray, rgb: np.ndarray, config: Mapping[str, Any] | None,
                     tile_m: float, progress: Callable[[str, float], None] | None = None,
                     par: Parallel | None = None) -> f3.Keypoints3D:
    """``extract_3d`` tile by tile (cubic tiles of edge tile_m metres, each with a margin of
    ``margin_m(config)``): xyz (N, 3) metres, rgb (N, 3) uint8 -> the same ``Keypoints3D``.
    tile_m must be at least the margin (InvalidInputError otherwise).
    ``progress(stage, fraction in [0, 1])`` is called per tile. ``par`` (core.parallel) runs
    the tiles, each task sent only its own tile's points (default: in this process); the
    result is the same whichever runs them."""
    cfg = f3.resolve_config(config)
    pts, col = f3.check_cloud(xyz, rgb)
    vox = float(cfg["voxel_size"])
    margin = margin_m(cfg)
    if not isinstance(tile_m, int | float) or isinstance(tile_m, bool) or not tile_m >= margin:
        raise InvalidInputError(f"features3d.tile_m ({tile_m} m) must be at least the margin "
                                f"{margin:.3f} m that this features3d config needs (the "
                                "largest keypoint and descriptor support)")
    edge = max(int(np.floor(tile_m / vox + 1e-9)), 1)
    halo = int(np.ceil(margin / vox)) + 1  # + 1: a voxel's centroid may sit at its far side
    edge = max(edge, halo)
    cell = np.floor(pts / vox).astype(np.int64)
    inten = col.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0
    n_tiles = len(np.unique(np.floor_divide(cell, edge), axis=0))
    sift = cfg["detector"] == "sift3d"
    n_oct, origins = (_whole_cloud(cfg, pts, inten, cell, edge, _tiles(cell, edge, halo))
                      if sift else (None, None))
    cap = int(cfg["max_keypoints"])
    items = ((corner, pts[ext], inten[ext], cell[ext])
             for corner, _, ext in _tiles(cell, edge, halo))
    parts: list[tuple[np.ndarray, ...]] = []
    if progress is not None:
        progress(f"tile 1/{n_tiles}", 0.0)
    for t, part in enumerate((par or Parallel()).imap(
            _tile_task, items, {"cfg": cfg, "n_oct": n_oct, "origins": origins, "edge": edge,
                                "cap": cap})):
        parts.append(part)
        if progress is not None and t + 1 < n_tiles:
            progress(f"tile {t + 2}/{n_tiles}", (t + 1) / n_tiles)
    if progress is not None:
        progress("done", 1.0)
    dim = int(cfg["rift"]["n_rings"]) * int(cfg["rift"]["n_bins"])
    if not parts:
        return f3.Keypoints3D(np.zeros((0, 3)), np.zeros((0, dim), np.float32),
                              np.zeros(0, np.float32), np.zeros(0, np.float32))
    kxyz, desc, scale, resp, score, sort = (np.concatenate(a) for a in zip(*parts, strict=True))
    order = _order(score, sort)[:cap or None]
    return f3.Keypoints3D(kxyz[order], desc[order], scale[order].astype(np.float32),
                          resp[order].astype(np.float32))


def _order(score: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Strongest first, ties in detection order (key (K, C) lexicographic), as the untiled
    stable sort of the detection-ordered keypoints."""
    return np.lexsort((*key[:, ::-1].T, -score))
