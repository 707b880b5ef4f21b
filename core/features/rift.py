"""RIFT descriptors (Lazebnik et al. 2005, as PCL's IntensityGradientEstimation and
RIFTEstimation) at 3D keypoints of a cloud with intensity and normals. Lengths in metres."""

from __future__ import annotations

import os
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from core.errors import InvalidInputError
from core.features.pointcloud import CHUNK, K_FIT, check_points, knn


def _intensity_gradient(tree: cKDTree, xyz: np.ndarray, inten: np.ndarray,
                        normals: np.ndarray, idx: np.ndarray, radius: float) -> np.ndarray:
    """PCL IntensityGradientEstimation at points idx: least-squares linear fit of intensity
    over <= 30 nearest points within radius, projected to the tangent plane. (len(idx), 3),
    intensity per metre."""
    out = np.zeros((len(idx), 3))

    def chunk(i: int) -> None:
        ii = idx[i:i + CHUNK]
        nb, valid = knn(tree, xyz[ii], K_FIT, radius)
        w = valid.astype(np.float64)
        cnt = np.maximum(w.sum(axis=1), 1.0)[:, None]
        p, f = xyz[nb], inten[nb]
        d = (p - ((p * w[..., None]).sum(axis=1) / cnt)[:, None]) * w[..., None]
        df = (f - ((f * w).sum(axis=1, keepdims=True) / cnt)) * w
        A = np.einsum("qki,qkj->qij", d, d)
        n = normals[ii]
        # regularise along the normal (A is ~rank 2 on a surface), then project as PCL does
        reg = (np.trace(A, axis1=1, axis2=2) + 1e-12)[:, None, None]
        A += reg * (n[:, :, None] * n[:, None] + 1e-6 * np.eye(3))
        g = np.linalg.solve(A, np.einsum("qki,qk->qi", d, df)[..., None])[..., 0]
        g -= np.einsum("qi,qi->q", g, n)[:, None] * n
        out[i:i + CHUNK] = np.where(cnt >= 3, g, 0.0)

    # chunks are independent (each writes its own rows) and numpy's kernels release the GIL
    with ThreadPoolExecutor(max(1, min(2, os.cpu_count() or 1))) as pool:
        list(pool.map(chunk, range(0, len(idx), CHUNK)))
    return out


def describe_rift(xyz_cloud: np.ndarray, intensity_cloud: np.ndarray, normals_cloud: np.ndarray,
                  keypoints_xyz: np.ndarray, rc: Mapping[str, Any]) -> np.ndarray:
    """RIFT (Lazebnik et al. 2005, as PCL's RIFTEstimation) at keypoints (K, 3).

    Cloud: xyz (N, 3) metres, intensity (N,) in [0, 1], normals (N, 3) unit (any sign).
    rc: the "rift" options of a features3d config. For every cloud point within rift.radius of
    a keypoint (the keypoint itself excluded): ring position n_rings * d / radius, and the
    angle in [0, pi] between its tangent-plane intensity gradient and the outward radial
    direction (projected to its tangent plane) -> n_bins * angle / pi, wrapping as PCL;
    bilinear soft binning weighted by gradient magnitude. Rows flatten (ring, bin) and
    are L2-normalised. Returns (K, n_rings * n_bins) float32.
    """
    xyz = check_points("xyz_cloud", xyz_cloud)
    inten = check_points("intensity_cloud", intensity_cloud, 0)
    normals = check_points("normals_cloud", normals_cloud)
    kps = np.asarray(keypoints_xyz)
    kps = np.zeros((0, 3)) if kps.size == 0 else check_points("keypoints_xyz", kps)
    if not len(inten) == len(normals) == len(xyz):
        raise InvalidInputError("xyz_cloud, intensity_cloud and normals_cloud lengths differ")
    nr, nbins, rad = int(rc["n_rings"]), int(rc["n_bins"]), float(rc["radius"])
    dim, wide = nr * nbins, (nr + 2) * nbins  # wide: rings nr, nr + 1 catch d ~ radius
    if len(kps) == 0:
        return np.zeros((0, dim), np.float32)
    tree = cKDTree(xyz)
    seen = np.flatnonzero(np.isfinite(cKDTree(kps).query(xyz, distance_upper_bound=rad,
                                                         workers=-1)[0]))
    grad = np.zeros((len(xyz), 3))
    grad[seen] = _intensity_gradient(tree, xyz, inten, normals, seen, float(rc["gradient_radius"]))
    mag = np.linalg.norm(grad, axis=1)
    unit = (grad / np.where(mag > 0, mag, 1.0)[:, None]).astype(np.float32)
    nrm32 = normals.astype(np.float32)
    mag32 = mag.astype(np.float32)
    desc = np.zeros((len(kps), dim))
    order = cKDTree(kps).indices  # spatially coherent chunks make the pair search cheaper
    step = 4096
    for k0 in range(0, len(kps), step):
        kp = kps[order[k0:k0 + step]]
        pr = cKDTree(kp).sparse_distance_matrix(tree, rad, output_type="ndarray")
        sel = (pr["v"] > 1e-9) & (mag[pr["j"]] > 0)
        i, j, d = pr["i"][sel], pr["j"][sel], pr["v"][sel].astype(np.float32)
        # offsets in float64, then float32: precise for georeferenced clouds, and independent
        # of the rest of the cloud (a tile gives the same descriptors as the whole cloud)
        r = (xyz[j] - kp[i]).astype(np.float32)
        rn, rg = np.einsum("qi,qi->q", r, nrm32[j]), np.einsum("qi,qi->q", r, unit[j])
        rt = np.sqrt(np.maximum(d * d - rn * rn, 0.0))  # radial length in the tangent plane
        cos = np.where(rt > 0, rg / np.where(rt > 0, rt, 1.0), 1.0)
        gpos = np.arccos(np.clip(cos, -1.0, 1.0)) * (nbins / np.pi)
        dpos = d * (nr / rad)
        d0, g0 = dpos.astype(np.int64), gpos.astype(np.int64)
        w = mag32[j]
        wd1 = w * (dpos - d0)
        fg = gpos - g0
        base = i * wide + d0 * nbins
        acc = np.zeros(len(kp) * wide)
        for off, wd in ((0, w - wd1), (nbins, wd1)):
            for gg, wg in ((g0 % nbins, 1.0 - fg), ((g0 + 1) % nbins, fg)):
                acc += np.bincount(base + off + gg, wd * wg, len(kp) * wide)
        acc = acc.reshape(len(kp), nr + 2, nbins)[:, :nr]
        desc[order[k0:k0 + step]] = acc.reshape(len(kp), dim)
    norm = np.linalg.norm(desc, axis=1, keepdims=True)
    return (desc / np.where(norm > 0, norm, 1.0)).astype(np.float32)
