"""Colour-to-depth registration model and its fit (core.datasets.registration)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.datasets.registration import (
    DEPTH_CX,
    DEPTH_CY,
    DEPTH_F,
    ColorRegistration,
    measure_color_registration,
)
from core.datasets.synthetic import DEFAULT_CONFIG, make_cameras, make_world, render
from core.geometry import Camera, Pose, project

RIGID = ColorRegistration(529.0, 529.0, 318.0, 236.0, -0.025, 0.004, 0.01,
                          (0.0, 0.0, float(np.radians(0.6))))


def test_registration_model_maps_pixels() -> None:
    reg = ColorRegistration(525.0, 525.0, 315.0, 237.0, -0.03, 0.0)
    assert not reg.rigid
    uc, vc = reg.color_pixels(np.array([320.0]), np.array([240.0]), np.array([1.5]))
    np.testing.assert_allclose([uc[0], vc[0]], [315.0 - 525 * 0.03 / 1.5, 237.0])
    pose = Pose(np.eye(3), np.zeros(3))
    np.testing.assert_allclose(reg.color_pose(pose).t, [-0.03, 0.0, 0.0])


def test_rigid_model_agrees_with_the_colour_pose() -> None:
    """A world point seen by the depth camera at (u, v, z) projects, with the colour camera's
    pose and intrinsics, to the pixel color_pixels gives; depth_pose inverts color_pose."""
    rng = np.random.default_rng(0)
    rvec = rng.normal(size=3) * 0.3
    depth = Pose(cv2.Rodrigues(rvec)[0], rng.normal(size=3))
    X = depth.center + (depth.R.T @ np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 4, 50)].T).T
    K_depth = np.array([[DEPTH_F, 0, DEPTH_CX], [0, DEPTH_F, DEPTH_CY], [0, 0, 1.0]])
    uv, z = project(K_depth, depth, X)
    uc, vc = RIGID.color_pixels(uv[:, 0], uv[:, 1], z)
    uv_c, _ = project(RIGID.camera().K, RIGID.color_pose(depth), X)
    np.testing.assert_allclose(np.c_[uc, vc], uv_c, atol=1e-6)
    back = RIGID.depth_pose(RIGID.color_pose(depth))
    np.testing.assert_allclose(back.R, depth.R, atol=1e-12)
    np.testing.assert_allclose(back.t, depth.t, atol=1e-12)


@pytest.fixture(scope="module")
def rigid_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    """Frames of the synthetic room: exact depth and colour rendered through RIGID."""
    room = DEFAULT_CONFIG | {"n_train": 6, "n_query": 0}
    world = make_world(3, room)
    depth_cam = Camera(DEPTH_F, DEPTH_F, DEPTH_CX, DEPTH_CY, 640, 480)
    poses, _ = make_cameras(world, depth_cam, room, 3)
    out = []
    for pose in poses:
        _, z, _ = render(world, depth_cam, pose)
        rgb, _, _ = render(world, RIGID.camera(), RIGID.color_pose(pose))
        out.append((np.ascontiguousarray(rgb[:, :, ::-1]), np.where(np.isfinite(z), z, 0.0)))
    return out


def _mapping_gap(a: ColorRegistration, b: ColorRegistration) -> float:
    """Mean pixel distance between two registrations' mappings over depth pixels at 1-3 m."""
    u, v = np.meshgrid(np.linspace(20, 620, 16), np.linspace(20, 460, 12))
    gaps = []
    for z in (1.0, 2.0, 3.0):
        ua, va = a.color_pixels(u, v, np.full_like(u, z))
        ub, vb = b.color_pixels(u, v, np.full_like(u, z))
        gaps.append(np.hypot(ua - ub, va - vb))
    return float(np.mean(gaps))


def test_fit_recovers_a_rigid_registration(
        rigid_frames: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """The rigid fit finds the roll and, within a pixel, the mapping (pitch and yaw trade
    against the principal point); the translation-only model cannot express the roll."""
    reg, cost = measure_color_registration(iter(rigid_frames))
    flat, flat_cost = measure_color_registration(iter(rigid_frames), rigid=False)
    assert reg.rigid
    assert not flat.rigid
    assert cost < flat_cost
    assert abs(np.degrees(reg.rotation[2]) - 0.6) < 0.15
    # (measured: 0.6 px, the yaw traded against cx, against 2.5 px)
    assert _mapping_gap(reg, RIGID) < 1.0
    assert _mapping_gap(flat, RIGID) > 2.0
