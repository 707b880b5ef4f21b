"""Confidence, success and uncertainty of one localization (beyond the paper).

``confidence`` is a calibrated probability that the returned pose is *good*: within
``GOOD_POSITION_M`` (0.10 m) and ``GOOD_ROTATION_DEG`` (5 deg) of the truth. It is a logistic
model over the evidence of the pose (``PoseQuality``): learned inliers (log count), inlier ratio,
reprojection RMSE (relative to the inlier threshold), the inliers' spread over the image (share
of an 8 x 8 grid of cells holding one), their mean forest probability, and the pose
covariance (camera-centre std relative to the inliers' median depth). The model is fitted at
map build (``core.build.calibrate``) on images with known poses the map's matcher did not train on,
plus images that are not of the scene, and stored in map.json as plain numbers
(``Calibration.to_dict``). Each feature's coefficient is constrained to its expected sign
(a feature fitted with the wrong sign is dropped), so confidence never falls when inliers rise
at fixed other evidence. Maps built before calibration existed use the hand-set heuristic
``core.pose.estimate.pose_confidence`` and say so (``confidence_model: "heuristic"``).

Uncertainty: ``pose_covariance`` is the Gauss-Newton covariance of (rotation, translation)
over the inliers, ``sigma^2 (J^T J)^-1`` with ``sigma^2`` the residual variance;
``camera_sigmas`` turns it into the RMS camera-centre error (m, ``sqrt(trace)``) and RMS
rotation error (deg). The calibration turns each into ``sqrt((scale * raw)^2 + floor^2)``:
the covariance's share of the error (which shrinks with more and wider-spread inliers) plus
a floor for what no residual shows (the map's own error, a query far from the training
views), fitted on its good poses (``fit_sigma``) so that the reported sigma covers the
actual error in 68 % of them. Maps calibrated before the floor existed have floor 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.errors import InvalidInputError, MapFormatError
from core.geometry import Camera, Pose
from core.pose.estimate import reprojection_residuals

GOOD_POSITION_M = 0.10
GOOD_ROTATION_DEG = 5.0
DEFINITION = (f"probability that the pose is within {GOOD_POSITION_M:g} m and "
              f"{GOOD_ROTATION_DEG:g} deg of the truth")
HEURISTIC_THRESHOLD = 0.5  # success threshold of maps without a calibration
GRID = 8  # coverage grid: GRID x GRID cells over the image
MAX_FOCAL_BIAS = 0.1  # a map's own focal offset beyond this is not a bias to correct
MAX_K1_BIAS = 0.3  # nor a radial k1 beyond this
COVERAGE_QUANTILE = 0.68  # sigma scale: share of calibration errors within 1 sigma

# feature name -> expected sign of its coefficient (more evidence, higher confidence)
FEATURES: dict[str, int] = {
    "log_inliers": +1,
    "inlier_ratio": +1,
    "rmse_rel": -1,
    "coverage": +1,
    "mean_probability": +1,
    "log_rel_sigma": -1,
    "log_angular_spread": +1,
    "log_guided_inliers": +1,
}


@dataclass(frozen=True)
class PoseQuality:
    """Evidence for one pose from its learned matches. ``rmse_px`` over the inliers, in the
    pixels the pose threshold ``threshold_px`` is given in; ``coverage`` in [0, 1];
    ``position_sigma_m`` / ``rotation_sigma_deg`` the uncalibrated covariance sigmas;
    ``median_depth_m`` of the inliers in the camera; ``angular_spread_rad`` the RMS angle of
    the inliers' viewing rays from their mean ray (radians): how wide a part of the view the
    inliers span, whatever the image's size (a narrow view leaves rotation and translation
    ambiguous: a crop's poses go wrong at inlier counts a full frame's do not)."""

    num_inliers: int
    num_matches: int
    rmse_px: float
    threshold_px: float
    coverage: float
    mean_probability: float
    position_sigma_m: float
    rotation_sigma_deg: float
    median_depth_m: float
    angular_spread_rad: float = 0.0
    # beyond the learned matches (core.query.localize.evidence): the guided refinement's
    # inliers (0 without one) and, for an exact request, the focal offset its matches fit
    # (fitted / sent - 1, NaN when not measured) with its relative standard error
    guided_inliers: int = 0
    focal_offset: float = math.nan
    focal_sigma: float = math.nan
    k1: float = math.nan  # ... and the radial distortion they fit, with its standard error
    k1_sigma: float = math.nan


    def features(self) -> dict[str, float]:
        """The model's inputs, by name (``FEATURES``); all finite."""
        rel = self.position_sigma_m / max(self.median_depth_m, 1e-6)
        return {
            "log_inliers": math.log(max(self.num_inliers, 1)),
            "inlier_ratio": self.num_inliers / max(self.num_matches, 1),
            "rmse_rel": min(self.rmse_px / self.threshold_px, 10.0),
            "coverage": self.coverage,
            "mean_probability": self.mean_probability,
            "log_rel_sigma": math.log(min(max(rel, 1e-9), 1e3)),
            "log_angular_spread": math.log(min(max(self.angular_spread_rad, 1e-4), math.pi)),
            "log_guided_inliers": math.log(max(self.guided_inliers, 1)),
        }


def pose_covariance(pose: Pose, points2d: np.ndarray, points3d: np.ndarray,
                    camera: Camera) -> np.ndarray:
    """(6, 6) covariance of a left rotation update (rad) and the translation (m) of
    ``cam_from_world`` from inlier matches (N, 2) px <-> (N, 3) m; NaN when N < 4 or the
    system is singular."""
    n = len(points2d)
    if n < 4:
        return np.full((6, 6), np.nan)
    r, J, valid = reprojection_residuals(pose.R, pose.t, points2d, points3d, camera)
    r, J = r[valid], J[valid]
    dof = 2 * len(r) - 6
    if dof <= 0:
        return np.full((6, 6), np.nan)
    H = np.einsum("nki,nkj->ij", J, J)
    s2 = float(np.sum(r * r)) / dof
    try:
        return s2 * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.nan)


def camera_sigmas(pose: Pose, cov: np.ndarray) -> tuple[float, float]:
    """(RMS camera-centre error m, RMS rotation error deg) of ``cov`` (``pose_covariance``).

    The centre ``c = -R^T t`` moves by ``-R^T [t]x dw - R^T dt`` under the update."""
    if not np.all(np.isfinite(cov)):
        return math.inf, math.inf
    t = pose.t
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Jc = np.hstack([-pose.R.T @ tx, -pose.R.T])
    cov_c = Jc @ cov @ Jc.T
    pos = math.sqrt(max(float(np.trace(cov_c)), 0.0))
    rot = math.degrees(math.sqrt(max(float(np.trace(cov[:3, :3])), 0.0)))
    return pos, rot


def pose_quality(pose: Pose, points2d: np.ndarray, points3d: np.ndarray,
                 probability: np.ndarray, camera: Camera, threshold_px: float
                 ) -> PoseQuality:
    """The evidence of ``pose`` from all learned matches (N, 2) px / (N, 3) m / (N,) forest
    probability: inliers are the matches in front of the camera within ``threshold_px``."""
    r, _, valid = reprojection_residuals(pose.R, pose.t, points2d, points3d, camera)
    e = np.linalg.norm(r, axis=1)
    inl = valid & (e < threshold_px)
    n = int(inl.sum())
    if n == 0:
        return PoseQuality(0, len(points2d), math.inf, threshold_px, 0.0, 0.0, math.inf,
                           math.inf, 1.0)
    uv = points2d[inl]
    cells = (np.clip((uv[:, 0] / camera.width * GRID).astype(int), 0, GRID - 1) * GRID
             + np.clip((uv[:, 1] / camera.height * GRID).astype(int), 0, GRID - 1))
    depth = (points3d[inl] @ pose.R.T + pose.t)[:, 2]
    pos_sigma, rot_sigma = camera_sigmas(pose, pose_covariance(pose, uv, points3d[inl], camera))
    rays = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy,
                            np.ones(n)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    mean_ray = rays.mean(axis=0)
    mean_ray /= np.linalg.norm(mean_ray)
    angles = np.arccos(np.clip(rays @ mean_ray, -1.0, 1.0))
    return PoseQuality(
        num_inliers=n, num_matches=len(points2d),
        rmse_px=float(np.sqrt(np.mean(e[inl] ** 2))), threshold_px=float(threshold_px),
        coverage=len(np.unique(cells)) / GRID**2,
        mean_probability=float(np.mean(probability[inl])),
        position_sigma_m=pos_sigma, rotation_sigma_deg=rot_sigma,
        median_depth_m=float(np.median(depth)),
        angular_spread_rad=float(np.sqrt(np.mean(angles**2))))


def _floats(d: Mapping[str, Any], key: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(d[key], np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError) as e:
        raise MapFormatError(f"map calibration: {key} is missing or not numbers") from e
    if (n is not None and len(a) != n) or not np.all(np.isfinite(a)):
        raise MapFormatError(f"map calibration: {key} has the wrong length or non-finite values")
    return a


@dataclass(frozen=True)
class OwnCamera:
    """The intrinsics offsets a map's own held-out images fit (core.build.calibrate): the focal
    offset (fitted / sent - 1) and the radial k1.
    An exact request's checks (core.query.camera.exact_check) are judged against them, so that
    the map's own camera is not refused for what its images and scan disagree by."""

    focal_offset: float = 0.0
    k1: float = 0.0


@dataclass(frozen=True)
class Calibration:
    """A fitted confidence model: ``p = 1 / (1 + exp(-(coef . (x - mean) / scale + b)))``
    over the named ``features`` (a subset of ``FEATURES``), the success threshold chosen at
    fit time, the sigma scales, and what it was fitted on (``stats``)."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    success_threshold: float
    position_sigma_scale: float
    rotation_sigma_scale: float
    stats: dict[str, Any] = field(default_factory=dict)
    position_sigma_floor_m: float = 0.0
    rotation_sigma_floor_deg: float = 0.0
    # the focal offset (fitted / sent - 1) and radial k1 the map's own held-out images fit:
    # an exact request's checks are judged against them (0 for maps calibrated before them)
    focal_bias: float = 0.0
    k1_bias: float = 0.0

    def own_camera(self) -> OwnCamera:
        """What the map's own images fit, for the intrinsics checks of exact requests."""
        return OwnCamera(self.focal_bias, self.k1_bias)

    def probability(self, q: PoseQuality) -> float:
        """Calibrated confidence in [0, 1] of one pose."""
        f = q.features()
        x = np.array([f[k] for k in self.features])
        z = float(np.dot(self.coef, (x - self.mean) / self.scale) + self.intercept)
        return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0

    def sigmas(self, q: PoseQuality) -> tuple[float, float]:
        """Calibrated (position sigma m, rotation sigma deg) of one pose."""
        return (math.hypot(q.position_sigma_m * self.position_sigma_scale,
                           self.position_sigma_floor_m),
                math.hypot(q.rotation_sigma_deg * self.rotation_sigma_scale,
                           self.rotation_sigma_floor_deg))

    def tradeoff(self) -> list[dict[str, float]] | None:
        """The map's success trade-off curve (``tradeoff_curve``) as stored at build, else
        from its calibration records (maps built before it was stored); None without them."""
        if self.stats.get("tradeoff"):
            return list(self.stats["tradeoff"])
        recs = self.stats.get("records")
        if not recs:
            return None
        conf = np.array([float(r.get("confidence") or 0.0) for r in recs])
        has = np.array([r.get("features") is not None for r in recs])
        good = np.array([bool(r.get("good")) for r in recs])
        return tradeoff_curve(conf, has, good, self.success_threshold)

    def to_dict(self) -> dict[str, Any]:
        return {"definition": DEFINITION, "model": "logistic", "features": list(self.features),
                "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "coef": self.coef.tolist(), "intercept": self.intercept,
                "success_threshold": self.success_threshold,
                "position_sigma_scale": self.position_sigma_scale,
                "rotation_sigma_scale": self.rotation_sigma_scale,
                "position_sigma_floor_m": self.position_sigma_floor_m,
                "rotation_sigma_floor_deg": self.rotation_sigma_floor_deg,
                "focal_bias": self.focal_bias, "k1_bias": self.k1_bias, "stats": self.stats}

    @classmethod
    def from_dict(cls, d: object) -> Calibration:
        """Parse map.json's ``calibration``; MapFormatError when it is malformed."""
        if not isinstance(d, Mapping):
            raise MapFormatError("map calibration must be an object")
        names = d.get("features")
        if not isinstance(names, list) or not names or not all(n in FEATURES for n in names):
            raise MapFormatError(f"map calibration names unknown features: {names!r}")
        k = len(names)
        scale = _floats(d, "scale", k)
        if np.any(scale <= 0):
            raise MapFormatError("map calibration: scale must be positive")
        num = _floats(d, "intercept", 1), _floats(d, "success_threshold", 1)
        sig = _floats(d, "position_sigma_scale", 1), _floats(d, "rotation_sigma_scale", 1)
        if not 0.0 <= num[1][0] <= 1.0:
            raise MapFormatError("map calibration: success_threshold must be in [0, 1]")
        floors = [_floats(d, key, 1)[0] if key in d else 0.0  # absent before the floor model
                  for key in ("position_sigma_floor_m", "rotation_sigma_floor_deg")]
        if min(floors) < 0:
            raise MapFormatError("map calibration: sigma floors must be >= 0")
        bias, k1_bias = (_floats(d, key, 1)[0] if key in d else 0.0
                         for key in ("focal_bias", "k1_bias"))
        if abs(bias) > MAX_FOCAL_BIAS or abs(k1_bias) > MAX_K1_BIAS:
            raise MapFormatError(f"map calibration: focal_bias must be within "
                                 f"+-{MAX_FOCAL_BIAS:g}, k1_bias within +-{MAX_K1_BIAS:g}")
        return cls(tuple(names), _floats(d, "mean", k), scale, _floats(d, "coef", k),
                   float(num[0][0]), float(num[1][0]), float(sig[0][0]), float(sig[1][0]),
                   dict(d.get("stats") or {}), float(floors[0]), float(floors[1]), float(bias),
                   float(k1_bias))


def _fit_logistic(X: np.ndarray, y: np.ndarray, names: list[str], c: float
                  ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, float]:
    """Sign-constrained logistic regression: refit without any feature whose coefficient has
    the wrong sign until all agree. Returns (names, mean, scale, coef, intercept)."""
    from sklearn.linear_model import LogisticRegression

    keep = list(range(len(names)))
    while True:
        Xk = X[:, keep]
        mean, scale = Xk.mean(axis=0), Xk.std(axis=0)
        scale = np.where(scale > 1e-9, scale, 1.0)
        lr = LogisticRegression(C=c, max_iter=1000).fit((Xk - mean) / scale, y)
        coef = lr.coef_[0]
        wrong = [j for j, k in enumerate(keep) if coef[j] * FEATURES[names[k]] < 0]
        if not wrong or len(keep) == 1:
            signs = np.array([FEATURES[names[k]] for k in keep])
            coef = np.where(coef * signs >= 0, coef, 0.0)
            return [names[k] for k in keep], mean, scale, coef, float(lr.intercept_[0])
        keep.pop(wrong[int(np.argmin(np.abs(coef[wrong])))])


def success_threshold(confidence: np.ndarray, wrong: np.ndarray, max_false_success: float,
                      floor: float = 0.5) -> float:
    """The lowest threshold (at least ``floor``) at which at most ``max_false_success`` of the
    samples reaching it are ``wrong``: ``confidence`` (N,) (0 where no pose), ``wrong`` (N,)
    bool (a pose off by more than the good thresholds, or any pose of an image not of the
    scene). The false-success rate is thus what a client acting on ``success`` sees: the
    share of wrong answers among the successes."""
    order = np.argsort(-confidence, kind="stable")
    c, w = confidence[order], wrong[order].astype(float)
    rate = np.cumsum(w) / np.arange(1, len(c) + 1)  # wrong share among the top k
    ok = np.flatnonzero((rate <= max_false_success + 1e-12) & (c >= floor))
    if len(ok) == 0:
        # not even the most confident pose qualifies: above the most confident wrong one
        top_wrong = c[w > 0].max(initial=0.0)
        return float(min(1.0, max(floor, np.nextafter(top_wrong, 2.0))))
    k = int(ok.max())
    while k + 1 < len(c) and c[k + 1] == c[k]:  # ties go with the threshold
        k += 1
    return float(max(floor, c[k])) if rate[k] <= max_false_success + 1e-12 else float(
        max(floor, np.nextafter(c[k], 2.0)))


def fit_sigma(raw: np.ndarray, err: np.ndarray, quantile: float = COVERAGE_QUANTILE
              ) -> tuple[float, float]:
    """(scale, floor) of ``sigma = sqrt((scale * raw)^2 + floor^2)`` from the uncalibrated
    sigmas ``raw`` (N,) and actual errors ``err`` (N,) of good poses (same unit; non-finite
    pairs ignored): the pair of most likelihood with the error the norm of an isotropic 3D
    Gaussian of RMS norm sigma, then both scaled by one factor so that ``quantile`` of the
    errors lie within 1 sigma. (1.0, 0.0) when no pair is finite."""
    ok = np.isfinite(raw) & np.isfinite(err) & (raw > 0)
    raw, err = raw[ok], np.maximum(err[ok], 1e-12)
    if len(raw) == 0:
        return 1.0, 0.0
    a = np.geomspace(1e-2, 1e2, 161)[:, None, None]  # scale candidates
    top = float(np.quantile(err, 0.9))
    b = np.concatenate([[0.0], np.geomspace(top * 1e-2, top, 60)])[None, :, None]
    var = (a * raw[None, None, :]) ** 2 + b**2  # sigma^2: per-axis variance sigma^2 / 3
    nll = np.sum(1.5 * np.log(var) + 1.5 * err**2 / var, axis=2)
    i, j = np.unravel_index(int(np.argmin(nll)), nll.shape)
    scale, floor = float(a[i, 0, 0]), float(b[0, j, 0])
    k = float(np.quantile(err / np.hypot(scale * raw, floor), quantile))
    return scale * k, floor * k


def fit_calibration(qualities: Sequence[PoseQuality | None], good: np.ndarray,
                    position_error_m: np.ndarray, rotation_error_deg: np.ndarray,
                    regularization: float = 1.0, max_false_success: float = 0.01,
                    stats: Mapping[str, Any] | None = None,
                    groups: np.ndarray | None = None) -> Calibration:
    """Fit the confidence model on calibration samples: ``qualities`` (N,) (None = no pose),
    ``good`` (N,) bool (pose within the good thresholds of the truth; False for images not of
    the scene), their errors (N,) (inf where unknown). With ``groups`` (N,) ints (e.g. the
    held-out trajectory block a sample comes from) the success threshold and the trade-off
    curve are chosen on out-of-fold confidences (``out_of_fold``): each sample scored by a
    model fitted without its group, so the threshold is not chosen on the samples its model
    fitted. Raises InvalidInputError when the samples hold too few good or bad poses to fit."""
    good = np.asarray(good, bool)
    has = np.array([q is not None for q in qualities], bool)
    if len(qualities) != len(good) or (groups is not None and len(groups) != len(good)):
        raise InvalidInputError("qualities, good and groups differ in length")
    posed = [q for q in qualities if q is not None]
    y = good[has]
    if y.sum() < 3 or (~y).sum() < 3:
        raise InvalidInputError(
            f"calibration needs at least 3 good and 3 wrong poses, got {int(y.sum())} good "
            f"and {int((~y).sum())} wrong (of {len(qualities)} images)")
    names = list(FEATURES)
    X = np.array([[q.features()[k] for k in names] for q in posed])
    kept, mean, scale, coef, b = _fit_logistic(X, y.astype(int), names, regularization)
    cal = Calibration(tuple(kept), mean, scale, coef, b, 0.5, 1.0, 1.0)
    conf = np.zeros(len(qualities))
    conf[has] = [cal.probability(q) for q in posed]
    judged, source = conf, "in-sample"
    if groups is not None:
        oof = out_of_fold(X, y, np.asarray(groups)[has], names, regularization)
        if oof is not None:
            judged, source = np.zeros(len(qualities)), "out-of-fold"
            judged[has] = oof
    thr = success_threshold(judged, has & ~good, max_false_success)
    ok = has & good & (conf >= thr)
    pos_raw = np.array([q.position_sigma_m if q is not None else np.nan for q in qualities])
    rot_raw = np.array([q.rotation_sigma_deg if q is not None else np.nan for q in qualities])
    pos_sig = fit_sigma(pos_raw[ok], np.asarray(position_error_m, float)[ok])
    rot_sig = fit_sigma(rot_raw[ok], np.asarray(rotation_error_deg, float)[ok])
    success = has & (judged >= thr)
    fsr = float(np.mean(~good[success])) if success.any() else 0.0
    info = {"n_images": len(qualities), "n_good": int(good.sum()),
            "tradeoff": tradeoff_curve(judged, has, good, thr), "threshold_from": source,
            "n_wrong_or_foreign": int((~good).sum()), "false_success_rate": fsr,
            "wrong_reaching_threshold": int((success & ~good).sum()),
            "success_rate_good": float(np.mean(judged[good] >= thr)) if good.any() else 0.0,
            "max_false_success": max_false_success, **(stats or {})}
    return Calibration(tuple(kept), mean, scale, coef, b, thr, pos_sig[0], rot_sig[0], info,
                       pos_sig[1], rot_sig[1])


def out_of_fold(X: np.ndarray, y: np.ndarray, groups: np.ndarray, names: list[str],
                regularization: float) -> np.ndarray | None:
    """Confidence (M,) of each posed sample (features ``X`` (M, F) named ``names``, label
    ``y`` (M,)) from the model fitted on the other groups' samples; None when there are
    fewer than 2 groups or a fold leaves fewer than 3 good or 3 wrong poses to fit."""
    out = np.zeros(len(y))
    labels = np.unique(groups)
    if len(labels) < 2:
        return None
    for g in labels:
        test = groups == g
        yt = y[~test]
        if yt.sum() < 3 or (~yt.astype(bool)).sum() < 3:
            return None
        kept, mean, scale, coef, b = _fit_logistic(X[~test], yt.astype(int), names,
                                                   regularization)
        cols = [names.index(k) for k in kept]
        z = ((X[test][:, cols] - mean) / scale) @ coef + b
        out[test] = 1.0 / (1.0 + np.exp(-np.clip(z, -700, 700)))
    return out


# the success thresholds a map's trade-off curve is reported at (and its own)
TRADEOFF_THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999)


def tradeoff_curve(confidence: np.ndarray, has_pose: np.ndarray, good: np.ndarray,
                   own: float | None = None) -> list[dict[str, float]]:
    """What a success threshold trades on calibration samples: for each threshold of
    ``TRADEOFF_THRESHOLDS`` (and ``own``, the map's), the share of the good poses that
    succeed (``success_rate_good``) and of the successes that are wrong
    (``false_success_rate``, 0 with no success), from each sample's ``confidence`` (N,),
    whether it has a pose (N,) and whether that pose is good (N,). fit_calibration passes
    out-of-fold confidences where it can (``stats["threshold_from"]``), else the model's own
    on the samples it fitted (bench/bench_outofmap.py measures held-out queries)."""
    conf = np.asarray(confidence, float)
    has, good = np.asarray(has_pose, bool), np.asarray(good, bool)
    out = []
    for t in sorted(set(TRADEOFF_THRESHOLDS) | ({float(own)} if own is not None else set())):
        succ = has & (conf >= t)
        out.append({"threshold": float(t),
                    "success_rate_good": float(np.mean(succ[good])) if good.any() else 0.0,
                    "false_success_rate": float(np.mean(~good[succ])) if succ.any() else 0.0,
                    "successes": int(succ.sum())})
    return out
