"""Tests for core.pose.mlesac: the MLESAC likelihood, residuals and samplers."""

from __future__ import annotations

import numpy as np

from core.geometry import Camera, Pose
from core.pose.mlesac import (
    CHI2_2DOF_95,
    mlesac_negative_log_likelihood,
    sigma_from_threshold,
    sq_errors,
)

CAM = Camera(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)


def test_sigma_gives_95_percent_of_inliers_within_threshold() -> None:
    sigma = sigma_from_threshold(8.0)
    assert np.isclose(sigma * np.sqrt(CHI2_2DOF_95), 8.0)
    rng = np.random.default_rng(0)
    e = np.linalg.norm(rng.normal(0.0, sigma, (200_000, 2)), axis=1)
    assert abs(np.mean(e < 8.0) - 0.95) < 0.005


def test_sq_errors_projects_and_flags_points_behind() -> None:
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 2.0]))
    X = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 1.0], [0.0, 0.0, -3.0]])  # last: behind
    uv = np.array([[319.5, 239.5], [319.5 + 525 * 0.1 / 3 + 3.0, 239.5 - 525 * 0.2 / 3],
                   [0.0, 0.0]])
    e2, valid = sq_errors(pose.R[None], pose.t[None], uv, X, CAM)
    assert e2.shape == (1, 3)
    assert valid.tolist() == [[True, True, False]]
    assert np.allclose(e2[0, :2], [0.0, 9.0])
    assert np.isinf(e2[0, 2])

def test_mlesac_likelihood_is_not_inlier_counting() -> None:
    sigma, area = sigma_from_threshold(8.0), 640.0 * 480.0
    outliers = np.full(50, 1e4)  # same 50 outliers for both hypotheses
    tight = np.concatenate([np.full(50, 0.5**2), outliers])
    loose = np.concatenate([np.full(50, 6.0**2), outliers])  # still < 8 px: same inlier count
    valid = np.ones(100, bool)
    assert np.sum(tight < 64) == np.sum(loose < 64)
    nll, gamma = mlesac_negative_log_likelihood(np.stack([tight, loose]), valid, sigma, area)
    assert nll.shape == (2,)
    assert gamma.shape == (2,)
    assert nll[0] < nll[1]
    assert 0.4 < gamma[0] < 0.6  # EM finds the 50 % mixing weight
    # points behind the camera are outliers whatever their error
    nll_behind, _ = mlesac_negative_log_likelihood(tight, np.arange(100) >= 10, sigma, area)
    assert nll_behind > nll[0]


def test_mlesac_picks_better_hypothesis_than_count() -> None:
    """More inliers with small errors beat a hypothesis with the same count and big errors."""
    sigma, area = 2.0, 1e5
    e_a = np.array([0.1, 0.1, 0.1, 1e3, 1e3]) ** 2
    e_b = np.array([3.5, 3.5, 3.5, 1e3, 1e3]) ** 2
    nll, _ = mlesac_negative_log_likelihood(np.stack([e_a, e_b]), np.ones((2, 5), bool),
                                            sigma, area)
    assert nll[0] < nll[1]
