"""Robust absolute camera pose from 2D-3D matches (the paper's "MLESAC + P3P" stage).

Inputs are pixel observations ``points2d`` (N, 2) of world points ``points3d`` (N, 3, metres)
seen by a pinhole ``Camera`` (no distortion). The result is ``cam_from_world`` (see
``core.geometry``) plus the inlier mask. Methods (explicit registry ``METHODS``):

* ``"mlesac"`` (paper): MLESAC + P3P, uniform or Guided-MLESAC sampling (``core.pose.mlesac``;
  measured on 7-Scenes, the inlier rate of matches rises from 11 % at forest probability
  p = 0.5-0.55 to 91 % at p = 0.9-0.95, which guided sampling exploits).
* ``"poselib"``: PoseLib 2.0.5 LO-RANSAC (``estimate_absolute_pose``) with bundle adjustment.
* ``"magsac"``: OpenCV USAC with MAGSAC++ scoring (``cv2.solvePnPRansac`` with ``UsacParams``).

All methods then share the same post-processing. With ``refine="lm"`` the pose is refined by
robust Levenberg-Marquardt (PoseLib's ``refine_absolute_pose``, Huber loss on the reprojection
error, scale ``sigma``) over the inliers, the inliers are re-selected with the threshold, and
this is repeated (up to 3 rounds). This replaces the paper's R1PPnP refinement. Inliers are
finally the points in front of the camera with reprojection error < ``threshold_px``.

A ``pose_prior`` (``core.pose.prior.PosePrior``: a ball around the camera centre, a rotation and
/ or
a gravity direction) restricts the search: MLESAC drops the hypotheses outside it before scoring;
PoseLib and MAGSAC cannot filter inside their loops, so their result is dropped when outside.
The refined pose is checked again; a pose outside the prior gives None, never a forced pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import poselib

from core.config import merge_config
from core.errors import InvalidInputError
from core.geometry import Camera, Pose, check_array, project_points
from core.pose.defaults import POSE as DEFAULT_CONFIG
from core.pose.mlesac import (
    Admit,
    mlesac,
    mlesac_negative_log_likelihood,
    sigma_from_threshold,
    sq_errors,
)
from core.pose.prior import PosePrior

REFINE_ROUNDS = 3  # LM + inlier re-selection rounds


@dataclass(frozen=True)
class PoseEstimate:
    """Result of ``estimate_pose``.

    ``score`` is the MLESAC negative log-likelihood (nats, lower is better) of the returned pose
    over all N matches, computed the same way for every method so that scores are comparable.
    ``iterations`` is the number of minimal samples drawn (0 when the backend does not report
    it, i.e. ``"magsac"``).
    """

    cam_from_world: Pose
    inliers: np.ndarray  # (N,) bool
    num_inliers: int
    reprojection_rmse_px: float  # RMS reprojection error over inliers, pixels
    iterations: int
    score: float


def poselib_camera(camera: Camera) -> dict[str, Any]:
    """PoseLib's camera dict of a pinhole ``Camera``."""
    return {"model": "PINHOLE", "width": int(camera.width), "height": int(camera.height),
            "params": [camera.fx, camera.fy, camera.cx, camera.cy]}


def to_poselib(pose: Pose) -> poselib.CameraPose:
    """A ``cam_from_world`` as PoseLib's CameraPose (same convention)."""
    out = poselib.CameraPose()
    out.R, out.t = pose.R, pose.t
    return out


def from_poselib(pose: poselib.CameraPose) -> Pose | None:
    """PoseLib's CameraPose as a ``Pose``; None when it is not finite."""
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None
    return Pose(R, t)


def _admitted(pose: Pose, admit: Admit | None) -> bool:
    """Whether ``admit`` (None: no filter) accepts one pose."""
    return admit is None or bool(np.asarray(admit(pose.R[None], pose.t[None]))[0])


def _poselib(uv: np.ndarray, X: np.ndarray, camera: Camera, cfg: Mapping[str, Any],
             prior: np.ndarray | None = None, admit: Admit | None = None
             ) -> tuple[Pose, int] | None:
    """PoseLib LO-RANSAC (P3P samples, local optimisation, Cauchy bundle adjustment); its
    result is dropped when ``admit`` rejects it."""
    cam = poselib_camera(camera)
    ransac = {"max_reproj_error": float(cfg["threshold_px"]),
              "max_iterations": int(cfg["max_iterations"]),
              "min_iterations": min(int(cfg["min_iterations"]), int(cfg["max_iterations"])),
              "success_prob": float(cfg["confidence"]), "seed": int(cfg["seed"])}
    bundle = {"loss_type": "CAUCHY", "loss_scale": sigma_from_threshold(cfg["threshold_px"])}
    pose, info = poselib.estimate_absolute_pose(uv, X, cam, ransac, bundle)
    if int(info.get("num_inliers", 0)) == 0:
        return None
    found = Pose(np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64))
    if not _admitted(found, admit):
        return None
    return found, int(info.get("iterations", 0))


def _magsac(uv: np.ndarray, X: np.ndarray, camera: Camera, cfg: Mapping[str, Any],
            prior: np.ndarray | None = None, admit: Admit | None = None
            ) -> tuple[Pose, int] | None:
    """OpenCV USAC with MAGSAC++ scoring and sigma-consensus local optimisation; its result is
    dropped when ``admit`` rejects it."""
    params = cv2.UsacParams()
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.sampler = cv2.SAMPLING_UNIFORM
    params.threshold = float(cfg["threshold_px"])
    params.confidence = float(cfg["confidence"])
    params.maxIterations = int(cfg["max_iterations"])
    params.randomGeneratorState = int(cfg["seed"])
    try:
        ok, _, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, camera.K, None, params=params)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) == 0:
        return None
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    found = Pose(R, np.asarray(tvec, dtype=np.float64).reshape(3))
    if not _admitted(found, admit):
        return None
    return found, 0


# (points2d, points3d, camera, config, prior, admit) -> (pose, samples drawn); only MLESAC uses
# prior; MLESAC filters its hypotheses with admit, the others check their result with it
METHODS: dict[str, Callable[[np.ndarray, np.ndarray, Camera, Mapping[str, Any],
                             np.ndarray | None, Admit | None], tuple[Pose, int] | None]] = {
    "mlesac": mlesac,
    "poselib": _poselib,
    "magsac": _magsac,
}


def reprojection_residuals(R: np.ndarray, t: np.ndarray, uv: np.ndarray, X: np.ndarray,
                           camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (N, 2) px (projection minus ``uv``; 0 where not in front), Jacobian
    (N, 2, 6) w.r.t. a left rotation update and t, in-front mask (N,)."""
    RX = X @ R.T
    Xc = RX + t  # = to_camera(R, t, X), in two steps: RX is reused by the Jacobian
    r, z, valid = project_points(camera, Xc)
    r -= uv
    if not valid.all():
        r[~valid] = 0.0
    zi = 1.0 / np.where(valid, z, 1.0)
    x, y = Xc[:, 0] * zi, Xc[:, 1] * zi
    dp = np.zeros((len(X), 2, 3))  # d(u, v) / d(Xc)
    dp[:, 0, 0], dp[:, 0, 2] = camera.fx * zi, -camera.fx * x * zi
    dp[:, 1, 1], dp[:, 1, 2] = camera.fy * zi, -camera.fy * y * zi
    skew = np.zeros((len(X), 3, 3))  # d(Xc) / d(omega) = -[R X]_x
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = RX[:, 2], -RX[:, 1], RX[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -RX[:, 2], RX[:, 1], -RX[:, 0]
    J = np.concatenate([dp @ skew, dp], axis=2)
    return r, J, valid


def _check_config(cfg: Mapping[str, Any]) -> None:
    if cfg["method"] not in METHODS:
        raise InvalidInputError(f"pose.method must be one of {sorted(METHODS)}, "
                                f"got {cfg['method']!r}")
    if cfg["refine"] not in REFINERS and cfg["refine"] != "none":
        raise InvalidInputError(f"pose.refine must be one of {sorted(REFINERS)} or 'none', "
                                f"got {cfg['refine']!r}")
    thr = cfg["threshold_px"]
    if not isinstance(thr, int | float) or not math.isfinite(thr) or thr <= 0:
        raise InvalidInputError(f"pose.threshold_px must be a positive number, got {thr!r}")
    if cfg["sampling"] not in ("uniform", "guided"):
        raise InvalidInputError(f"pose.sampling must be 'uniform' or 'guided', "
                                f"got {cfg['sampling']!r}")
    fl = cfg["guided_floor"]
    if not isinstance(fl, int | float) or not math.isfinite(fl) or fl <= 0:
        raise InvalidInputError(f"pose.guided_floor must be a positive number, got {fl!r}")
    conf = cfg["confidence"]
    if not isinstance(conf, int | float) or not 0.0 < conf < 1.0:
        raise InvalidInputError(f"pose.confidence must be in (0, 1), got {conf!r}")
    for key, low in (("max_iterations", 1), ("min_iterations", 0), ("min_inliers", 1),
                     ("seed", 0)):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
            raise InvalidInputError(f"pose.{key} must be an integer >= {low}, got {v!r}")


def _select(pose: Pose, uv: np.ndarray, X: np.ndarray, camera: Camera, thr: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Inlier mask (N,) (in front, error < thr px) and squared errors (N,) of one pose."""
    e2, valid = sq_errors(pose.R[None], pose.t[None], uv, X, camera)
    return valid[0] & (e2[0] < thr * thr), e2[0]


def _refine_lm(pose: Pose, uv: np.ndarray, X: np.ndarray, camera: Camera, scale: float,
               max_iterations: int = 30) -> Pose:
    """Robust LM of ``pose`` on the matches: PoseLib's refine_absolute_pose, Huber loss on the
    reprojection error with ``scale`` px. It replaced a hand-written LM with the same loss:
    on the 7-Scenes development queries both give the same poses (to 0.2 um) and PoseLib's
    pose stage is faster (bench/results/s6-lm-vs-poselib-*.json)."""
    out, _ = poselib.refine_absolute_pose(
        uv, X, to_poselib(pose), poselib_camera(camera),
        {"loss_type": "HUBER", "loss_scale": scale, "max_iterations": max_iterations})
    refined = from_poselib(out)
    return refined.orthonormalized() if refined is not None else pose


# refinement of the inliers: (pose, uv, X, camera, Huber scale px) -> pose
REFINERS: dict[str, Callable[[Pose, np.ndarray, np.ndarray, Camera, float], Pose]] = {
    "lm": _refine_lm,
}


def _refine_rounds(pose: Pose, inliers: np.ndarray, uv: np.ndarray, X: np.ndarray,
                   camera: Camera, cfg: Mapping[str, Any]) -> Pose:
    """Up to ``REFINE_ROUNDS`` of robust refinement (``REFINERS[cfg["refine"]]``) on the
    ``inliers`` (N,) + inlier re-selection."""
    thr = float(cfg["threshold_px"])
    scale = sigma_from_threshold(thr)
    refine = REFINERS[cfg["refine"]]
    for _ in range(REFINE_ROUNDS):
        if inliers.sum() < max(4, int(cfg["min_inliers"])):
            break
        pose = refine(pose, uv[inliers], X[inliers], camera, scale)
        new_inliers, _ = _select(pose, uv, X, camera, thr)
        done = bool(np.array_equal(new_inliers, inliers))
        inliers = new_inliers
        if done:
            break
    return pose


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera: Camera,
                  config: Mapping[str, Any] | None = None, prior: np.ndarray | None = None,
                  pose_prior: PosePrior | None = None) -> PoseEstimate | None:
    """Robust ``cam_from_world`` from matches ``points2d`` (N, 2) px <-> ``points3d`` (N, 3) m.

    ``prior`` (N,): match probabilities in [0, 1] for guided sampling (``sampling="guided"``).
    ``pose_prior``: bounds on the pose (``core.pose.prior.PosePrior``); hypotheses outside it are
    dropped (``"mlesac"``) or the backend's result is (``"poselib"``, ``"magsac"``), and the
    final (refined) pose must satisfy it. None: no bound (the result is then unchanged).

    ``config`` overrides ``DEFAULT_CONFIG`` (unknown keys raise). Returns None when N < 4, no
    pose has at least ``min_inliers`` inliers, or the pose is outside ``pose_prior``. Raises
    ``InvalidInputError`` on bad shapes, non-finite values or an invalid config.
    """
    uv = check_array("points2d", points2d, (None, 2))
    X = check_array("points3d", points3d, (None, 3))
    if len(uv) != len(X):
        raise InvalidInputError(f"points2d and points3d differ in length: {len(uv)} vs {len(X)}")
    if not isinstance(camera, Camera):
        raise InvalidInputError(f"camera must be a core.geometry.Camera, got {type(camera)}")
    cfg = merge_config(DEFAULT_CONFIG, config, "pose")
    _check_config(cfg)
    if prior is not None:
        prior = check_array("prior", prior, (len(uv),))
    if pose_prior is not None and not isinstance(pose_prior, PosePrior):
        raise InvalidInputError(f"pose_prior must be a core.pose.prior.PosePrior, "
                                f"got {type(pose_prior)}", field="pose_prior")
    if len(uv) < 4:
        return None
    thr = float(cfg["threshold_px"])
    admit = None if pose_prior is None else pose_prior.admits
    found = METHODS[cfg["method"]](uv, X, camera, cfg, prior, admit)
    if found is None:
        return None
    pose, iterations = found
    if not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t))):
        return None
    if cfg["refine"] != "none":
        inliers, _ = _select(pose, uv, X, camera, thr)
        pose = _refine_rounds(pose, inliers, uv, X, camera, cfg)
    if pose_prior is not None and not pose_prior.admits_pose(pose):
        return None
    inliers, e2 = _select(pose, uv, X, camera, thr)
    num = int(inliers.sum())
    if num < int(cfg["min_inliers"]):
        return None
    nll, _ = mlesac_negative_log_likelihood(e2, np.isfinite(e2), sigma_from_threshold(thr),
                                            float(camera.width * camera.height))
    return PoseEstimate(cam_from_world=pose, inliers=inliers, num_inliers=num,
                        reprojection_rmse_px=float(np.sqrt(np.mean(e2[inliers]))),
                        iterations=int(iterations), score=float(nll))


def pose_confidence(est: PoseEstimate | None, num_matches: int) -> float:
    """Heuristic confidence in [0, 1] that ``est`` (from ``num_matches`` matches) is correct.

    ``z = 2 ln(n / 20) + ln(rho / 0.1) - 0.5 (rmse - 2)``, confidence ``= 1 / (1 + exp(-z))``,
    with n inliers, inlier ratio ``rho = n / num_matches`` and inlier RMSE in px. It is 0.5 at
    20 inliers, 10 % inliers, 2 px RMSE; ~0.99 at 100 inliers / 25 % / 1 px; ~0.06 at
    12 inliers / 3 % / 3 px. Increasing in n (at fixed num_matches and RMSE), decreasing in
    RMSE. Constants are hand-set, not fitted on data. 0 for None or num_matches <= 0.
    """
    if est is None or num_matches <= 0 or est.num_inliers <= 0:
        return 0.0
    n = float(est.num_inliers)
    rho = min(1.0, n / float(num_matches))
    rmse = est.reprojection_rmse_px if math.isfinite(est.reprojection_rmse_px) else 1e3
    z = 2.0 * math.log(n / 20.0) + math.log(rho / 0.1) - 0.5 * (rmse - 2.0)
    if z < -700.0:
        return 0.0
    return float(min(1.0, max(0.0, 1.0 / (1.0 + math.exp(-z)))))
