"""OpenCV cam_from_world -> ARKit/ARCore world_from_camera."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry import Pose, matrix_from_quat_wxyz
from core.query.conventions import arcore_pose, arkit_world_from_camera, cam_from_world_from_arkit


def random_pose(rng: np.random.Generator) -> Pose:
    q = rng.normal(size=4)
    R = matrix_from_quat_wxyz(q / np.linalg.norm(q))
    return Pose(R, rng.normal(size=3))


def test_identity_pose() -> None:
    T = arkit_world_from_camera(Pose(np.eye(3), np.zeros(3)))
    np.testing.assert_allclose(T, np.diag([1.0, -1.0, -1.0, 1.0]))
    # ARKit looks along its -z: that is OpenCV's +z, the world's +z here
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, -1], [0, 0, 1])


def test_axes_and_points_agree_with_opencv_pose() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = random_pose(rng)
        T = arkit_world_from_camera(pose)
        R_wc = pose.R.T
        np.testing.assert_allclose(T[:3, 3], pose.center)
        np.testing.assert_allclose(T[:3, 0], R_wc[:, 0])    # right = right
        np.testing.assert_allclose(T[:3, 1], -R_wc[:, 1])   # up = -down
        np.testing.assert_allclose(T[:3, 2], -R_wc[:, 2])   # backward = -forward
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
        # a world point in front of the OpenCV camera (z > 0) is at -z for ARKit
        X = pose.center + R_wc @ np.array([0.3, -0.2, 2.0])
        x_ar = np.linalg.inv(T) @ np.append(X, 1.0)
        np.testing.assert_allclose(x_ar[:3], [0.3, 0.2, -2.0], atol=1e-9)


def test_round_trip_and_arcore_quaternion() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = random_pose(rng)
        T = arkit_world_from_camera(pose)
        back = cam_from_world_from_arkit(T)
        np.testing.assert_allclose(back.R, pose.R, atol=1e-12)
        np.testing.assert_allclose(back.t, pose.t, atol=1e-12)
        t, (x, y, z, w) = arcore_pose(pose)
        np.testing.assert_allclose(t, pose.center)
        np.testing.assert_allclose(matrix_from_quat_wxyz(np.array([w, x, y, z])), T[:3, :3],
                                   atol=1e-9)


def test_world_from_cam_is_the_inverse_pose_in_xyzw_order() -> None:
    from core.query.conventions import world_from_cam

    R = Rotation.from_rotvec([0.3, -0.7, 0.2]).as_matrix()
    pose = Pose(R, np.array([0.5, -1.0, 2.0]))
    position, (x, y, z, w) = world_from_cam(pose)
    np.testing.assert_allclose(position, -R.T @ pose.t, atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat_wxyz(np.array([w, x, y, z])), R.T, atol=1e-12)
    # a camera point along its optical axis lands where the map point is
    p_cam = np.array([0.0, 0.0, 3.0])
    np.testing.assert_allclose(R.T @ p_cam + position, pose.inverse_matrix()[:3, :3] @ p_cam
                               + pose.inverse_matrix()[:3, 3], atol=1e-12)
