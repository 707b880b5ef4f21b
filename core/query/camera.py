"""Self-calibration on the query path: the pose with the focal length, principal point and
radial k1 of a query whose intrinsics are approximate or unknown, and the check that the
intrinsics a request sent agree with its matches (core.pose.selfcal holds the estimators).

All fits run in the pixels of the image SIFT ran on (``Matches.camera``); the guided
refinement's threshold is in the caller's pixels and is converted.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from core.geometry import Camera, Pose
from core.map.mapio import Map
from core.pose.confidence import OwnCamera
from core.pose.estimate import PoseEstimate, estimate_pose
from core.pose.prior import PosePrior
from core.pose.refine import Refinement
from core.pose.selfcal import CameraFit, fit_camera, p4pf_ransac
from core.query.matches import Matches, detected_keypoints, guided_refinement, with_camera
from core.query.result import CameraEstimate, IntrinsicsMode

# fewest guided matches a camera is fitted (recalibrate) or checked (camera_check) on
MIN_GUIDED = 20
# fewest learned inliers the focal check fits on (else on the guided matches)
MIN_LEARNED = 15
# the checks fit on at most this many guided matches (evenly strided): a focal length or
# principal point off by the tolerances shows in a few hundred as in all, at a fraction of
# the time
MAX_CHECKED = 200


def _strided(kidx: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    step = max(1, math.ceil(len(kidx) / MAX_CHECKED))
    return kidx[::step], X[::step]


def _refine_threshold(mt: Matches, cfg: Mapping[str, Any]) -> float:
    """The guided refinement's inlier threshold (caller's pixels) in the pixels SIFT ran on."""
    return float(cfg["refine"]["threshold_px"]) / float(mt.scale[0])


def _estimate(fit: CameraFit) -> PoseEstimate:
    return PoseEstimate(cam_from_world=fit.cam_from_world, inliers=fit.inliers,
                        num_inliers=fit.num_inliers, reprojection_rmse_px=fit.rmse_px,
                        iterations=0, score=float("nan"))


def _options(cfg: Mapping[str, Any], camera: Camera) -> dict[str, Any]:
    """fit_camera's k1 and principal-point options from the localize config."""
    lcfg = cfg["localize"]
    side = max(camera.width, camera.height)
    pp = float(lcfg["principal_prior_sigma"])
    return {"estimate_k1": bool(lcfg["estimate_k1"]),
            "k1_prior_sigma": float(lcfg["k1_prior_sigma"]),
            "principal_prior_px": pp * side if pp > 0 else None}


def _fit(pose: Pose, uv: np.ndarray, X: np.ndarray, camera: Camera, **kw: Any) -> CameraFit:
    """``fit_camera``, with k1 kept only where it pays: a k1 within 3 sigma of 0 is dropped
    and the camera refitted without it (less variance for undistorted lenses)."""
    fit = fit_camera(pose, uv, X, camera, **kw)
    if kw.get("estimate_k1") and not abs(fit.k1) > 3 * fit.k1_sigma:
        fit = fit_camera(pose, uv, X, camera, **(kw | {"estimate_k1": False, "k1": 0.0}))
    return fit


def self_calibrate(mt: Matches, cfg: Mapping[str, Any], mode: IntrinsicsMode,
                   prior: PosePrior | None) -> tuple[PoseEstimate | None, Matches]:
    """The first pose and camera of a query from its learned matches: "approximate" solves the
    pose with the sent camera (core.pose.estimate) and then refines pose, focal length (a prior
    of relative sigma ``localize.focal_prior_sigma`` around the sent one), principal point and,
    with ``localize.estimate_k1``, k1; "unknown" starts from P4Pf RANSAC. Returns the estimate
    (None when no pose has enough inliers or the prior refuses it) and the matches seen by the
    estimated camera."""
    lcfg, pcfg = cfg["localize"], cfg["pose"]
    thr = float(pcfg["threshold_px"])
    uv, X = mt.points2d, mt.points3d
    opts = _options(cfg, mt.camera)
    if mode == "unknown":
        first = p4pf_ransac(uv, X, mt.camera, threshold_px=thr, probability=mt.probability,
                            max_iterations=int(pcfg["max_iterations"]),
                            min_iterations=int(pcfg["min_iterations"]), seed=int(pcfg["seed"]),
                            min_inliers=int(pcfg["min_inliers"]))
        if first is None:
            return None, mt
        fit = _fit(first.cam_from_world, uv, X, first.camera, threshold_px=thr, **opts)
    else:
        est = estimate_pose(uv, X, mt.camera, pcfg, prior=mt.probability, pose_prior=prior)
        if est is None:
            return None, mt
        fit = _fit(est.cam_from_world, uv, X, mt.camera, threshold_px=thr,
                   focal_prior=(mt.camera.fx, float(lcfg["focal_prior_sigma"])), **opts)
    if fit.num_inliers < int(pcfg["min_inliers"]):
        return None, mt
    if prior is not None and not prior.admits_pose(fit.cam_from_world):
        return None, mt
    return _estimate(fit), with_camera(mt, fit.camera, fit.k1, fit.focal_sigma_px)


def recalibrate(m: Map, mt: Matches, ref: Refinement, cfg: Mapping[str, Any],
                mode: IntrinsicsMode, sent: Camera) -> tuple[Refinement, Matches]:
    """Pose, focal length, principal point and k1 refitted on the guided refinement's matches
    (precise, many), then the guided refinement run again with that camera. ``sent``: the
    request's camera in the pixels SIFT ran on (the priors' centre). Returns the refinement to
    report and the matches seen by the final camera."""
    kidx, X = ref.keypoint_index, ref.points3d
    if kidx is None or X is None or len(kidx) < MIN_GUIDED or mt.features is None:
        return ref, mt
    lcfg = cfg["localize"]
    raw = detected_keypoints(mt)
    rthr = _refine_threshold(mt, cfg)
    focal_prior = (None if mode == "unknown" else
                   (sent.fx, float(lcfg["focal_prior_sigma"])))
    # the principal point's prior is around the sent one: start there, k1 and focal as fitted
    start = Camera(mt.camera.fx, mt.camera.fy, sent.cx, sent.cy, sent.width, sent.height)
    fit = _fit(ref.cam_from_world, raw[kidx], X, start, threshold_px=rthr, k1=mt.k1,
               focal_prior=focal_prior, **_options(cfg, sent))
    if fit.num_inliers < MIN_GUIDED:
        return ref, mt
    mt2 = replace(with_camera(mt, fit.camera, fit.k1, fit.focal_sigma_px),
                  principal_sigma_px=fit.principal_sigma_px)
    again = guided_refinement(m, mt2, fit.cam_from_world, float(cfg["pose"]["threshold_px"]),
                              cfg["refine"])
    if again is not None and again.accepted:
        return again, mt2
    return replace(ref, cam_from_world=fit.cam_from_world), mt2


def camera_estimate(mt: Matches) -> CameraEstimate:
    """The estimated camera of ``mt`` (``with_camera``) in the caller's pixels."""
    return CameraEstimate(mt.input_camera, mt.k1, mt.focal_sigma_px * float(mt.scale[0]))


def focal_warning(offset: float, sigma: float, tolerance: float, bias: float = 0.0
                  ) -> str | None:
    """The warning of a focal length the matches fit ``offset`` (fitted / sent - 1) from the
    sent one, with relative standard error ``sigma``: more than ``tolerance`` from ``bias``
    (the offset the map's own images fit, core.pose.confidence.Calibration.focal_bias) and
    4 sigma; None when they agree or the check is off (tolerance 0)."""
    rel = offset - bias
    if not (tolerance > 0 and math.isfinite(rel) and abs(rel) > tolerance
            and abs(rel) > 4 * sigma):
        return None
    own = f" ({100 * bias:+.1f} % is this map's own)" if bias else ""
    return (f"the matches fit a focal length {100 * offset:+.1f} % from the sent one{own}: "
            "the intrinsics look wrong, so the pose is not trusted (send "
            "intrinsics=approximate to estimate them with the pose)")


def k1_warning(k1: float, sigma: float, tolerance: float, bias: float = 0.0) -> str | None:
    """The warning of a radial distortion ``k1`` (with standard error ``sigma``) the matches
    of an exact request fit: more than ``tolerance`` from ``bias`` (the map's own images',
    core.pose.confidence.Calibration.k1_bias) and 4 sigma; None when they agree or the check
    is off (tolerance 0)."""
    d = k1 - bias
    if not (tolerance > 0 and math.isfinite(d) and abs(d) > tolerance and abs(d) > 4 * sigma):
        return None
    return (f"the matches fit a radial distortion k1 = {k1:+.2f} the request did not send: the "
            "pose is not trusted (send the lens's distortion, or intrinsics=approximate)")


def camera_warnings(fitted: Camera, principal_sigma: float, sent: Camera,
                    cfg: Mapping[str, Any]) -> tuple[str, ...]:
    """What a camera fitted to the matches says against the ``sent`` one (both in the same
    pixels): a principal point more than ``localize.principal_tolerance`` (of the longer
    side) and 4 sigma away (the focal length and k1: ``focal_warning``, ``k1_warning``)."""
    lcfg = cfg["localize"]
    out = []
    ptol = float(lcfg["principal_tolerance"]) * max(sent.width, sent.height)
    moved = math.hypot(fitted.cx - sent.cx, fitted.cy - sent.cy)
    if ptol > 0 and moved > ptol and moved > 4 * principal_sigma:
        out.append(f"the matches put the principal point {moved:.0f} px from the sent cx, cy "
                   f"({fitted.cx - sent.cx:+.0f}, {fitted.cy - sent.cy:+.0f} px): the "
                   "intrinsics do not fit this image (a rotated photo sent with the stored "
                   "pixels' cx, cy?), so the pose is not trusted")
    return tuple(out)


@dataclass(frozen=True)
class CameraCheck:
    """What an exact request's matches say of its intrinsics: ``warnings`` (empty when they
    agree), the focal offset they fit (fitted fx / sent fx - 1, NaN when not measured) and
    its relative standard error."""

    warnings: tuple[str, ...] = ()
    focal_offset: float = math.nan
    focal_sigma: float = math.nan
    k1: float = math.nan  # the radial distortion the matches fit, and its standard error
    k1_sigma: float = math.nan


def exact_check(m: Map | None, mt: Matches, ref: Refinement, cfg: Mapping[str, Any],
                own: OwnCamera | None = None) -> CameraCheck:
    """``camera_warnings`` of a request whose intrinsics are exact: focal length and principal
    point fitted to the guided matches around its pose (the sent intrinsics as the start, no
    prior on the focal). Beyond half the focal tolerance the guided matching is repeated under
    the fitted camera (with map ``m``) and refitted: matches made under the sent focal length
    favour it. The focal length is then judged on the learned matches' fit (with at least
    MIN_LEARNED inliers; with k1, which is checked too: ``k1_warning``): made by the
    descriptors alone, they do not favour the sent focal (docs/decisions/0024). Both against
    what the map's own images fit (``own``). No warnings (and NaN offsets) when the checks
    are off or there are too few guided matches."""
    lcfg = cfg["localize"]
    kidx, X = ref.keypoint_index, ref.points3d
    off = all(float(lcfg[k]) <= 0 for k in ("focal_tolerance", "k1_tolerance",
                                             "principal_tolerance"))
    if off or kidx is None or X is None or len(kidx) < MIN_GUIDED or mt.features is None:
        return CameraCheck()
    rthr = _refine_threshold(mt, cfg)
    opts: dict[str, Any] = {"estimate_k1": False, "rounds": 2}
    kidx, X = _strided(kidx, X)
    kp = mt.features.keypoints
    fit = fit_camera(ref.cam_from_world, kp[kidx], X, mt.camera, threshold_px=rthr, **opts)
    if abs(fit.camera.fx / mt.camera.fx - 1.0) > float(lcfg["focal_tolerance"]) / 2 \
            and m is not None:
        again = guided_refinement(m, with_camera(mt, fit.camera), fit.cam_from_world,
                                  float(cfg["pose"]["threshold_px"]), cfg["refine"])
        if again is not None and again.keypoint_index is not None \
                and again.points3d is not None and len(again.keypoint_index) >= MIN_GUIDED:
            kidx, X = _strided(again.keypoint_index, again.points3d)
            fit = fit_camera(again.cam_from_world, kp[kidx], X, fit.camera, threshold_px=rthr,
                             **opts)
    if fit.num_inliers < MIN_GUIDED:
        return CameraCheck()
    # the focal length is judged on the learned matches where they suffice: made by the
    # descriptors alone, they do not favour the sent focal as matches guided by it do (a
    # focal sent 10 % long fitted 1-7 % off on the guided matches, 9-10 % on the learned)
    learned = fit_camera(ref.cam_from_world, mt.points2d, mt.points3d, mt.camera,
                         threshold_px=float(cfg["pose"]["threshold_px"]), estimate_k1=True,
                         rounds=3)
    own = own or OwnCamera()
    nan = math.nan
    if learned.num_inliers < MIN_LEARNED:  # too few to judge on: the guided fit's focal
        rel = (fit.camera.fx / mt.camera.fx - 1.0, fit.focal_sigma_px / mt.camera.fx, nan, nan)
    else:
        rel = (learned.camera.fx / mt.camera.fx - 1.0, learned.focal_sigma_px / mt.camera.fx,
               learned.k1, learned.k1_sigma)
    out = [w for w in (focal_warning(rel[0], rel[1], float(lcfg["focal_tolerance"]),
                                     own.focal_offset),
                       k1_warning(rel[2], rel[3], float(lcfg["k1_tolerance"]), own.k1)) if w]
    return CameraCheck(tuple(out) + principal_check(mt, kp[kidx], X, fit, cfg, mt.camera, m),
                       *rel)


def principal_check(mt: Matches, uv: np.ndarray, X: np.ndarray, fit: CameraFit,
                    cfg: Mapping[str, Any], sent: Camera, m: Map | None = None
                    ) -> tuple[str, ...]:
    """A warning when the principal point, freed (a prior of ``localize.principal_tolerance``
    of the longer side) from ``fit`` on the guided matches ``uv`` (N, 2) px (SIFT pixels) <->
    ``X`` (N, 3) m, moves more than that tolerance and 4 sigma from ``sent``'s: the pose was
    solved with a principal point the pixels contradict (a rotated photo sent with the stored
    pixels' cx, cy). Beyond half the tolerance the guided matching is repeated under the freed
    principal point (with map ``m``) and refitted: matches made under the sent one favour it.
    Empty when the check is off (tolerance 0) or the fit fails."""
    tol = float(cfg["localize"]["principal_tolerance"])
    if tol <= 0 or len(uv) < MIN_GUIDED:
        return ()
    rthr = _refine_threshold(mt, cfg)
    side = max(sent.width, sent.height)
    pfit = fit_camera(fit.cam_from_world, uv, X, fit.camera, threshold_px=rthr, k1=fit.k1,
                      estimate_k1=False, principal_prior_px=tol * side, rounds=2)
    moved = math.hypot(pfit.camera.cx - sent.cx, pfit.camera.cy - sent.cy)
    if m is not None and mt.features is not None and moved > tol * side / 2:
        again = guided_refinement(m, with_camera(mt, pfit.camera, fit.k1), pfit.cam_from_world,
                                  float(cfg["pose"]["threshold_px"]), cfg["refine"])
        if again is not None and again.keypoint_index is not None \
                and again.points3d is not None and len(again.keypoint_index) >= MIN_GUIDED:
            raw = detected_keypoints(mt)
            ak, aX = _strided(again.keypoint_index, again.points3d)
            pfit = fit_camera(again.cam_from_world, raw[ak], aX,
                              pfit.camera, threshold_px=rthr, k1=fit.k1, estimate_k1=False,
                              principal_prior_px=tol * side, rounds=2)
    if pfit.num_inliers < MIN_GUIDED:
        return ()
    return camera_warnings(pfit.camera, pfit.principal_sigma_px, sent, cfg)


def estimate_check(mt: Matches, ref: Refinement | None, cfg: Mapping[str, Any], sent: Camera,
                   m: Map | None = None) -> tuple[str, ...]:
    """``principal_check`` of an estimated camera (``mt``, intrinsics approximate or unknown)
    on the guided refinement's matches around its pose; the principal point held by the
    estimation (``localize.principal_prior_sigma`` 0) is checked here."""
    if ref is None or ref.keypoint_index is None or ref.points3d is None or mt.features is None:
        return ()
    raw = detected_keypoints(mt)
    kidx, X = _strided(ref.keypoint_index, ref.points3d)
    start = CameraFit(ref.cam_from_world, mt.camera, mt.k1, math.nan, math.nan,
                      np.ones(len(X), bool), len(X), math.nan)
    return principal_check(mt, raw[kidx], X, start, cfg, sent, m)


__all__ = ["CameraCheck", "camera_estimate", "camera_warnings", "estimate_check",
           "exact_check", "focal_warning", "k1_warning",
           "principal_check", "recalibrate", "self_calibrate"]
