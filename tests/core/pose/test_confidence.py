"""core.pose.confidence: pose covariance against Monte Carlo, the calibrated model, the
threshold."""

import math

import cv2
import numpy as np
import pytest

from core.errors import InvalidInputError, MapFormatError
from core.geometry import Camera, Pose, project
from core.pose.confidence import (
    FEATURES,
    Calibration,
    PoseQuality,
    camera_sigmas,
    fit_calibration,
    fit_sigma,
    pose_covariance,
    pose_quality,
    success_threshold,
)

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)


def _scene(n: int, rng: np.random.Generator) -> tuple[Pose, np.ndarray, np.ndarray]:
    R, _ = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))
    pose = Pose(R, np.array([0.2, -0.1, 0.5]))
    uv = rng.uniform([20, 20], [620, 460], (n, 2))
    z = rng.uniform(2.0, 5.0, n)
    xc = np.column_stack([(uv[:, 0] - CAM.cx) / CAM.fx * z, (uv[:, 1] - CAM.cy) / CAM.fy * z, z])
    X = (xc - pose.t) @ pose.R  # world points seen at uv
    return pose, uv, X


def test_covariance_sigmas_match_monte_carlo():
    rng = np.random.default_rng(0)
    pose, uv, X = _scene(150, rng)
    noise = 2.0
    centres, angles = [], []
    for _ in range(150):
        obs = uv + rng.normal(0, noise, uv.shape)
        ok, rvec, tvec = cv2.solvePnP(X, obs, CAM.K, None, pose.R[:, :1] * 0,
                                      pose.t.reshape(3, 1).copy(), useExtrinsicGuess=False,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        est = Pose(R, tvec.reshape(3))
        centres.append(est.center - pose.center)
        angles.append(np.linalg.norm(cv2.Rodrigues(R @ pose.R.T)[0]))
    mc_pos = math.sqrt(np.mean(np.sum(np.square(centres), axis=1)))
    mc_rot = math.degrees(math.sqrt(np.mean(np.square(angles))))
    obs = uv + rng.normal(0, noise, uv.shape)
    pos, rot = camera_sigmas(pose, pose_covariance(pose, obs, X, CAM))
    assert pos == pytest.approx(mc_pos, rel=0.25)
    assert rot == pytest.approx(mc_rot, rel=0.25)
    # more noise, larger sigma; exact data, no sigma
    pos4, _ = camera_sigmas(pose, pose_covariance(pose, uv + rng.normal(0, 4, uv.shape), X, CAM))
    assert pos4 > 1.6 * pos
    assert camera_sigmas(pose, pose_covariance(pose, project(CAM.K, pose, X)[0], X, CAM))[0] \
        < 1e-9


def test_too_few_points_give_infinite_sigmas():
    rng = np.random.default_rng(1)
    pose, uv, X = _scene(3, rng)
    assert camera_sigmas(pose, pose_covariance(pose, uv, X, CAM)) == (math.inf, math.inf)


def test_pose_quality_counts_inliers_and_coverage():
    rng = np.random.default_rng(2)
    pose, uv, X = _scene(100, rng)
    obs = uv.copy()
    obs[:30] += 50.0  # 30 outliers
    q = pose_quality(pose, obs, X, np.full(100, 0.8), CAM, threshold_px=8.0)
    assert q.num_inliers == 70
    assert q.num_matches == 100
    assert q.rmse_px < 1e-6
    assert 0.5 < q.coverage <= 1.0  # uniform over the image: most of the 64 cells
    assert q.mean_probability == pytest.approx(0.8)
    clustered = pose_quality(pose, uv[:1] + rng.normal(0, 3, (40, 2)), np.repeat(X[:1], 40, 0),
                             np.full(40, 0.8), CAM, 8.0)
    assert clustered.coverage <= 2 / 64


def test_angular_spread_is_small_for_a_narrow_view_and_size_free():
    rng = np.random.default_rng(7)
    pose, uv, X = _scene(200, rng)
    wide = pose_quality(pose, uv, X, np.full(200, 0.8), CAM, 8.0)
    near = np.linalg.norm(uv - [319.5, 239.5], axis=1) < 60  # the centre of the view only
    narrow = pose_quality(pose, uv[near], X[near], np.full(int(near.sum()), 0.8), CAM, 8.0)
    assert wide.angular_spread_rad > 3 * narrow.angular_spread_rad
    # uniform over the 640 x 480 view at f 500: RMS angle ~ 0.4 rad
    assert 0.3 < wide.angular_spread_rad < 0.5
    # a crop of the centre: the same inliers, a smaller image, shifted intrinsics: same spread
    crop = Camera(CAM.fx, CAM.fy, CAM.cx - 250, CAM.cy - 170, 140, 140)
    cropped = pose_quality(pose, uv[near] - [250, 170], X[near], np.full(int(near.sum()), 0.8),
                           crop, 8.0)
    assert cropped.angular_spread_rad == pytest.approx(narrow.angular_spread_rad)
    assert cropped.coverage > narrow.coverage  # what the grid coverage cannot tell
    assert wide.features()["log_angular_spread"] > narrow.features()["log_angular_spread"]


def test_sigma_floor_and_scale_are_recovered():
    rng = np.random.default_rng(8)
    raw = rng.uniform(0.002, 0.05, 600)
    for scale, floor in ((2.0, 0.02), (1.5, 0.0), (0.0, 0.03)):
        rms = np.hypot(scale * raw, floor)
        err = np.linalg.norm(rng.normal(size=(600, 3)) * (rms / np.sqrt(3))[:, None], axis=1)
        a, b = fit_sigma(raw, err)
        sig = np.hypot(a * raw, b)
        assert np.mean(err <= sig) == pytest.approx(0.68, abs=0.01)
        # 1-sigma coverage holds on both halves of the raw sigmas, not only overall
        lo = raw < np.median(raw)
        assert abs(np.mean(err[lo] <= sig[lo]) - np.mean(err[~lo] <= sig[~lo])) < 0.1
        assert b == pytest.approx(floor * 1.09, abs=0.006)
    assert fit_sigma(np.array([np.nan]), np.array([0.01])) == (1.0, 0.0)


def _quality(n: int, rmse: float, cov: float) -> PoseQuality:
    return PoseQuality(n, 4 * n, rmse, 8.0, cov, 0.7, 0.05 / math.sqrt(n), 0.5 / math.sqrt(n), 3.0)


def _samples(rng: np.random.Generator, count: int):
    qs, good = [], []
    for _ in range(count):
        n = int(rng.integers(6, 300))
        q = _quality(n, float(rng.uniform(1, 5)), float(rng.uniform(0.02, 0.6)))
        # good poses become likely above ~30 inliers
        qs.append(q)
        good.append(rng.random() < 1 / (1 + math.exp(-(math.log(n) - math.log(30)) * 4)))
    return qs, np.array(good)


def test_calibration_is_monotone_in_inliers_and_a_probability():
    rng = np.random.default_rng(3)
    qs, good = _samples(rng, 400)
    err = np.where(good, 0.02, np.inf)
    cal = fit_calibration(qs, good, err, err, max_false_success=0.01)
    ps = [cal.probability(_quality(n, 2.0, 0.3)) for n in (6, 12, 25, 50, 100, 300)]
    assert all(0.0 <= p <= 1.0 for p in ps)
    assert ps == sorted(ps)
    assert ps[0] < 0.2 < 0.8 < ps[-1]
    conf = np.array([cal.probability(q) for q in qs])
    success = conf >= cal.success_threshold
    assert np.mean(~good[success]) <= 0.01
    assert cal.stats["false_success_rate"] == pytest.approx(np.mean(~good[success]))
    assert cal.success_threshold >= 0.5
    # calibrated on its own data: mean confidence close to the good rate per half
    hi = conf > 0.5
    assert abs(conf[hi].mean() - good[hi].mean()) < 0.1


def test_wrong_signed_features_are_dropped():
    rng = np.random.default_rng(4)
    qs, good = _samples(rng, 300)
    # make coverage anti-correlated with correctness: the model must not use it upside down
    qs = [PoseQuality(q.num_inliers, q.num_matches, q.rmse_px, 8.0, 0.6 if not g else 0.05,
                      q.mean_probability, q.position_sigma_m, q.rotation_sigma_deg, 3.0)
          for q, g in zip(qs, good, strict=True)]
    err = np.where(good, 0.02, np.inf)
    cal = fit_calibration(qs, good, err, err)
    coef = dict(zip(cal.features, cal.coef, strict=True))
    assert all(coef[k] * FEATURES[k] >= 0 for k in coef)
    assert coef.get("coverage", 0.0) == 0.0


def test_success_threshold_by_hand():
    # sorted: 0.95 ok, 0.9 ok, 0.8 wrong, 0.7 wrong, 0.6 ok, 0.3 wrong
    conf = np.array([0.9, 0.8, 0.7, 0.6, 0.3, 0.95])
    wrong = np.array([False, True, True, False, True, False])
    assert success_threshold(conf, wrong, 0.0) == 0.9
    assert success_threshold(conf, wrong, 0.34) == 0.8  # 1 wrong of 3
    assert success_threshold(conf, wrong, 0.45) == 0.6  # 2 wrong of 5
    assert success_threshold(conf, wrong, 0.99) == 0.6  # 0.3 is below the 0.5 floor
    assert success_threshold(conf, np.zeros(6, bool), 0.0) == 0.6
    # the most confident pose is wrong and nothing qualifies: above it
    t = success_threshold(np.array([0.9, 0.4]), np.array([True, False]), 0.0)
    assert 0.9 < t < 0.9 + 1e-9


def test_sigma_scale_covers_68_percent_of_calibration_errors():
    rng = np.random.default_rng(5)
    qs, good = _samples(rng, 400)
    pos_err = np.array([q.position_sigma_m * rng.rayleigh(3.0) for q in qs])
    cal = fit_calibration(qs, good, pos_err, pos_err * 10)
    conf = np.array([cal.probability(q) for q in qs])
    ok = good & (conf >= cal.success_threshold)
    sig = np.array([cal.sigmas(q)[0] for q in qs])
    assert np.mean(pos_err[ok] <= sig[ok]) == pytest.approx(0.68, abs=0.02)


def test_calibration_round_trips_and_rejects_malformed():
    rng = np.random.default_rng(6)
    qs, good = _samples(rng, 200)
    err = np.where(good, 0.02, np.inf)
    cal = fit_calibration(qs, good, err, err)
    again = Calibration.from_dict(cal.to_dict())
    assert again.probability(qs[0]) == cal.probability(qs[0])
    assert again.success_threshold == cal.success_threshold
    assert again.sigmas(qs[0]) == cal.sigmas(qs[0])
    # a map calibrated before the sigma floor: floor 0, the plain scale
    old = {k: v for k, v in cal.to_dict().items() if "floor" not in k}
    assert Calibration.from_dict(old).sigmas(qs[0])[0] == pytest.approx(
        qs[0].position_sigma_m * cal.position_sigma_scale)
    for bad in ({"features": ["nope"]}, {**cal.to_dict(), "coef": [1.0]},
                {**cal.to_dict(), "scale": [0.0] * len(cal.features)},
                {**cal.to_dict(), "success_threshold": 2.0},
                {**cal.to_dict(), "position_sigma_floor_m": -0.01},
                {**cal.to_dict(), "focal_bias": 0.3}, {**cal.to_dict(), "focal_bias": "x"},
                {**cal.to_dict(), "k1_bias": 0.5},
                [1, 2]):
        with pytest.raises(MapFormatError):
            Calibration.from_dict(bad)
    # the map's own focal offset: stored, and 0 for maps calibrated before it
    biased = Calibration.from_dict({**cal.to_dict(), "focal_bias": -0.05, "k1_bias": -0.04})
    assert biased.own_camera() == Calibration.from_dict(biased.to_dict()).own_camera()
    assert (biased.focal_bias, biased.k1_bias) == (-0.05, -0.04)
    assert Calibration.from_dict({k: v for k, v in cal.to_dict().items()
                                  if k != "focal_bias"}).focal_bias == 0.0


def test_threshold_is_chosen_on_samples_the_model_did_not_fit():
    rng = np.random.default_rng(8)
    qs, good = _samples(rng, 300)
    err = np.where(good, 0.02, np.inf)
    groups = np.arange(300) % 3
    cal = fit_calibration(qs, good, err, err, groups=groups)
    assert cal.stats["threshold_from"] == "out-of-fold"
    # the same confidences the threshold was chosen on, by hand: each third scored by the
    # model of the other two
    from core.pose.confidence import out_of_fold, success_threshold

    X = np.array([[q.features()[k] for k in FEATURES] for q in qs])
    oof = out_of_fold(X, good.astype(int), groups, list(FEATURES), 1.0)
    assert oof is not None
    assert cal.success_threshold == success_threshold(oof, ~good, 0.01)
    insample = fit_calibration(qs, good, err, err)
    assert insample.stats["threshold_from"] == "in-sample"
    assert np.array_equal(insample.coef, cal.coef)  # one model: only the threshold differs
    # one group, or a fold without wrong poses to fit: in-sample
    assert fit_calibration(qs, good, err, err, groups=np.zeros(300, int)).stats[
        "threshold_from"] == "in-sample"
    with pytest.raises(InvalidInputError, match="length"):
        fit_calibration(qs, good, err, err, groups=np.zeros(5, int))


def test_guided_inliers_are_evidence():
    few = PoseQuality(40, 100, 2.0, 8.0, 0.3, 0.7, 0.01, 0.1, 3.0, 0.2, guided_inliers=30)
    many = PoseQuality(40, 100, 2.0, 8.0, 0.3, 0.7, 0.01, 0.1, 3.0, 0.2, guided_inliers=600)
    assert many.features()["log_guided_inliers"] > few.features()["log_guided_inliers"]
    assert FEATURES["log_guided_inliers"] == +1
    assert PoseQuality(40, 100, 2.0, 8.0, 0.3, 0.7, 0.01, 0.1, 3.0).features()[
        "log_guided_inliers"] == 0.0  # no refinement: log(1)


def test_fit_needs_good_and_wrong_poses():
    qs = [_quality(50, 2.0, 0.3)] * 10
    with pytest.raises(InvalidInputError, match="at least 3"):
        fit_calibration(qs, np.ones(10, bool), np.zeros(10), np.zeros(10))


def test_tradeoff_curve_counts_successes_and_wrong_ones() -> None:
    from core.pose.confidence import tradeoff_curve

    conf = np.array([0.99, 0.97, 0.9, 0.6, 0.95, 0.3, 0.0])
    has = np.array([True, True, True, True, True, True, False])
    good = np.array([True, True, True, False, False, False, True])
    curve = {round(p["threshold"], 3): p for p in tradeoff_curve(conf, has, good, 0.93)}
    assert curve[0.5]["successes"] == 5
    assert curve[0.5]["success_rate_good"] == pytest.approx(3 / 4)
    assert curve[0.5]["false_success_rate"] == pytest.approx(2 / 5)
    assert curve[0.93]["success_rate_good"] == pytest.approx(2 / 4)  # the map's own threshold
    assert curve[0.93]["false_success_rate"] == pytest.approx(1 / 3)
    assert curve[0.999] == {"threshold": 0.999, "success_rate_good": 0.0,
                            "false_success_rate": 0.0, "successes": 0}
    rates = [p["success_rate_good"] for p in sorted(curve.values(), key=lambda p: p["threshold"])]
    assert rates == sorted(rates, reverse=True)
