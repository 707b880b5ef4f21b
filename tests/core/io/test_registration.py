"""Colour-to-depth registration model (core.io.importers.registration)."""

from __future__ import annotations

import numpy as np

from core.geometry import Pose
from core.io.importers.registration import ColorRegistration


def test_registration_model_maps_pixels() -> None:
    reg = ColorRegistration(525.0, 525.0, 315.0, 237.0, -0.03, 0.0)
    uc, vc = reg.color_pixels(np.array([320.0]), np.array([240.0]), np.array([1.5]))
    np.testing.assert_allclose([uc[0], vc[0]], [315.0 - 525 * 0.03 / 1.5, 237.0])
    pose = Pose(np.eye(3), np.zeros(3))
    np.testing.assert_allclose(reg.color_pose(pose).t, [-0.03, 0.0, 0.0])
