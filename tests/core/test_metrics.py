import math

import numpy as np
import pytest

from core.geometry import Pose, matrix_from_quat_wxyz, project_to_so3, quat_wxyz_from_matrix
from core.metrics import (
    expected_calibration_error,
    format_table,
    pose_errors,
    reliability,
    rotation_error_deg,
    summarize,
    wilson_upper,
)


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


# calibration: 6 queries; bin 0 [0, .1): 0.05 wrong; bin 1 [.1, .2): 0.1, 0.15, 0.15 with one
# right; bin 9 [.9, 1]: 0.95 and 1.0 (the closed last bin), both right
CONF = [0.05, 0.15, 0.15, 0.95, 1.0, 0.1]
RIGHT = [False, True, False, True, True, False]


def test_reliability_bins_by_hand():
    t = reliability(CONF, RIGHT, bins=10)
    assert t["count"] == [1, 3, 0, 0, 0, 0, 0, 0, 0, 2]
    assert t["accuracy"][0] == 0.0
    assert math.isclose(t["accuracy"][1], 1 / 3)
    assert t["accuracy"][9] == 1.0
    assert math.isclose(t["mean_confidence"][1], 0.4 / 3)
    assert math.isclose(t["mean_confidence"][9], 0.975)
    assert t["mean_confidence"][2] is None
    assert t["accuracy"][5] is None
    assert len(t["edges"]) == 11
    assert t["edges"][0] == 0.0
    assert t["edges"][-1] == 1.0


def test_reliability_edges_left_closed_and_bin_count():
    t = reliability([0.0, 0.5, 0.4999, 1.0], [True, True, False, False], bins=2)
    assert t["count"] == [2, 2]
    assert t["accuracy"] == [0.5, 0.5]
    assert math.isclose(t["mean_confidence"][1], 0.75)


def test_expected_calibration_error_by_hand():
    # 1/6 |0 - .05| + 3/6 |1/3 - .4/3| + 2/6 |1 - .975| = .05/6 + .1 + .05/6
    assert math.isclose(expected_calibration_error(CONF, RIGHT), 0.05 / 3 + 0.1)
    assert expected_calibration_error([0.0, 1.0], [False, True]) == 0.0
    assert math.isclose(expected_calibration_error([0.9] * 4, [True, False, False, False]), 0.65)
    assert math.isnan(expected_calibration_error([], []))


def test_calibration_rejects_bad_input():
    with pytest.raises(ValueError, match="length"):
        reliability([0.5], [True, False])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        reliability([1.5], [True])
    with pytest.raises(ValueError, match="bins"):
        reliability([0.5], [True], bins=0)


def test_wilson_upper_by_hand():
    # k = 0: z^2 / (n + z^2) = 3.8416 / 23.8416
    assert math.isclose(wilson_upper(0, 20), 0.161130, abs_tol=1e-6)
    # p = .5, n = 10: (.5 + .19208 + 1.96 sqrt(.025 + .009604)) / 1.38416
    assert math.isclose(wilson_upper(5, 10), 0.763410, abs_tol=1e-6)
    assert math.isclose(wilson_upper(10, 10), 1.0)
    assert wilson_upper(0, 0) == 1.0
    assert wilson_upper(0, 1000) < wilson_upper(0, 100) < wilson_upper(1, 100)
    with pytest.raises(ValueError, match="k <= n"):
        wilson_upper(3, 2)


def test_the_median_is_inf_once_half_the_queries_failed_and_the_table_is_honest():
    """Issue 30 item 6: evaluate showed a finite median with half the queries lost, median and
    P50 as two columns, and 'latency p50 nan ms' for a pose file."""
    half = summarize([0.01, 0.02, math.inf, math.inf], [0.1, 0.2, math.inf, math.inf], [],
                     [True, True, False, False])
    assert half["median_position_m"] == math.inf
    assert half["position_m"]["p50"] == math.inf
    fewer = summarize([0.01, 0.02, 0.03, math.inf], [0.1, 0.2, 0.3, math.inf], [5.0] * 4,
                      [True, True, True, False])
    assert math.isclose(fewer["median_position_m"], 0.02)
    table = format_table(half)
    assert table.splitlines()[0].split() == ["error", "median", "(P50)", "P25", "P75", "P90"]
    assert "nan" not in table
    assert "latency not measured" in table
    assert "latency p50 5 ms" in format_table(fewer)
