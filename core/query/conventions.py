"""Pose conventions for AR clients and robots.

scanloc's pose is ``cam_from_world`` with OpenCV camera axes: x right, y down, z forward
(the viewing direction). ARKit (``ARCamera.transform``) and ARCore (``Camera.getPose()``) use
the OpenGL camera convention instead: x right, y up, the camera looking along -z. Both are
rotations of each other by 180 degrees about the camera's x axis:

    x_arkit_cam = F @ x_opencv_cam,  F = diag(1, -1, -1)

so ``world_from_camera_arkit = world_from_camera_opencv @ diag(1, -1, -1, 1)``. The world
frame is the map's own (the frame of the scan's point cloud, metres); it is not gravity-aligned
unless the scan is. To place AR content, a client composes this with its own session pose:
``arworld_from_map = arworld_from_camera_at_capture @ inverse(arkit_world_from_camera)``.

Matrices here are numpy arrays indexed ``T[row, col]`` and act on column vectors
(``p_world = T @ [x, y, z, 1]``); the translation is ``T[:3, 3]``. The service returns them as
row-major nested lists (``T[row][col]``). ARKit's ``simd_float4x4`` and ARCore's / OpenGL's
``float[16]`` are column-major: build them from the transpose (ARKit
``columns.3 = (T[0][3], T[1][3], T[2][3], 1)``; ARCore ``Pose(translation, quaternion)``
can instead use ``arcore_pose`` below).
"""

from __future__ import annotations

import numpy as np

from core.geometry import Pose, quat_wxyz_from_matrix

OPENCV_TO_ARKIT = np.diag([1.0, -1.0, -1.0])  # camera axes: y down -> y up, z fwd -> -z fwd


def arkit_world_from_camera(cam_from_world: Pose) -> np.ndarray:
    """(4, 4) world_from_camera in the ARKit/ARCore camera convention (x right, y up, -z fwd)."""
    T = np.eye(4)
    T[:3, :3] = cam_from_world.R.T @ OPENCV_TO_ARKIT  # F is its own inverse
    T[:3, 3] = cam_from_world.center
    return T


def world_from_cam(cam_from_world: Pose) -> tuple[list[float], list[float]]:
    """(position xyz m, quaternion xyzw) of the camera in the map frame, OpenCV camera axes
    (x right, y down, z forward: ROS's camera optical frame): the inverse of
    ``cam_from_world``, in the (x, y, z, w) order of ROS, Eigen's coefficients, Unity and
    three.js."""
    w, x, y, z = quat_wxyz_from_matrix(cam_from_world.R.T)
    return cam_from_world.center.tolist(), [float(x), float(y), float(z), float(w)]


def cam_from_world_from_arkit(world_from_camera: np.ndarray) -> Pose:
    """Inverse of ``arkit_world_from_camera``: an ARKit-convention pose back to scanloc's."""
    T = np.asarray(world_from_camera, dtype=np.float64)
    R = (T[:3, :3] @ OPENCV_TO_ARKIT).T
    return Pose(R, -R @ T[:3, 3])


def arcore_pose(cam_from_world: Pose) -> tuple[list[float], list[float]]:
    """(translation xyz, quaternion xyzw) of the camera in the map frame, ARCore ``Pose``
    argument order (``new Pose(translation, rotation)``)."""
    T = arkit_world_from_camera(cam_from_world)
    w, x, y, z = quat_wxyz_from_matrix(T[:3, :3])
    return T[:3, 3].tolist(), [float(x), float(y), float(z), float(w)]
