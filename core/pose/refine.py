"""Guided refinement: exact correspondences around the coarse pose (beyond the paper).

The paper's matches pair a query keypoint with a 3D keypoint whose training projections lay
within alpha = 5 px of a training SIFT keypoint, so even correct matches carry pixels of
structural slack. After the paper's pose (MLESAC + P3P + refinement), this stage:

1. takes the ``views`` training views nearest the coarse pose (camera centre distance plus
   ``angle_weight_m`` metres per radian between optical axes, axes at most
   ``max_view_angle_deg`` apart);
2. projects their lifted SIFT keypoints (``core.build.lift``: each training keypoint on its
   own ray at the cloud's depth) into the query with the coarse pose;
3. matches every query keypoint to the lifted keypoints projected within ``radius_px`` of it
   by SIFT descriptor distance: the best, if it beats the nearest one from another 3D place
   (more than ``distinct_m`` away) by ``ratio``, one query keypoint per lifted keypoint;
4. solves the pose from those matches with PoseLib LO-RANSAC (threshold ``threshold_px``,
   Cauchy bundle adjustment), seeded with the coarse pose.
   With ``view_offsets`` the pose is then re-solved with one 2D offset per training view
   (``solve_view_offsets``); with ``learned_weight`` > 0 that final solve also fits the learned
   matches within their threshold of the RANSAC pose, each weighted ``learned_weight``
   against a guided match: the guided matches are precise but inherit the training poses'
   error, shared by every view where the scan's colour registration is off, which per-view
   offsets cannot remove; the learned matches come from the cloud itself and carry pixels of
   noise but no such bias.

The refined pose is kept only when it is at least as well supported as the coarse one, both
scored on the same matches by the MSAC cost (truncated squared reprojection error, lower is
better): ``sum min(e^2 / T^2, 1)`` over the learned matches (T = their pose threshold) plus
the same over the guided matches (T = ``threshold_px``); a match behind the camera costs 1.
So a refinement never returns a worse-supported pose than its input. (A count of inliers
would not do: around a good coarse pose nearly every guided match is already an inlier.)

Pixels and thresholds here are in the caller's (input) image.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import poselib
from scipy.spatial import cKDTree

from core.config import merge_config
from core.errors import InvalidInputError
from core.features.lifted import LiftedFeatures
from core.geometry import Camera, Pose, project_points, view_distance
from core.pose.defaults import REFINE as DEFAULT_CONFIG
from core.pose.estimate import (
    from_poselib,
    poselib_camera,
    reprojection_residuals,
    to_poselib,
)

MIN_DEPTH_M = 0.05  # lifted points nearer the camera than this are not projected (behind / at it)
# the per-view offsets are fitted on the matches within OFFSET_BAND x threshold_px of the pose
# (the rest are outliers to them), each view with at least MIN_PER_VIEW such matches
OFFSET_BAND = 3.0
MIN_PER_VIEW = 8

@dataclass(frozen=True)
class Refinement:
    """Outcome of ``refine_pose``. ``cam_from_world`` is the refined pose when ``accepted``,
    else the input pose. ``num_matches`` guided matches, ``num_inliers`` of them within
    ``threshold_px`` of the returned pose; ``cost_before`` / ``cost_after`` the MSAC cost
    (module docstring; lower = better supported) of the input and the candidate pose, NaN
    when no candidate was solved; ``reason`` when not accepted."""

    cam_from_world: Pose
    accepted: bool
    num_matches: int
    num_inliers: int
    cost_before: float
    cost_after: float
    reason: str | None
    view_offset_px: float = float("nan")  # core.pose.refine.view_offset_px of the candidate
    # the guided matches of the last round: query keypoint indices (M,) and their lifted
    # points (M, 3) m (None when none were made)
    keypoint_index: np.ndarray | None = None
    points3d: np.ndarray | None = None


def check_config(cfg: Mapping[str, Any]) -> None:
    pos = ("radius_px", "threshold_px", "distinct_m", "max_descriptor_distance",
           "angle_weight_m", "max_view_angle_deg", "learned_weight")
    for key in pos:
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or v < 0 or (v == 0 and key not in ("angle_weight_m", "learned_weight")):
            raise InvalidInputError(f"refine.{key} must be a positive number, got {v!r}")
    r = cfg["ratio"]
    if isinstance(r, bool) or not isinstance(r, int | float) or not 0 < r <= 1:
        raise InvalidInputError(f"refine.ratio must be in (0, 1], got {r!r}")
    for key, low in (("views", 1), ("neighbours", 2), ("max_iterations", 1),
                     ("min_inliers", 4), ("seed", 0)):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise InvalidInputError(f"refine.{key} must be an integer >= {low}, got {v!r}")
    for key in ("enabled", "view_offsets"):
        if not isinstance(cfg[key], bool):
            raise InvalidInputError(f"refine.{key} must be true or false")


def nearest_views(lifted: LiftedFeatures, pose: Pose, cfg: Mapping[str, Any]) -> np.ndarray:
    """Indices of the training views nearest ``pose`` (see the module docstring)."""
    if len(lifted.view_center) == 0:
        return np.zeros(0, np.int64)
    d, ang = view_distance(pose, lifted.view_center, lifted.view_axis,
                           float(cfg["angle_weight_m"]))
    ok = np.flatnonzero(ang <= math.radians(float(cfg["max_view_angle_deg"])))
    return ok[np.argsort(d[ok], kind="stable")[: int(cfg["views"])]]


def guided_matches(pose: Pose, keypoints: np.ndarray, descriptors: np.ndarray, camera: Camera,
                   lifted: LiftedFeatures, views: np.ndarray, cfg: Mapping[str, Any]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Query keypoint indices (M,) and lifted keypoint indices (M,) matched around ``pose``."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(views) == 0 or len(keypoints) == 0:
        return empty
    sel = np.concatenate([np.arange(lifted.offsets[v], lifted.offsets[v + 1]) for v in views])
    uv, z, _ = project_points(camera, pose.transform(lifted.xyz[sel]))
    rad = float(cfg["radius_px"])
    inside = (z > MIN_DEPTH_M) & (uv[:, 0] > -rad) & (uv[:, 0] < camera.width + rad) \
        & (uv[:, 1] > -rad) & (uv[:, 1] < camera.height + rad)
    sel, uv = sel[inside], uv[inside]
    if len(sel) < 2:
        return empty
    k = min(int(cfg["neighbours"]), len(sel))
    dpx, j = cKDTree(uv).query(keypoints, k=k, distance_upper_bound=rad)
    dpx, j = np.atleast_2d(dpx), np.atleast_2d(j)
    valid = np.isfinite(dpx)  # (N, k); j == len(sel) where missing
    cand = sel[np.where(valid, j, 0)]  # (N, k) lifted indices
    dq = np.asarray(descriptors, np.float32)
    n_idx, k_idx = np.nonzero(valid)  # only the pairs within the radius
    li_v = cand[n_idx, k_idx]
    dots = np.einsum("md,md->m", dq[n_idx], lifted.descriptors[li_v].astype(np.float32))
    d2 = np.full(valid.shape, np.inf, np.float32)
    d2[n_idx, k_idx] = np.maximum(2.0 - 2.0 * dots * lifted.inverse_norms[li_v], 0.0)
    best = np.argmin(d2, axis=1)
    rows = np.arange(len(dq))
    b2 = d2[rows, best]
    diff = lifted.xyz[cand] - lifted.xyz[cand[rows, best]][:, None, :]
    far = np.einsum("nkc,nkc->nk", diff, diff) > float(cfg["distinct_m"]) ** 2
    s2 = np.where(far & valid, d2, np.inf).min(axis=1)
    ratio2 = float(cfg["ratio"]) ** 2
    ok = np.isfinite(b2) & (b2 <= float(cfg["max_descriptor_distance"]) ** 2)
    ok &= ~np.isfinite(s2) | (b2 < ratio2 * s2)
    i2 = np.flatnonzero(ok)
    li = cand[i2, best[i2]]
    order = np.argsort(b2[i2], kind="stable")  # one query keypoint per lifted keypoint
    _, first = np.unique(li[order], return_index=True)
    keep = np.sort(order[first])
    return i2[keep].astype(np.int64), li[keep].astype(np.int64)


def _view_medians(r: np.ndarray, mask: np.ndarray, view: np.ndarray,
                  min_per_view: int = MIN_PER_VIEW) -> dict[int, np.ndarray]:
    """Median residual (2,) px of each view with at least ``min_per_view`` matches in ``mask``."""
    out = {}
    for v in np.unique(view[mask]):
        sel = mask & (view == v)
        if sel.sum() >= min_per_view:
            out[int(v)] = np.median(r[sel], axis=0)
    return out


def view_debiased(pose: Pose, uv: np.ndarray, X: np.ndarray, camera: Camera, thr: float,
                  view: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (N, 2) px of ``pose`` (NaN where not in front) and in-front mask (N,). With
    ``view`` (N,) the training view of each match, each view's median residual among its
    matches within ``OFFSET_BAND`` ``thr`` (views with at least ``MIN_PER_VIEW``), minus the
    mean of those medians (the zero-sum gauge of ``solve_view_offsets``), is taken off its
    residuals."""
    p, _, front = project_points(camera, pose.transform(X))
    r = p - uv
    if view is None or len(uv) == 0:
        return r, front
    meds = _view_medians(r, front & (np.sum(r * r, axis=1) < (OFFSET_BAND * thr) ** 2), view)
    if len(meds) >= 2:
        mean = np.mean(list(meds.values()), axis=0)
        for v, med in meds.items():
            r[view == v] -= med - mean
    return r, front


def view_offset_px(pose: Pose, uv: np.ndarray, X: np.ndarray, view: np.ndarray,
                   camera: Camera, thr: float, min_per_view: int = MIN_PER_VIEW) -> float:
    """How far the training views disagree under ``pose``: for each view with at least
    ``min_per_view`` guided inliers (error < ``thr`` px), the norm of its inliers' median
    residual vector (px); the median of these over views (0 when fewer than two views).
    Views whose poses agree with each other and the cloud leave zero-mean residuals; a view
    whose pose is off shifts all its points alike."""
    if len(uv) == 0:
        return 0.0
    p, _, front = project_points(camera, pose.transform(X))
    r = p - uv
    meds = _view_medians(r, front & (np.sum(r * r, axis=1) < thr * thr), view, min_per_view)
    offs = [float(np.linalg.norm(m)) for m in meds.values()]
    return float(np.median(offs)) if len(offs) >= 2 else 0.0


def solve_view_offsets(uv: np.ndarray, X: np.ndarray, view: np.ndarray, camera: Camera,
                       init: Pose, scale: float, iterations: int = 10,
                       anchor: tuple[np.ndarray, np.ndarray, float, float] | None = None
                       ) -> tuple[Pose, np.ndarray, np.ndarray]:
    """Pose and one 2D offset per training view, jointly (robust Gauss-Newton, Huber at
    ``scale`` px): residual_i = project(pose, X_i) - uv_i + offset[view_i], with the offsets
    summing to zero. A training view whose pose is off shifts all its lifted points in the
    query image alike; its offset absorbs that, and the zero-sum gauge makes the pose the
    views' consensus (independent view errors average out instead of the view with most
    matches pulling the pose). ``anchor`` (uv (K, 2) px, X (K, 3) m, weight, Huber scale px):
    further matches fitted without an offset, each weighted ``weight`` (the learned matches,
    whose 3D points come from the cloud and not from a training pose).
    Returns (pose, offsets (V, 2) px, the views (V,))."""
    vids, inv = np.unique(view, return_inverse=True)
    nv = len(vids)
    R, t = init.R.copy(), init.t.copy()
    off = np.zeros((nv, 2))
    n = 6 + 2 * nv
    C = np.zeros((2, n))  # sum of offsets = 0
    C[0, 6::2] = C[1, 7::2] = 1.0
    for _ in range(iterations):
        r, J, valid = reprojection_residuals(R, t, uv, X, camera)
        r = r + off[inv]
        e = np.linalg.norm(r, axis=1)
        w = np.where(valid, np.minimum(1.0, scale / np.maximum(e, 1e-9)), 0.0)
        # normal equations by blocks: pose (6), then the offsets (2 per view, identity rows)
        WJ = w[:, None, None] * J  # (M, 2, 6)
        H = np.zeros((n, n))
        H[:6, :6] = np.einsum("mki,mkj->ij", WJ, J)
        per_view = np.zeros((nv, 2, 6))
        np.add.at(per_view, inv, WJ)
        H[6:, :6] = per_view.reshape(2 * nv, 6)
        H[:6, 6:] = H[6:, :6].T
        H[6:, 6:] = np.diag(np.repeat(np.bincount(inv, weights=w, minlength=nv), 2))
        H += 1e-9 * np.eye(n)
        g = np.zeros(n)
        g[:6] = np.einsum("mki,mk->i", WJ, r)
        if anchor is not None and len(anchor[0]):
            ra, Ja, va = reprojection_residuals(R, t, anchor[0], anchor[1], camera)
            ea = np.linalg.norm(ra, axis=1)
            wa = np.where(va, anchor[2] * np.minimum(1.0, anchor[3] / np.maximum(ea, 1e-9)), 0.0)
            WJa = wa[:, None, None] * Ja
            H[:6, :6] += np.einsum("mki,mkj->ij", WJa, Ja)
            g[:6] += np.einsum("mki,mk->i", WJa, ra)
        g[6::2] = np.bincount(inv, weights=w * r[:, 0], minlength=nv)
        g[7::2] = np.bincount(inv, weights=w * r[:, 1], minlength=nv)
        K = np.block([[H, C.T], [C, np.zeros((2, 2))]])
        rhs = -np.concatenate([g, C @ np.concatenate([np.zeros(6), off.ravel()])])
        try:
            d = np.linalg.solve(K, rhs)[:n]
        except np.linalg.LinAlgError:
            break
        dR, _ = cv2.Rodrigues(d[:3])
        R, t = dR @ R, t + d[3:6]
        off = off + d[6:].reshape(nv, 2)
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(R))):
            return init, np.zeros((nv, 2)), vids  # diverged: keep the start
        if np.linalg.norm(d) < 1e-9:
            break
    return Pose(R, t).orthonormalized(), off, vids


def _support(pose: Pose, uv: np.ndarray, X: np.ndarray, camera: Camera, thr: float,
             view: np.ndarray | None) -> tuple[float, int]:
    """(MSAC cost, inlier count) of the guided matches, from one ``view_debiased`` pass."""
    if len(uv) == 0:
        return 0.0, 0
    r, front = view_debiased(pose, uv, X, camera, thr, view)
    e2 = np.sum(r * r, axis=1) / (thr * thr)
    ok = front & np.isfinite(e2)
    return float(np.sum(np.where(ok, np.minimum(e2, 1.0), 1.0))), int(np.sum(ok & (e2 < 1.0)))


def msac_cost(pose: Pose, uv: np.ndarray, X: np.ndarray, camera: Camera, thr: float,
              view: np.ndarray | None = None) -> float:
    """``sum min(e^2 / thr^2, 1)`` over matches (N, 2) px <-> (N, 3) m; behind the camera: 1.
    With ``view``, on the view-debiased residuals (``view_debiased``)."""
    if len(uv) == 0:
        return 0.0
    r, front = view_debiased(pose, uv, X, camera, thr, view)
    e2 = np.sum(r * r, axis=1) / (thr * thr)
    return float(np.sum(np.where(front & np.isfinite(e2), np.minimum(e2, 1.0), 1.0)))


def _solve(uv: np.ndarray, X: np.ndarray, camera: Camera, init: Pose, cfg: Mapping[str, Any]
           ) -> Pose | None:
    thr = float(cfg["threshold_px"])
    ransac = {"max_reproj_error": thr, "max_iterations": int(cfg["max_iterations"]),
              "min_iterations": min(50, int(cfg["max_iterations"])), "seed": int(cfg["seed"])}
    bundle = {"loss_type": "CAUCHY", "loss_scale": thr / 2.0}
    pose, info = poselib.estimate_absolute_pose(uv, X, poselib_camera(camera), ransac, bundle,
                                                to_poselib(init))
    if int(info.get("num_inliers", 0)) == 0:
        return None
    return from_poselib(pose)


def refine_pose(coarse: Pose, keypoints: np.ndarray, descriptors: np.ndarray, camera: Camera,
                lifted: LiftedFeatures, config: Mapping[str, Any] | None = None,
                learned: tuple[np.ndarray, np.ndarray, float] | None = None) -> Refinement:
    """Refine ``coarse`` (cam_from_world) of a query with SIFT ``keypoints`` (N, 2) px and unit
    ``descriptors`` (N, 128) in the image of ``camera`` against a map's ``lifted`` keypoints.

    ``learned``: the learned matches' (points2d (M, 2) px in the same image, points3d (M, 3)
    m, inlier threshold px) for the support comparison.
    """
    cfg = merge_config(DEFAULT_CONFIG, config, "refine")
    check_config(cfg)
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    l2, l3, lthr = learned if learned is not None else (np.zeros((0, 2)), np.zeros((0, 3)), 1.0)
    thr = float(cfg["threshold_px"])
    lw = float(cfg["learned_weight"])
    pose = coarse
    views = nearest_views(lifted, pose, cfg)
    i2, li = guided_matches(pose, kp, descriptors, camera, lifted, views, cfg)
    uv, X = kp[i2], lifted.xyz[li]
    found = _solve(uv, X, camera, pose, cfg) if len(uv) >= int(cfg["min_inliers"]) else None
    if found is not None:
        pose = found
        if cfg["view_offsets"] or lw > 0:
            p, _, front = project_points(camera, pose.transform(X))
            near = front & (np.sum((p - uv) ** 2, axis=1) < (OFFSET_BAND * thr) ** 2)
            if near.sum() >= int(cfg["min_inliers"]):
                anchor = None
                if lw > 0 and len(l2):
                    pl, _, fl = project_points(camera, pose.transform(l3))
                    inl = fl & (np.sum((pl - l2) ** 2, axis=1) < lthr * lthr)
                    anchor = (l2[inl], l3[inl], lw, lthr / 2)
                # without view offsets, one view for all: the zero-sum gauge pins it at 0
                view_of = (lifted.image[li][near] if cfg["view_offsets"]
                           else np.zeros(int(near.sum()), np.int64))
                pose, _, _ = solve_view_offsets(uv[near], X[near], view_of, camera, pose,
                                                thr / 2, anchor=anchor)
    nan = float("nan")
    matched = {"keypoint_index": i2, "points3d": X} if len(uv) else {}
    if len(uv) < int(cfg["min_inliers"]) or pose is coarse:
        n_in = _support(coarse, uv, X, camera, thr, None)[1]
        return Refinement(coarse, False, len(uv), n_in, nan, nan,
                          f"too few guided matches ({len(uv)})", nan, **matched)
    view = lifted.image[li] if cfg["view_offsets"] else None
    c_before, n_before = _support(coarse, uv, X, camera, thr, view)
    c_after, n_after = _support(pose, uv, X, camera, thr, view)
    before = msac_cost(coarse, l2, l3, camera, lthr) + c_before
    after = msac_cost(pose, l2, l3, camera, lthr) + c_after
    offset = view_offset_px(pose, uv, X, lifted.image[li], camera, thr)
    reason = None
    if n_after < int(cfg["min_inliers"]):
        reason = f"too few guided inliers ({n_after})"
    elif after > before:
        reason = "refined pose less supported than the coarse one"
    if reason is not None:
        return Refinement(coarse, False, len(uv), n_before, before, after, reason, offset,
                          **matched)
    return Refinement(pose, True, len(uv), n_after, before, after, None, offset, **matched)
