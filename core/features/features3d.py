"""3D keypoints (3D-SIFT or 3D-Harris) and RIFT descriptors on a coloured point cloud.

Follows PCL's SIFTKeypoint, HarrisKeypoint3D, IntensityGradientEstimation and
RIFTEstimation, as used by Nadeem et al. All lengths are metres in the cloud's world frame.
Pipeline (``extract_3d``): voxel averaging -> intensity 0.299 R + 0.587 G + 0.114 B in
[0, 1] -> PCA normals (unoriented: only tangent planes are used) and curvature ->
keypoints -> RIFT.

3D-SIFT: PCL's scale space (Gaussian-weighted neighbourhood averages of a per-point scalar,
sigma = min_scale * 2^(octave + (s - 1) / n), DoG of adjacent levels, extrema over space
and adjacent scales above a contrast) computed on dense voxel grids: octave o averages
the cloud into cells of h = max(voxel_size, min_scale / 2) * 2^o, splats them
trilinearly, blurs with cascaded separable Gaussians (exactly tiled into blocks) and reads
back (``core.features.scalespace``; no per-point loops; cost ~ occupied volume). Two tests that PCL
lacks drop what image SIFT would not report: Lowe's edge test, and extrema at cloud borders
and holes, where the normalised average makes spurious DoG extrema (~80 % of the raw
extrema of a real 7-Scenes kitchen cloud). Keypoints are snapped to the nearest cloud
point; near-duplicates (octaves, channels) within 1.5 voxels are merged.

The default channel is intensity. On the fused redkitchen cloud (1.05 M points) intensity
keypoints fall within 5 px of an image SIFT keypoint 1.6x as often as random cloud points
do; curvature keypoints (PCL's choice for clouds without colour) only 1.1x, "both" 1.3x.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from core.config import merge_config
from core.errors import InvalidInputError
from core.features import rift, scalespace
from core.features.defaults import FEATURES3D as DEFAULT_CONFIG
from core.features.pointcloud import CHUNK as _CHUNK
from core.features.pointcloud import K_FIT as _K_FIT
from core.features.pointcloud import check_points as _points
from core.features.pointcloud import knn as _knn

_K_LOCAL = 64        # cap for extremum / Harris neighbourhoods
DEDUPE_VOXELS = 1.5        # keypoints closer than this many voxel sizes are merged


@dataclass(frozen=True)
class Keypoints3D:
    """3D keypoints with descriptors.

    xyz: (N, 3) float64 metres, world frame. descriptors: (N, D) float32, unit L2 norm
    (all-zero where no gradient was seen), D = n_rings * n_bins. scale: (N,) float32
    detection scale in metres (sigma; Harris: its radius). response: (N,) float32 (|DoG|
    in channel units, or the Harris response).
    """

    xyz: np.ndarray
    descriptors: np.ndarray
    scale: np.ndarray
    response: np.ndarray

    def __post_init__(self) -> None:
        n = self.xyz.shape[0]
        if self.xyz.shape != (n, 3) or self.descriptors.ndim != 2 or any(
                a.shape[0] != n for a in (self.descriptors, self.scale, self.response)):
            raise InvalidInputError("Keypoints3D arrays must share their first dimension")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def resolve_config(config: Mapping[str, Any] | None) -> dict[str, Any]:
    cfg = merge_config(DEFAULT_CONFIG, config, "features3d")
    s, h, r = cfg["sift3d"], cfg["harris3d"], cfg["rift"]
    pos = {"voxel_size": cfg["voxel_size"], "normal_radius": cfg["normal_radius"],
           "sift3d.min_scale": s["min_scale"], "harris3d.radius": h["radius"],
           "harris3d.nms_radius": h["nms_radius"], "rift.radius": r["radius"],
           "rift.gradient_radius": r["gradient_radius"]}
    ints = {"sift3d.n_octaves": s["n_octaves"], "rift.n_rings": r["n_rings"],
            "sift3d.n_scales_per_octave": s["n_scales_per_octave"], "rift.n_bins": r["n_bins"]}
    for k, v in pos.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < np.inf:
            raise InvalidInputError(f"features3d.{k} must be a positive number of metres")
    for k, v in ints.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InvalidInputError(f"features3d.{k} must be a positive integer")
    for k in ("min_contrast", "min_contrast_curvature", "edge_ratio", "max_border_offset"):
        if isinstance(s[k], bool) or not isinstance(s[k], int | float) or not 0 <= s[k] < np.inf:
            raise InvalidInputError(f"features3d.sift3d.{k} must be a number >= 0")
    if not isinstance(h["threshold"], int | float) or not np.isfinite(h["threshold"]):
        raise InvalidInputError("features3d.harris3d.threshold must be a finite number")
    mk = cfg["max_keypoints"]
    if isinstance(mk, bool) or not isinstance(mk, int) or mk < 0:
        raise InvalidInputError("features3d.max_keypoints must be an integer >= 0")
    tm = cfg["tile_m"]
    if tm is not None and (isinstance(tm, bool) or not isinstance(tm, int | float)
                           or not 0 < tm < np.inf):
        raise InvalidInputError("features3d.tile_m must be null (off) or a positive number "
                                "of metres")
    if cfg["detector"] not in ("sift3d", "harris3d"):
        raise InvalidInputError("features3d.detector must be 'sift3d' or 'harris3d'")
    if s["channel"] not in ("intensity", "curvature", "both"):
        raise InvalidInputError("features3d.sift3d.channel must be intensity|curvature|both")
    return cfg


def check_cloud(xyz: object, rgb: object) -> tuple[np.ndarray, np.ndarray]:
    pts = _points("xyz", xyz)
    col = np.asarray(rgb)
    if col.dtype != np.uint8 or col.shape != pts.shape:
        raise InvalidInputError(f"rgb must be uint8 of shape {pts.shape}, got "
                                f"{col.dtype} {col.shape}")
    return pts, col


def normals_curvature(xyz: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """PCA over <= 30 nearest points within radius: unit normals (N, 3), unoriented, and
    surface variation l0 / (l0 + l1 + l2) (N,) in [0, 1/3]."""
    import open3d as o3d  # heavy import: only where needed

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(radius, _K_FIT))
    w, v = np.linalg.eigh(np.asarray(pcd.covariances))
    total = w.sum(axis=1)
    curv = np.where(total > 0, w[:, 0] / np.maximum(total, 1e-300), 0.0)
    return np.ascontiguousarray(v[:, :, 0]), curv


def _verify(tree: cKDTree, ctr: np.ndarray, f: np.ndarray, idx: np.ndarray, sigma: float,
            border: float, edge_ratio: float) -> np.ndarray:
    """Mask of extrema idx of the DoG f (M,) that are neither at a cloud border nor on an edge.

    Over the Gaussian-weighted (sigma) neighbourhood within 2 sigma: the tangent plane is the
    PCA plane; border: the weighted centroid lies > border * sigma from the point in that
    plane (the normalised blur makes spurious DoG extrema along borders and holes); edge:
    Lowe's test tr(H)^2 / det(H) < (r + 1)^2 / r on a weighted quadratic fit of f, whose
    Hessian H must also have the extremum's sign.
    """
    keep = np.zeros(len(idx), bool)
    for i in range(0, len(idx), 8192):
        ci = idx[i:i + 8192]
        nb, valid = _knn(tree, ctr[ci], 6 * _K_LOCAL, 2.0 * sigma)
        d = (ctr[nb] - ctr[ci][:, None]) / sigma
        w = np.exp(-0.5 * np.einsum("qki,qki->qk", d, d)) * valid
        w /= w.sum(axis=1, keepdims=True)
        _, vec = np.linalg.eigh(np.einsum("qk,qki,qkj->qij", w, d, d))
        u, v = np.einsum("qki,qi->qk", d, vec[:, :, 2]), np.einsum("qki,qi->qk", d, vec[:, :, 1])
        ok = np.hypot((w * u).sum(axis=1), (w * v).sum(axis=1)) <= border
        if edge_ratio > 0:
            X = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=2)
            A = np.einsum("qk,qki,qkj->qij", w, X, X) + 1e-9 * np.eye(6)
            rhs = np.einsum("qk,qki,qk->qi", w, X, f[nb] - f[ci][:, None])
            c = np.linalg.solve(A, rhs[..., None])[..., 0]
            tr, det = 2 * (c[:, 3] + c[:, 5]), 4 * c[:, 3] * c[:, 5] - c[:, 4] ** 2
            ok &= (det > 0) & (tr * np.sign(f[ci]) < 0)
            ok &= tr * tr * edge_ratio < (edge_ratio + 1) ** 2 * det
        keep[i:i + 8192] = ok
    return keep


def _extrema(tree: cKDTree, ctr: np.ndarray, dog: np.ndarray, s: int, radius: float,
             thr: float) -> np.ndarray:
    """Indices of points whose DoG at level s (dog (L, M)) is a sign-consistent extremum
    over their radius neighbourhood at levels s-1, s, s+1 (PCL SIFTKeypoint), |DoG| >= thr."""
    sgn = np.sign(dog[s])
    v = sgn * dog[s]
    cand = np.flatnonzero((v >= max(thr, 1e-12)) & (v > sgn * dog[s - 1])
                          & (v > sgn * dog[s + 1]))
    keep = []
    for i in range(0, len(cand), _CHUNK):
        ci = cand[i:i + _CHUNK]
        nb, valid = _knn(tree, ctr[ci], _K_LOCAL, radius)
        sg, vi = sgn[ci][:, None], v[ci]
        near = [np.where(valid, sg * dog[t][nb], -np.inf).max(axis=1) for t in (s - 1, s, s + 1)]
        keep.append(ci[(vi >= near[1]) & (vi > near[0]) & (vi > near[2])])
    return np.concatenate(keep) if keep else np.zeros(0, np.int64)


def octave_grids(sc: Mapping[str, Any], voxel: float) -> list[tuple[float, np.ndarray]]:
    """Per octave of the 3D-SIFT scale space: (cell edge h metres, sigmas (n + 3,) metres)."""
    n = int(sc["n_scales_per_octave"])
    first = max(float(sc["min_scale"]), voxel)  # finer scales than the voxels mean nothing
    return [(max(voxel, first / 2.0) * 2.0 ** o,
             first * 2.0 ** o * 2.0 ** ((np.arange(n + 3) - 1.0) / n))
            for o in range(int(sc["n_octaves"]))]


def _detect_sift(xyz: np.ndarray, channels: list[tuple[np.ndarray, float]], voxel: float,
                 sc: Mapping[str, Any], n_octaves: int | None = None,
                 origins: Sequence[np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3D-SIFT: (positions (K, 3), scale (K,), |DoG| (K,), |DoG| / threshold (K,), key (K, 6)
    int64). Rows are in the order of key = (octave, channel, level, cell index x, y, z in the
    world grid of edge h). n_octaves: how many octaves to run (a tile of a cloud is told the
    whole cloud's); None = as PCL, stop at the first octave with fewer than 25 cells.
    origins: per octave, the smoothing grid's origin (3,) in units of h (a tile is told the
    whole cloud's: ``grid_origin``); None = this cloud's own."""
    n = int(sc["n_scales_per_octave"])
    vals = np.column_stack([v for v, _ in channels])
    found: list[tuple[np.ndarray, ...]] = []
    for o, (h, sigmas) in enumerate(octave_grids(sc, voxel)):
        inv, cnt = scalespace.cells(xyz, h)
        if n_octaves is None and cnt.size < 25:  # as PCL: stop when too few points
            break
        if n_octaves is not None and o >= n_octaves:
            break
        member = np.empty(cnt.size, np.int64)
        member[inv] = np.arange(len(inv))  # one point of each cell: its world cell index
        ctr = scalespace.cell_sums(inv, cnt.size, xyz) / cnt[:, None]
        level = scalespace.smooth_points(ctr / h, cnt, scalespace.cell_sums(inv, cnt.size, vals),
                                         sigmas / h, None if origins is None else origins[o])
        dog = np.diff(level, axis=0)
        tree = cKDTree(ctr)
        for ch, (_, thr) in enumerate(channels):
            for s in range(1, n + 1):
                idx = _extrema(tree, ctr, dog[:, :, ch], s, 1.5 * h, thr)
                idx = idx[_verify(tree, ctr, dog[s, :, ch], idx, float(sigmas[s]),
                                  float(sc["max_border_offset"]), float(sc["edge_ratio"]))]
                resp = np.abs(dog[s, idx, ch]).astype(np.float64)
                key = np.column_stack([np.tile([o, ch, s], (len(idx), 1)),
                                       np.floor(xyz[member[idx]] / h).astype(np.int64)])
                found.append((ctr[idx], np.full(len(idx), sigmas[s]), resp,
                              resp / max(thr, 1e-12), key))
    if not found:
        return (np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0),
                np.zeros((0, 6), np.int64))
    p, sc_, r, score, key = (np.concatenate(a) for a in zip(*found, strict=True))
    return p, sc_, r, score, key


def grid_origin(xyz: np.ndarray, h: float, use: np.ndarray | None = None) -> np.ndarray:
    """The smoothing grid's origin (3,) in units of h of an octave with cells of edge h
    metres over points xyz (M, 3): the minimum of the cells' centroids / h, over the cells
    holding a point of ``use`` (M,) bool (default all), computed as ``_detect_sift`` does."""
    inv, cnt = scalespace.cells(xyz, h)
    ctr = scalespace.cell_sums(inv, cnt.size, xyz) / cnt[:, None]
    if use is None:
        return np.asarray((ctr / h).min(axis=0))
    held = np.zeros(cnt.size, bool)
    held[inv[use]] = True
    return np.asarray((ctr[held] / h).min(axis=0)) if held.any() else np.full(3, np.inf)


def _detect_harris(xyz: np.ndarray, normals: np.ndarray,
                   hc: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """PCL HarrisKeypoint3D (HARRIS): indices (K,) and responses (K,) after threshold."""
    tree, resp = cKDTree(xyz), np.empty(len(xyz))
    for i in range(0, len(xyz), _CHUNK):
        nb, valid = _knn(tree, xyz[i:i + _CHUNK], _K_LOCAL, float(hc["radius"]))
        nn = normals[nb] * valid[..., None]
        cov = np.einsum("qki,qkj->qij", nn, nn) / valid.sum(axis=1)[:, None, None]
        tr = np.trace(cov, axis1=1, axis2=2)
        resp[i:i + _CHUNK] = 0.04 + np.linalg.det(cov) - 0.04 * tr * tr
    idx = np.flatnonzero(resp >= float(hc["threshold"]))
    return idx, resp[idx]


def _local_max(xyz: np.ndarray, score: np.ndarray, radius: float) -> np.ndarray:
    """Mask of points with no higher score (ties: lower index wins) within radius."""
    if len(xyz) < 2:
        return np.ones(len(xyz), bool)
    pairs = cKDTree(xyz).query_pairs(radius, output_type="ndarray")
    a, b = pairs[:, 0], pairs[:, 1]
    loser = np.where((score[a] > score[b]) | ((score[a] == score[b]) & (a < b)), b, a)
    keep = np.ones(len(xyz), bool)
    keep[loser] = False
    return keep


@dataclass(frozen=True)
class Candidates:
    """Keypoints of a voxelised cloud before the strongest-first sort and cap, in detection
    order. xyz (K, 3) metres (voxel centroids), voxel (K,) int64 index of that voxel, scale
    (K,) and response (K,) float64, score (K,) float64 (the sort key, larger first), key (K, C)
    int64: detection order is the lexicographic order of key (SIFT: octave, channel, level,
    world cell; Harris: C = 0, the order of the voxels)."""

    xyz: np.ndarray
    voxel: np.ndarray
    scale: np.ndarray
    response: np.ndarray
    score: np.ndarray
    key: np.ndarray


def candidates(xyz: np.ndarray, inten: np.ndarray, normals: np.ndarray, curv: np.ndarray,
               cfg: Mapping[str, Any], n_octaves: int | None = None,
               origins: Sequence[np.ndarray] | None = None) -> Candidates:
    """Keypoints of a voxelised cloud (xyz (M, 3), intensity (M,), normals (M, 3), curvature
    (M,)) after non-maximum suppression, unsorted (``Candidates``); cfg a checked features3d
    config; n_octaves and origins as ``_detect_sift``."""
    vox = float(cfg["voxel_size"])
    if cfg["detector"] == "harris3d":
        hc = cfg["harris3d"]
        idx, resp = _detect_harris(xyz, normals, hc)
        keep = _local_max(xyz[idx], resp, float(hc["nms_radius"]))
        vidx, resp = idx[keep], resp[keep]
        return Candidates(xyz[vidx], vidx, np.full(len(vidx), float(hc["radius"])), resp, resp,
                          np.zeros((len(vidx), 0), np.int64))
    else:
        sc = cfg["sift3d"]
        channels = []
        if sc["channel"] in ("intensity", "both"):
            channels.append((inten, float(sc["min_contrast"])))
        if sc["channel"] in ("curvature", "both"):
            channels.append((curv, float(sc["min_contrast_curvature"])))
        pts, scale, resp, score, key = _detect_sift(xyz, channels, vox, sc, n_octaves, origins)
        vidx = np.zeros(0, np.int64)
        if len(pts):  # octave centroids -> nearest cloud point, then merge duplicates
            vidx = _nearest(xyz, pts)
        keep = _local_max(xyz[vidx], score, DEDUPE_VOXELS * vox)
        vidx = vidx[keep]
        return Candidates(xyz[vidx], vidx, scale[keep], resp[keep], score[keep], key[keep])


def _nearest(xyz: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Index (Q,) of the nearest point of xyz (M, 3) to each q (Q, 3); among equidistant ones
    (lattice-like clouds) the lowest index, i.e. the first in world voxel order, so that a
    tile of the cloud picks the same point as the whole cloud."""
    d, j = cKDTree(xyz).query(q, k=min(16, len(xyz)), workers=-1)
    d, j = d.reshape(len(q), -1), j.reshape(len(q), -1)
    return np.where(d == d[:, :1], j, len(xyz)).min(axis=1).astype(np.int64)


def _detect(xyz: np.ndarray, inten: np.ndarray, normals: np.ndarray, curv: np.ndarray,
            cfg: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints of a voxelised cloud: (xyz (K, 3), scale (K,), response (K,)), best first."""
    c = candidates(xyz, inten, normals, curv, cfg)
    order = np.argsort(-c.score, kind="stable")
    if cfg["max_keypoints"]:
        order = order[:int(cfg["max_keypoints"])]
    return c.xyz[order], c.scale[order].astype(np.float32), c.response[order].astype(np.float32)


def detect_keypoints(xyz: np.ndarray, rgb: np.ndarray, config: Mapping[str, Any] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints of a coloured cloud (xyz (N, 3) metres, rgb (N, 3) uint8), after voxel
    downsampling. Returns xyz (K, 3) float64 (cloud points), scale (K,) float32 metres,
    response (K,) float32, strongest first."""
    cfg = resolve_config(config)
    pts, col = check_cloud(xyz, rgb)
    vx, inten = scalespace.voxelize(pts, col, float(cfg["voxel_size"]))
    normals, curv = normals_curvature(vx, float(cfg["normal_radius"]))
    return _detect(vx, inten, normals, curv, cfg)


def describe_rift(xyz_cloud: np.ndarray, intensity_cloud: np.ndarray, normals_cloud: np.ndarray,
                  keypoints_xyz: np.ndarray, config: Mapping[str, Any] | None = None
                  ) -> np.ndarray:
    """RIFT at keypoints (K, 3) -> (K, n_rings * n_bins) float32 (see ``core.features.rift``);
    ``config`` is a features3d config (its "rift" options are used)."""
    return rift.describe_rift(xyz_cloud, intensity_cloud, normals_cloud, keypoints_xyz,
                              resolve_config(config)["rift"])


def extract_3d(xyz: np.ndarray, rgb: np.ndarray, config: Mapping[str, Any] | None = None,
               progress: Callable[[str, float], None] | None = None) -> Keypoints3D:
    """Full pipeline on a coloured cloud (xyz (N, 3) metres, rgb (N, 3) uint8): voxel
    downsampling, normals, keypoints (``detect_keypoints``), RIFT (``describe_rift``), over the
    whole cloud at once (config "tile_m" is read by ``core.features.tiles.extract``, which the
    map build calls).
    ``progress(stage, fraction in [0, 1])`` is called between stages."""
    def say(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    cfg = resolve_config(config)
    pts, col = check_cloud(xyz, rgb)
    say("voxel downsampling", 0.0)
    vx, inten = scalespace.voxelize(pts, col, float(cfg["voxel_size"]))
    say("normals", 0.02)
    normals, curv = normals_curvature(vx, float(cfg["normal_radius"]))
    say(f"{cfg['detector']} keypoints", 0.12)
    kxyz, scale, resp = _detect(vx, inten, normals, curv, cfg)
    say("rift descriptors", 0.75)
    desc = describe_rift(vx, inten, normals, kxyz, cfg)
    say("done", 1.0)
    return Keypoints3D(kxyz, desc, scale, resp)
