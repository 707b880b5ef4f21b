"""Training set of matching 2D-3D descriptor pairs (paper, Sec. 3.2).

For each posed training image: back ray tracing of every 3D keypoint (x = K [R|t] X,
in-image, in front: ``core.geometry.project_points``); Depth Block Filtering (z-buffer the
whole cloud into a depth map, drop projected keypoints deeper than ``phi_m`` beyond the
nearest surface in their ``tau_px`` x ``tau_px`` block, and those over holes); one-to-one
pairing of the surviving projections with the image's SIFT keypoints within ``alpha_px``
(mutual nearest). Negatives pair a positive's 2D descriptor with a 3D keypoint at least
``beta_m`` away from the positive's 3D keypoint and whose 3D descriptor differs by at least
``gamma`` (L2).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from core.config import merge_config
from core.errors import InvalidInputError
from core.geometry import Camera, Pose, project_points
from core.matching.defaults import TRAININGSET as DEFAULT_CONFIG


@dataclass(frozen=True)
class ImagePairs:
    """Positive pairs of one image: ``kp2d`` indices into its SIFT keypoints and ``kp3d``
    indices into the map's 3D keypoints, ``dist_px`` their projection distance."""

    kp2d: np.ndarray
    kp3d: np.ndarray
    dist_px: np.ndarray
    n_projected: int
    n_after_dbf: int


@dataclass(frozen=True)
class TrainingSet:
    """All pairs. Positives: ``pos_desc2d`` (P, 128) float32 with ``pos_kp3d`` (P,) 3D keypoint
    indices and ``pos_image`` (P,) image indices. Negatives: ``neg_pos`` (M,) index of the
    positive whose 2D descriptor is used, ``neg_kp3d`` (M,) the mismatched 3D keypoint."""

    pos_desc2d: np.ndarray
    pos_kp3d: np.ndarray
    pos_image: np.ndarray
    neg_pos: np.ndarray
    neg_kp3d: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in
                ("pos_desc2d", "pos_kp3d", "pos_image", "neg_pos", "neg_kp3d")}

    def pairs(self, desc3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X, y): concatenated [desc2d, desc3d] rows (P+M, 128+D) float32 and labels."""
        X_pos = np.hstack([self.pos_desc2d, desc3d[self.pos_kp3d]])
        X_neg = np.hstack([self.pos_desc2d[self.neg_pos], desc3d[self.neg_kp3d]])
        y = np.r_[np.ones(len(X_pos), np.int8), np.zeros(len(X_neg), np.int8)]
        return np.vstack([X_pos, X_neg]).astype(np.float32), y


def zbuffer(K: np.ndarray, pose: Pose, xyz: np.ndarray, width: int, height: int) -> np.ndarray:
    """Depth map (height, width) float64 metres of the nearest cloud point per pixel; inf = hole.

    Pixels are the projections rounded to whole numbers (paper, Eq. 9 and text); points not
    in front of the camera (``core.geometry.project_points``) are left out."""
    uv, z, front = project_points(K, pose.transform(xyz))
    z = z[front]
    u, v = np.rint(uv[front, 0]), np.rint(uv[front, 1])
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    flat = v[ok].astype(np.int64) * width + u[ok].astype(np.int64)
    depth = np.full(width * height, np.inf)
    np.minimum.at(depth, flat, z[ok])
    return depth.reshape(height, width)


def block_min(depth: np.ndarray, tau: int) -> np.ndarray:
    """Minimum over a tau x tau block around each pixel (inf where the block is empty)."""
    import cv2

    d32 = np.where(np.isfinite(depth), depth, np.finfo(np.float32).max).astype(np.float32)
    kernel = np.ones((int(tau), int(tau)), np.uint8)
    out = cv2.erode(d32, kernel, borderType=cv2.BORDER_CONSTANT,
                    borderValue=float(np.finfo(np.float32).max)).astype(np.float64)
    out[out >= np.finfo(np.float32).max] = np.inf
    return out


def visible_keypoints(K: np.ndarray, pose: Pose, camera: Camera, kp_xyz: np.ndarray,
                      depth: np.ndarray, tau_px: int, phi_m: float
                      ) -> tuple[np.ndarray, np.ndarray, int]:
    """Back ray tracing + DBF. Returns (indices (V,), projections (V, 2), n_in_image)."""
    uv, z, front = project_points(K, pose.transform(kp_xyz))
    inside = front & (uv[:, 0] > 0) & (uv[:, 0] < camera.width - 1) \
        & (uv[:, 1] > 0) & (uv[:, 1] < camera.height - 1)
    idx = np.flatnonzero(inside)
    bm = block_min(depth, tau_px)
    u = np.clip(np.rint(uv[idx, 0]).astype(int), 0, camera.width - 1)
    v = np.clip(np.rint(uv[idx, 1]).astype(int), 0, camera.height - 1)
    near = bm[v, u]
    keep = np.isfinite(near) & (z[idx] <= near + phi_m)  # empty block (hole) -> dropped
    return idx[keep], uv[idx[keep]], len(idx)


def pair_one_to_one(proj: np.ndarray, kp2d: np.ndarray, alpha: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual-nearest pairs within alpha px: returns (i_proj, i_2d, dist), one-to-one."""
    if len(proj) == 0 or len(kp2d) == 0:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0)
    d_p, nn_p = cKDTree(kp2d).query(proj, k=1, distance_upper_bound=alpha)
    _d_k, nn_k = cKDTree(proj).query(kp2d, k=1, distance_upper_bound=alpha)
    i_p = np.flatnonzero(np.isfinite(d_p) & (d_p < alpha))
    i_k = nn_p[i_p]
    mutual = nn_k[i_k] == i_p
    return i_p[mutual], i_k[mutual], d_p[i_p[mutual]]


def pairs_for_image(camera: Camera, pose: Pose, cloud_xyz: np.ndarray, kp_xyz: np.ndarray,
                    kp2d_xy: np.ndarray, config: Mapping[str, Any] | None = None,
                    depth: np.ndarray | None = None) -> ImagePairs:
    """Positive 2D-3D pairs of one training image (see module docstring). ``depth``: the
    view's ``zbuffer`` of ``cloud_xyz`` when the caller has it already."""
    cfg = merge_config(DEFAULT_CONFIG, config, "trainingset")
    if int(cfg["tau_px"]) < 1:
        raise InvalidInputError("trainingset.tau_px must be >= 1")
    K = camera.K
    if depth is None:
        depth = zbuffer(K, pose, cloud_xyz, camera.width, camera.height)
    vis, proj, n_in = visible_keypoints(K, pose, camera, kp_xyz, depth,
                                        int(cfg["tau_px"]), float(cfg["phi_m"]))
    i_p, i_k, d = pair_one_to_one(proj, kp2d_xy, float(cfg["alpha_px"]))
    return ImagePairs(i_k.astype(np.int64), vis[i_p].astype(np.int64), d, n_in, len(vis))


def sample_negatives(pos_kp3d: np.ndarray, pos_desc2d: np.ndarray, kp_xyz: np.ndarray,
                     desc3d: np.ndarray, config: Mapping[str, Any] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Negatives (neg_pos, neg_kp3d): random 3D keypoints >= beta m and >= gamma away."""
    cfg = merge_config(DEFAULT_CONFIG, config, "trainingset")
    rng = np.random.default_rng(int(cfg["seed"]))
    P, N3 = len(pos_kp3d), len(kp_xyz)
    beta, gamma = float(cfg["beta_m"]), float(cfg["gamma"])
    out_pos, out_kp = [], []
    n_rand = int(cfg["negatives_per_positive"])
    if n_rand > 0 and P > 0:
        base = np.repeat(np.arange(P), n_rand * 2)  # oversample, then filter
        cand = rng.integers(0, N3, size=len(base))
        ok = _valid_negative(pos_kp3d[base], cand, kp_xyz, desc3d, beta, gamma)
        base, cand = base[ok], cand[ok]
        # keep at most n_rand per positive
        order = np.argsort(base, kind="stable")
        base, cand = base[order], cand[order]
        keep = first_n_per_group(base, n_rand)
        out_pos.append(base[keep])
        out_kp.append(cand[keep])
    n_hard = int(cfg["hard_negatives_per_positive"])
    if n_hard > 0 and P > 1:
        # nearest other positives in 2D descriptor space whose 3D keypoint is far: the
        # confusions a descriptor shortlist produces at query time
        import faiss  # exact L2 kNN with BLAS; a k-d tree is brute force in 128-D anyway

        k = min(P, n_hard * 4 + 1)
        index = faiss.IndexFlatL2(pos_desc2d.shape[1])
        index.add(np.ascontiguousarray(pos_desc2d, np.float32))
        _, nn = index.search(np.ascontiguousarray(pos_desc2d, np.float32), k)
        base = np.repeat(np.arange(P), k)
        cand = pos_kp3d[nn.reshape(-1)]
        ok = _valid_negative(pos_kp3d[base], cand, kp_xyz, desc3d, beta, gamma)
        base, cand = base[ok], cand[ok]
        keep = first_n_per_group(base, n_hard)
        out_pos.append(base[keep])
        out_kp.append(cand[keep])
    if not out_pos:
        e = np.zeros(0, np.int64)
        return e, e
    return np.concatenate(out_pos).astype(np.int64), np.concatenate(out_kp).astype(np.int64)


def first_n_per_group(sorted_keys: np.ndarray, n: int) -> np.ndarray:
    """Mask keeping the first ``n`` entries of each run of equal keys in a sorted array."""
    rank = np.arange(len(sorted_keys)) - np.searchsorted(sorted_keys, sorted_keys)
    return rank < n


def _valid_negative(kp_a: np.ndarray, kp_b: np.ndarray, kp_xyz: np.ndarray,
                    desc3d: np.ndarray, beta: float, gamma: float) -> np.ndarray:
    far = np.linalg.norm(kp_xyz[kp_a] - kp_xyz[kp_b], axis=1) >= beta
    diff = np.linalg.norm(desc3d[kp_a] - desc3d[kp_b], axis=1) >= gamma
    return far & diff
