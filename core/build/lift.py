"""Training-view SIFT lifted to 3D through the cloud's depth (the guided refinement's database).

For each posed training image the cloud is z-buffered into the view (``zbuffer``: nearest
point per pixel, rounded projections, as Depth Block Filtering uses). A SIFT keypoint at
pixel (x, y) is lifted to the 3D point on its own ray at the depth of the front surface
around it: in the ``window_px`` x ``window_px`` block at the keypoint, the z-buffer depths
within ``front_rel`` (relative) of the nearest one are the front surface and their median is
the depth; a keypoint with fewer than ``min_support`` such pixels (a hole) or whose block
straddles a depth edge (the block median lies more than ``edge_rel`` behind the front) is not
lifted. Lifting keeps the keypoint's exact sub-pixel ray, so the 3D point is as precise as the
training pose and the cloud: no alpha-pixel pairing slack as in the training set.

With ``correct_poses`` a view's written pose is first re-estimated from its own training
pairs (its SIFT keypoints <-> the 3D keypoints paired with them, which come from the cloud and
not from the pose): PoseLib's robust refinement from the written pose (Cauchy loss), kept when
it moves the camera at most ``max_correction_m`` / ``max_correction_deg`` and leaves at least
``MIN_CORRECTION_PAIRS`` pairs within ``CORRECTION_INLIER_PX``. Real training poses are never
exact, and a lifted point inherits its view's pose error (0.3 deg at 2 m is 1 cm).

The stored result: core.features.lifted.LiftedFeatures (``lifted.npz``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import poselib

from core.build.defaults import LIFT as DEFAULT_CONFIG
from core.config import merge_config
from core.errors import InvalidInputError
from core.geometry import Camera, Pose, project_points, to_world
from core.matching.trainingset import zbuffer
from core.metrics import pose_errors
from core.pose.estimate import from_poselib, poselib_camera, to_poselib

# correct_poses: a view's re-estimated pose is kept only when at least MIN_CORRECTION_PAIRS of
# its training pairs reproject within CORRECTION_INLIER_PX of their keypoints under it; the
# robust refinement uses a Cauchy loss of scale CORRECTION_LOSS_PX and at most
# CORRECTION_ITERATIONS Levenberg-Marquardt steps (PoseLib)
MIN_CORRECTION_PAIRS = 30
CORRECTION_INLIER_PX = 5.0
CORRECTION_LOSS_PX = 2.0
CORRECTION_ITERATIONS = 100


def check_config(cfg: Mapping[str, Any]) -> None:
    w = cfg["window_px"]
    if isinstance(w, bool) or not isinstance(w, int) or w < 1 or w % 2 == 0:
        raise InvalidInputError(f"lift.window_px must be an odd integer >= 1, got {w!r}")
    for key in ("front_rel", "edge_rel"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < 1:
            raise InvalidInputError(f"lift.{key} must be in (0, 1), got {v!r}")
    if not isinstance(cfg["correct_poses"], bool):
        raise InvalidInputError("lift.correct_poses must be true or false")
    for key in ("max_correction_m", "max_correction_deg"):
        c = cfg[key]
        if isinstance(c, bool) or not isinstance(c, int | float) or not c >= 0:
            raise InvalidInputError(f"lift.{key} must be a number >= 0, got {c!r}")
    v = cfg["min_support"]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise InvalidInputError(f"lift.min_support must be an integer >= 1, got {v!r}")


def correct_view_pose(camera: Camera, pose: Pose, points2d: np.ndarray, points3d: np.ndarray,
                      config: Mapping[str, Any] | None = None) -> Pose:
    """``pose`` re-estimated from a view's pairs ``points2d`` (N, 2) px <-> ``points3d`` (N, 3)
    m (module docstring); the written ``pose`` when the correction is refused."""
    cfg = merge_config(DEFAULT_CONFIG, config, "lift")
    if len(points2d) < MIN_CORRECTION_PAIRS:
        return pose
    out, _ = poselib.refine_absolute_pose(np.asarray(points2d, np.float64),
                                          np.asarray(points3d, np.float64), to_poselib(pose),
                                          poselib_camera(camera),
                                          {"loss_type": "CAUCHY",
                                           "loss_scale": CORRECTION_LOSS_PX,
                                           "max_iterations": CORRECTION_ITERATIONS})
    new = from_poselib(out)
    if new is None:
        return pose
    dp, dr = pose_errors(pose, new)
    uv, _, front = project_points(camera, new.transform(points3d))
    n_in = int(np.sum(front & (np.linalg.norm(uv - points2d, axis=1) < CORRECTION_INLIER_PX)))
    if dp > float(cfg["max_correction_m"]) or dr > float(cfg["max_correction_deg"]) \
            or n_in < MIN_CORRECTION_PAIRS:
        return pose
    return new


def lift_keypoints(camera: Camera, pose: Pose, cloud_xyz: np.ndarray, keypoints: np.ndarray,
                   config: Mapping[str, Any] | None = None, depth: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Lift pixel keypoints (N, 2) of a view with ``cam_from_world`` ``pose`` to world points.

    Returns ``(index, xyz)``: indices (L,) of the lifted keypoints and their points (L, 3)
    metres (see the module docstring for the rule). ``depth``: the view's ``zbuffer`` of
    ``cloud_xyz`` under ``pose`` when the caller has it already.
    """
    cfg = merge_config(DEFAULT_CONFIG, config, "lift")
    check_config(cfg)
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if len(kp) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    if depth is None:
        depth = zbuffer(camera.K, pose, cloud_xyz, camera.width, camera.height)
    r = int(cfg["window_px"]) // 2
    u = np.rint(kp[:, 0]).astype(np.int64)
    v = np.rint(kp[:, 1]).astype(np.int64)
    off = np.arange(-r, r + 1)
    uu = np.clip(u[:, None, None] + off[None, None, :], 0, camera.width - 1)
    vv = np.clip(v[:, None, None] + off[None, :, None], 0, camera.height - 1)
    block = np.sort(depth[vv, uu].reshape(len(kp), -1), axis=1)  # (N, w*w), inf = no point
    rows = np.arange(len(kp))
    zmin = block[:, 0]
    n_finite = np.isfinite(block).sum(axis=1)
    with np.errstate(invalid="ignore"):
        support = (block <= zmin[:, None] * (1.0 + float(cfg["front_rel"]))).sum(axis=1)
    support = np.minimum(support, n_finite)
    z = block[rows, np.maximum(support - 1, 0) // 2]  # lower median of the front surface
    med_all = block[rows, np.maximum(n_finite - 1, 0) // 2]  # of every depth in the block
    ok = (n_finite > 0) & (support >= max(1, int(cfg["min_support"])))
    with np.errstate(invalid="ignore"):
        ok &= med_all - zmin <= float(cfg["edge_rel"]) * zmin
    idx = np.flatnonzero(ok)
    rays = np.column_stack([(kp[idx, 0] - camera.cx) / camera.fx,
                            (kp[idx, 1] - camera.cy) / camera.fy, np.ones(len(idx))])
    return idx.astype(np.int64), to_world(pose.R, pose.t, rays * z[idx, None])
