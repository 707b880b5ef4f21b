import math

import numpy as np

from core.geometry import Pose, matrix_from_quat_wxyz, project_to_so3, quat_wxyz_from_matrix
from core.metrics import pose_errors, rotation_error_deg, summarize


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def test_rotation_error_degrees_not_radians():
    assert math.isclose(rotation_error_deg(np.eye(3), rot_z(10.0)), 10.0, abs_tol=1e-9)
    assert math.isclose(rotation_error_deg(rot_z(30), rot_z(-60)), 90.0, abs_tol=1e-9)


def test_rotation_error_on_non_orthonormal_input():
    # 7-Scenes style scale error of ~1e-4 alone would add ~1 deg to a trace-based error
    R = rot_z(0.0) * (1 + 2e-4)
    assert rotation_error_deg(R, np.eye(3)) < 1e-6
    R2 = rot_z(3.0) @ np.diag([1 - 1.5e-4, 1 + 1e-4, 1.0])
    assert math.isclose(rotation_error_deg(np.eye(3), R2), 3.0, abs_tol=1e-3)
    biased = math.degrees(math.acos(np.clip((np.trace(rot_z(0.3) * (1 - 1e-4)) - 1) / 2, -1, 1)))
    assert biased > 0.9  # why orthonormalising matters
    assert math.isclose(rotation_error_deg(np.eye(3), rot_z(0.3) * (1 - 1e-4)), 0.3, abs_tol=1e-3)


def test_quaternion_roundtrip_and_so3_projection():
    R = project_to_so3(rot_z(40) + 1e-3)
    q = quat_wxyz_from_matrix(R)
    assert q[0] >= 0
    assert math.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(matrix_from_quat_wxyz(q), R, atol=1e-9)


def test_summary_counts_unlocalized_as_infinite():
    gt = Pose(np.eye(3), np.zeros(3))
    est = Pose(rot_z(1.0), np.array([0.03, 0.0, 0.0]))
    e1 = pose_errors(gt, est)
    e2 = pose_errors(gt, None)
    assert math.isclose(e1[0], 0.03)
    assert math.isclose(e1[1], 1.0)
    assert e2 == (math.inf, math.inf)
    s = summarize([e1[0], e2[0]], [e1[1], e2[1]], [10.0, 20.0], [True, False])
    assert s["localized_fraction"] == 0.5
    assert s["within_5cm_5deg"] == 0.5
    assert s["position_m"]["p90"] == math.inf
    assert math.isclose(s["position_m"]["p25"], 0.03)
