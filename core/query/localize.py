"""Query: localize one image in a loaded map (paper, Sec. 3.4).

SIFT on the query; the Descriptor-Matcher over every (2D, 3D) pair (paper preset: coarse
tree over the whole product, forest on survivors) or over a shortlist (fast preset);
matches with forest probability > 0.5 that are two-way best; then robust pose
(MLESAC + P3P and refinement by default); then, where the preset enables it and the map
stores lifted training keypoints, the guided refinement (core.pose.refine, beyond the paper).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import cv2
import numpy as np

from core.config import merge_config
from core.errors import InvalidInputError
from core.features.features2d import FeatureCache, Features2D, extract_2d
from core.geometry import Camera, Pose
from core.map.mapio import Map
from core.matching.matcher import two_way_best
from core.pose.confidence import HEURISTIC_THRESHOLD, PoseQuality, pose_quality
from core.pose.estimate import PoseEstimate, estimate_pose, pose_confidence
from core.pose.prior import PosePrior
from core.pose.refine import Refinement
from core.query.camera import (
    CameraCheck,
    camera_estimate,
    camera_warnings,
    estimate_check,
    exact_check,
    recalibrate,
    self_calibrate,
)
from core.query.config import check_config, map_config
from core.query.intrinsics import check_distortion, check_mode, undistort_pixels
from core.query.matches import Matches, guided_refinement, unscale_pixels
from core.query.result import IntrinsicsMode, LocalizationResult

__all__ = ["LocalizationResult", "Matches", "localize_image", "match_image", "prior_reaches",
           "scale_query"]


def scale_query(image: np.ndarray, camera: Camera, max_side: int) -> tuple[np.ndarray, Camera]:
    """Downscale an image whose longer side exceeds ``max_side`` px (0 = never), with K."""
    h, w = image.shape[:2]
    s = max_side / max(h, w) if max_side and max(h, w) > max_side else 1.0
    return scale_image(image, camera, s, max_side)


def scale_image(image: np.ndarray, camera: Camera, s: float, max_side: int = 0
                ) -> tuple[np.ndarray, Camera]:
    """The image resampled by ``s`` (area averaging down, bilinear up) with its K: pixel
    centres at integers, x' = (x + 0.5) s - 0.5. ``max_side`` only names the option in the
    error for a copy that would have no pixels."""
    if s == 1.0:
        return image, camera
    h, w = image.shape[:2]
    size = (round(w * s), round(h * s))
    if min(size) < 1:
        raise _too_thin(w, h, s, max_side)
    img = cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    # the scale actually applied per axis (rounding), so that K matches the pixels
    sx, sy = img.shape[1] / w, img.shape[0] / h
    cam = Camera(camera.fx * sx, camera.fy * sy, (camera.cx + 0.5) * sx - 0.5,
                 (camera.cy + 0.5) * sy - 0.5, img.shape[1], img.shape[0])
    return img, cam


def _too_thin(w: int, h: int, s: float, max_side: int) -> InvalidInputError:
    return InvalidInputError(
        f"image {w}x{h} has an extreme aspect ratio: downscaled to a longer side of "
        f"{max_side} px (localize.max_image_side) its shorter side of {min(h, w)} px "
        f"would be {min(h, w) * s:.3g} px, which rounds to 0", field="image", width=w,
        height=h, max_image_side=max_side)


def query_scale(m: Map, camera: Camera, lcfg: Mapping[str, Any]) -> float:
    """The factor the query image is resampled by before SIFT. ``match_scale`` "image": down
    to ``max_image_side`` (1 when smaller). "map": to the pixel size at which the map's own
    camera is matched (its training focal length, scaled as a training-sized image would be
    by ``max_image_side``), so a zoomed, cropped or low-resolution photo shows its structures
    at the sizes the matcher learned; the longer side kept within ``min_image_side`` and
    ``max_image_side`` times ``max_upscale`` (and the input at most ``max_upscale`` times
    enlarged). Maps without training camera records fall back to "image"."""
    side = int(lcfg["max_image_side"])
    long = max(camera.width, camera.height)
    s = side / long if side and long > side else 1.0
    if round(min(camera.width, camera.height) * s) < 1:  # unusable at the preset's size
        raise _too_thin(camera.width, camera.height, s, side)
    scene = m.meta.get("scene") or {}
    f_train, side_train = scene.get("train_focal_px"), scene.get("train_image_side_px")
    if lcfg["match_scale"] != "map" or not f_train or not side_train:
        return s
    s_train = side / side_train if side and side_train > side else 1.0
    up = float(lcfg["max_upscale"])
    s = float(f_train) * s_train / (0.5 * (camera.fx + camera.fy))
    s = min(s, up, (side if side else long) * up / long)
    return max(s, min(1.0, int(lcfg["min_image_side"]) / long))


class _Laps:
    """Per-stage wall times in ms (``timings_ms``), with a running ``total``."""

    def __init__(self) -> None:
        self.t: dict[str, float] = {}
        self.t0 = self.start = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.t[name] = (now - self.t0) * 1e3
        self.t.pop("total", None)
        self.t["total"] = (now - self.start) * 1e3
        self.t0 = now


def _config(m: Map, overrides: Mapping[str, Any] | None) -> Mapping[str, Any]:
    cfg = map_config(m.meta["config"])
    if not overrides:
        return cfg
    cfg = merge_config(cfg, overrides, "config")
    check_config(cfg["localize"])
    return cfg


def _check_query(image: np.ndarray, camera: Camera) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise InvalidInputError("image must be a (H, W[, 3]) uint8 array")
    if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
        raise InvalidInputError(
            f"camera size {camera.width}x{camera.height} differs from the image "
            f"{image.shape[1]}x{image.shape[0]}")


def _half_fov_deg(camera: Camera) -> float:
    """Half the diagonal field of view of ``camera``, degrees."""
    return math.degrees(math.atan(math.hypot(camera.width / (2 * camera.fx),
                                             camera.height / (2 * camera.fy))))


def _undistorted(f2d: Features2D, camera: Camera, dist: np.ndarray | None) -> Features2D:
    """The keypoints moved to where an ideal pinhole camera with the same K would see them
    (the normalised distortion coefficients hold for the downscaled copy too); keypoints the
    inverse does not bring to a finite pixel are dropped."""
    if dist is None or len(f2d) == 0:
        return f2d
    xy = undistort_pixels(f2d.keypoints, camera, dist)
    ok = np.all(np.isfinite(xy), axis=1)
    return Features2D(xy[ok], f2d.descriptors[ok], f2d.scales[ok], f2d.angles[ok])


def _match(m: Map, image: np.ndarray, camera: Camera, cfg: Mapping[str, Any],
           lap: _Laps, prior: PosePrior | None = None,
           distortion: np.ndarray | None = None,
           features: FeatureCache | None = None, mode: IntrinsicsMode = "exact") -> Matches:
    lcfg = cfg["localize"]
    full_camera = camera
    s = query_scale(m, camera, lcfg)
    image, camera = scale_image(image, camera, s, int(lcfg["max_image_side"]))
    f2d = (extract_2d(image, cfg["features2d"]) if features is None else
           features.get(cfg["features2d"], [camera.width, camera.height],
                        lambda: extract_2d(image, cfg["features2d"])))
    f2d = _undistorted(f2d, camera, distortion)
    lap("features2d")
    n_kp = len(f2d)
    if n_kp < 4:
        empty = np.zeros(0, np.int64)
        return Matches(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), empty, empty, camera,
                       full_camera, n_kp, 0, lap.t)
    # a prior keeps only the 3D keypoints a camera inside it could see
    # an unknown focal length: any camera the prior admits, whatever its field of view
    half_fov = 90.0 if mode == "unknown" else _half_fov_deg(camera)
    visible = None if prior is None else prior.point_mask(
        m.xyz, float(lcfg["prior_max_distance_m"]), half_fov)
    stages: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if cfg["candidates"]["enabled"] and m.candidates is not None:
        c2, c3 = m.candidates.search(f2d.descriptors, int(cfg["candidates"]["k"]),
                                     int(cfg["candidates"]["ef_search"]))
        if visible is not None:
            c2, c3 = c2[visible[c3]], c3[visible[c3]]
        lap("candidates")
        stages["shortlist"] = (c2, c3)
        sc = m.matcher.match_candidates(f2d.descriptors, m.descriptors, c2, c3,
                                        bool(lcfg["coarse_on_candidates"]))
        i2, i3, p, coarse = sc.i2, sc.i3, sc.p, (sc.coarse_i2, sc.coarse_i3)
    elif visible is not None:
        keep3 = np.flatnonzero(visible)
        sc = m.matcher.match_all(f2d.descriptors, m.descriptors[keep3])
        i2, i3, p, coarse = sc.i2, keep3[sc.i3], sc.p, (sc.coarse_i2, keep3[sc.coarse_i3])
    else:
        sc = m.matcher.match_all(f2d.descriptors, m.descriptors)
        i2, i3, p, coarse = sc.i2, sc.i3, sc.p, (sc.coarse_i2, sc.coarse_i3)
    stages["coarse"] = coarse
    keep = p > float(lcfg["min_probability"])
    i2, i3, p = i2[keep], i3[keep], p[keep]
    stages["forest"] = (i2, i3)
    if lcfg["two_way"]:
        best = two_way_best(i2, i3, p)
        i2, i3, p = i2[best], i3[best], p[best]
    stages["two_way"] = (i2, i3)
    lap("matcher")
    return Matches(f2d.keypoints[i2], m.xyz[i3], p, i2, i3, camera, full_camera, n_kp,
                   sc.num_scored, lap.t, f2d, stages)


def match_image(m: Map, image: np.ndarray, camera: Camera,
                overrides: Mapping[str, Any] | None = None,
                prior: PosePrior | None = None,
                distortion: np.ndarray | None = None) -> Matches:
    """The query steps of ``localize_image`` before the pose: SIFT, shortlist, matcher.

    ``image`` (H, W, 3) BGR uint8 with intrinsics ``camera`` (and ``distortion`` as
    ``localize_image``'s: the match pixels are then undistorted); for evaluations that
    run the pose stage several times (``core.pose.estimate.estimate_pose`` on the matches).
    """
    _check_query(image, camera)
    return _match(m, image, camera, _config(m, overrides), _Laps(), prior,
                  check_distortion(distortion))


def localize_image(m: Map, image: np.ndarray, camera: Camera,
                   overrides: Mapping[str, Any] | None = None,
                   prior: PosePrior | None = None,
                   distortion: np.ndarray | None = None,
                   features: FeatureCache | None = None,
                   intrinsics: IntrinsicsMode = "exact") -> LocalizationResult:
    """Localize a (H, W, 3) BGR uint8 image whose intrinsics are ``camera``.

    ``intrinsics``: how far ``camera`` is to be trusted. "exact": as sent (the matches can
    still say they contradict its focal length: a warning, and no success). "approximate"
    (EXIF, a device profile): the focal length (and the radial coefficient k1, with
    ``localize.estimate_k1``) is estimated with the pose, regularised towards the sent focal
    (``localize.focal_prior_sigma``). "unknown": the focal length is estimated from the
    matches alone (P4Pf; ``camera``'s fx, fy are only a guess of the scale to match at); the
    principal point is ``camera``'s either way. The result's ``camera_estimate`` holds the
    estimate.

    ``distortion``: OpenCV coefficients (k1, k2, p1, p2[, k3]) of the photo's lens (None =
    an undistorted pinhole photo); the SIFT keypoints are undistorted (core.query.intrinsics) and
    everything after them sees an ideal pinhole camera with the same K, so the result's
    ``inlier_points2d`` are undistorted pixel positions.

    ``prior`` (core.pose.prior): 3D keypoints no camera inside it could see are not matched, pose
    hypotheses outside it are dropped, and a refined pose outside it is not taken; an image
    the prior contradicts gets no pose.

    Poses in and out are in the scan's own frame: for a georeferenced map (``Map.origin``
    not zero) the prior is moved into the map's frame and the pose and inlier points back.

    ``features``: the same image's SIFT from its localization in other maps (core.query.multimap),
    reused where this map's features2d config and query scale are the same."""
    _check_query(image, camera)
    if prior is not None and not isinstance(prior, PosePrior):
        raise InvalidInputError(f"prior must be a core.pose.prior.PosePrior, got {type(prior)}")
    check_mode(intrinsics)
    dist = check_distortion(distortion)
    origin = m.origin
    if not np.any(origin):
        return _localize(m, image, camera, overrides, prior, dist, features, intrinsics)
    if prior is not None and prior.position is not None:
        prior = replace(prior, position=prior.position - origin)
    res = _localize(m, image, camera, overrides, prior, dist, features, intrinsics)
    pose = res.cam_from_world
    return replace(
        res, cam_from_world=None if pose is None else Pose(pose.R, pose.t - pose.R @ origin),
        inlier_points3d=None if res.inlier_points3d is None else res.inlier_points3d + origin)


def prior_reaches(m: Map, prior: PosePrior, cfg: Mapping[str, Any]) -> bool:
    """Whether a camera the prior admits (in the map's frame) could see any of the map's 3D
    keypoints within ``localize.prior_max_distance_m`` of ``cfg`` (the map's resolved
    config, or it with overrides), whatever its orientation. False routes a query away
    from a sub-map of a large site (core.query.multimap) before its SIFT is even extracted."""
    if prior.position is None:
        return True
    d = float(cfg["localize"]["prior_max_distance_m"])
    return bool(prior.point_mask(m.xyz, d, 180.0).any())


def _localize(m: Map, image: np.ndarray, camera: Camera, overrides: Mapping[str, Any] | None,
              prior: PosePrior | None, dist: np.ndarray | None = None,
              features: FeatureCache | None = None, mode: IntrinsicsMode = "exact"
              ) -> LocalizationResult:
    """``localize_image`` in the map's frame."""
    cfg = _config(m, overrides)
    lap = _Laps()
    if prior is not None and not prior_reaches(m, prior, cfg):
        lap("prior")
        return LocalizationResult(
            False, None, 0, 0, 0, 0, 0.0,
            f"the prior lies outside this map: no 3D keypoint within "
            f"{float(cfg['localize']['prior_max_distance_m']):g} m of its ball", lap.t)
    mt = _match(m, image, camera, cfg, lap, prior, dist, features, mode)
    t, n_kp, n_scored, n_match = lap.t, mt.num_keypoints, mt.num_scored_pairs, len(mt.points2d)
    if n_kp < 4:
        return LocalizationResult(False, None, n_kp, 0, 0, 0, 0.0,
                                  "too few image keypoints (textureless or tiny image)", t)
    if n_match < 4:
        return LocalizationResult(False, None, n_kp, n_scored, n_match, 0, 0.0,
                                  f"too few 2D-3D matches ({n_match})", t)
    thr = float(cfg["pose"]["threshold_px"])
    sent = mt.camera  # the request's camera, in the pixels SIFT ran on
    if mode == "exact":
        est = estimate_pose(mt.points2d, mt.points3d, mt.camera, cfg["pose"],
                            prior=mt.probability, pose_prior=prior)
    else:
        est, mt = self_calibrate(mt, cfg, mode, prior)
    lap("pose")
    if est is None:
        within = "" if prior is None else " within the prior"
        return LocalizationResult(False, None, n_kp, n_scored, n_match, 0, 0.0,
                                  f"no pose{within} consistent with enough matches", t)
    ref = refine(m, mt, est.cam_from_world, thr, cfg["refine"])
    if ref is not None and mode != "exact" and ref.accepted:
        ref, mt = recalibrate(m, mt, ref, cfg, mode, sent)
    if ref is not None:
        lap("refine")
        if ref.accepted and prior is not None and not prior.admits_pose(ref.cam_from_world):
            ref = replace(ref, cam_from_world=est.cam_from_world, accepted=False,
                          reason="the refined pose lies outside the prior")
    pose = ref.cam_from_world if ref is not None else est.cam_from_world
    inl2d = unscale_pixels(mt.points2d[est.inliers], mt.input_camera, mt.camera)  # caller's px
    estimate = None if mode == "exact" else camera_estimate(mt)
    check = CameraCheck()
    if estimate is None and ref is not None:
        own = m.calibration.own_camera() if m.calibration is not None else None
        check = exact_check(m, mt, ref, cfg, own)
    q = replace(pose_quality(pose, mt.points2d, mt.points3d, mt.probability, mt.camera, thr),
                **evidence(ref, check))
    conf, model, gate, (sig_p, sig_r) = judge(m, q, est, n_match,
                                                cfg["localize"]["min_confidence"])
    warnings: tuple[str, ...] = check.warnings
    if estimate is not None:  # the focal length's uncertainty moves the camera along its axis
        rel = estimate.focal_sigma_px / estimate.camera.fx
        if math.isfinite(rel) and sig_p is not None and math.isfinite(q.median_depth_m):
            sig_p = math.hypot(sig_p, q.median_depth_m * rel)
        warnings = (camera_warnings(mt.camera, mt.principal_sigma_px, sent, cfg)
                    or estimate_check(mt, ref, cfg, sent, m))
    lap("confidence")
    # a refused pose is returned too, with success false and why (the client may take it
    # at its own risk, e.g. with a lower min_confidence of its own)
    why = None
    if conf < gate or warnings:
        why = (f"confidence {conf:.3f} is below the success threshold {gate:.3f} "
               f"({q.num_inliers} inliers)") if conf < gate else warnings[0]
    return LocalizationResult(
        why is None, pose, n_kp, n_scored, n_match, est.num_inliers, conf, why, t, inl2d,
        mt.points3d[est.inliers], ref, q, model, gate, sig_p, sig_r, estimate, warnings)


def evidence(ref: Refinement | None, check: CameraCheck) -> dict[str, Any]:
    """The PoseQuality fields beyond the learned matches: the guided refinement's inliers
    (0 without one) and the focal offset and k1 of ``check`` with their standard errors."""
    return {"guided_inliers": ref.num_inliers if ref is not None else 0,
            "focal_offset": check.focal_offset, "focal_sigma": check.focal_sigma,
            "k1": check.k1, "k1_sigma": check.k1_sigma}


def judge(m: Map, q: PoseQuality, est: PoseEstimate, num_matches: int,
          min_confidence: float | None) -> tuple[float, str, float, tuple[float, float]]:
    """(confidence, model name, success threshold, (position sigma m, rotation sigma deg)) of
    a pose: the map's calibrated model (core.pose.confidence) or, for maps built without one, the
    heuristic of core.pose.estimate with uncalibrated sigmas. ``min_confidence`` None = the
    map's threshold."""
    cal = m.calibration
    if cal is not None:
        conf, model, gate, sig = (cal.probability(q), "calibrated", cal.success_threshold,
                                  cal.sigmas(q))
    else:
        conf, model, gate = pose_confidence(est, num_matches), "heuristic", HEURISTIC_THRESHOLD
        sig = (q.position_sigma_m, q.rotation_sigma_deg)
    return conf, model, gate if min_confidence is None else float(min_confidence), sig


# the guided refinement on a query's matches (core.query.matches), by its older name
refine = guided_refinement
