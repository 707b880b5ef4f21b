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
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from core.confidence import HEURISTIC_THRESHOLD, PoseQuality, pose_quality
from core.config import merge_config
from core.conventions import arkit_world_from_camera, world_from_cam
from core.errors import InvalidInputError
from core.features.features2d import FeatureCache, Features2D, extract_2d
from core.geometry import Camera, Pose
from core.intrinsics import check_distortion, undistort_pixels
from core.io.mapio import Map
from core.localize_config import check_config
from core.matching.matcher import two_way_best
from core.pose.estimate import PoseEstimate, estimate_pose, pose_confidence
from core.pose.refine import Refinement, refine_pose
from core.prior import PosePrior


@dataclass(frozen=True)
class LocalizationResult:
    """Outcome of one query. ``cam_from_world`` is None when ``success`` is False, and
    ``reason`` says why. Counts: SIFT keypoints, pairs the forest scored, matches kept
    (p > 0.5, two-way best), pose inliers. ``timings_ms`` per stage."""

    success: bool
    cam_from_world: Pose | None
    num_keypoints: int
    num_scored_pairs: int
    num_matches: int
    num_inliers: int
    confidence: float
    reason: str | None
    timings_ms: dict[str, float] = field(default_factory=dict)
    # (I, 2) pixels of the input image (undistorted positions when distortion was given)
    inlier_points2d: np.ndarray | None = None
    inlier_points3d: np.ndarray | None = None  # (I, 3) metres
    refinement: Refinement | None = None  # the guided refinement's outcome, when it ran
    # the evidence the confidence was computed from (None when no pose was found)
    quality: PoseQuality | None = None
    confidence_model: str = "heuristic"  # "calibrated" (map's fitted model) | "heuristic"
    success_threshold: float | None = None  # confidence a pose needed to count as a success
    position_sigma_m: float | None = None  # RMS camera-centre error estimate, metres
    rotation_sigma_deg: float | None = None  # RMS rotation error estimate, degrees

    @property
    def refined(self) -> bool:
        """True when the guided refinement replaced the pose stage's pose."""
        return self.refinement is not None and self.refinement.accepted

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON, one shape for the CLI and the HTTP API (app.schemas.
        LocalizeResponse documents every field): the pose as ``cam_from_world`` (x_cam = R
        x_world + t, OpenCV camera axes), ``world_from_cam`` (camera position and xyzw
        quaternion in the map frame), ``camera_center`` and ``arkit_world_from_camera``
        (core.conventions); all None without a finite pose."""
        p = self.cam_from_world
        if p is not None and not (np.all(np.isfinite(p.R)) and np.all(np.isfinite(p.t))):
            p = None  # never NaN in JSON
        pose: dict[str, Any] = {"cam_from_world": None, "world_from_cam": None,
                                "camera_center": None, "arkit_world_from_camera": None}
        if p is not None:
            position, quat_xyzw = world_from_cam(p)
            pose = {"cam_from_world": {"quaternion_wxyz": p.quat_wxyz.tolist(),
                                       "rotation": p.R.tolist(), "translation": p.t.tolist()},
                    "world_from_cam": {"position": position, "quaternion_xyzw": quat_xyzw},
                    "camera_center": position,
                    "arkit_world_from_camera": arkit_world_from_camera(p).tolist()}
        lost = self.success and p is None
        conf = self.confidence if math.isfinite(self.confidence) else 0.0
        return {
            "success": self.success and p is not None, **pose,
            "num_keypoints": self.num_keypoints,
            "num_scored_pairs": self.num_scored_pairs, "num_matches": self.num_matches,
            "num_inliers": self.num_inliers, "confidence": min(1.0, max(0.0, conf)),
            "reason": "the pose is not finite" if lost else self.reason,
            "refined": self.refined,
            "confidence_model": self.confidence_model,
            "success_threshold": self.success_threshold,
            "position_sigma_m": _finite(self.position_sigma_m),
            "rotation_sigma_deg": _finite(self.rotation_sigma_deg),
            "timings_ms": self.timings_ms,
        }


def _finite(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


def scale_query(image: np.ndarray, camera: Camera, max_side: int) -> tuple[np.ndarray, Camera]:
    """Downscale an image whose longer side exceeds ``max_side`` px (0 = never), with K."""
    h, w = image.shape[:2]
    s = max_side / max(h, w) if max_side and max(h, w) > max_side else 1.0
    if s == 1.0:
        return image, camera
    size = (round(w * s), round(h * s))
    if min(size) < 1:
        raise InvalidInputError(
            f"image {w}x{h} has an extreme aspect ratio: downscaled to a longer side of "
            f"{max_side} px (localize.max_image_side) its shorter side of {min(h, w)} px "
            f"would be {min(h, w) * s:.3g} px, which rounds to 0", field="image", width=w,
            height=h, max_image_side=max_side)
    img = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    # pixel centres at integers: x' = (x + 0.5) * s - 0.5
    cam = Camera(camera.fx * s, camera.fy * s, (camera.cx + 0.5) * s - 0.5,
                 (camera.cy + 0.5) * s - 0.5, img.shape[1], img.shape[0])
    return img, cam


def unscale_pixels(xy: np.ndarray, full: Camera, scaled: Camera) -> np.ndarray:
    """Pixels (N, 2) of the ``scale_query`` copy back in the input image:
    x = (x' + 0.5) / s - 0.5, the inverse of the mapping above."""
    s = full.fx / scaled.fx
    return (xy + 0.5) * s - 0.5


@dataclass(frozen=True)
class Matches:
    """The 2D-3D matches of one query image: forest probability > ``min_probability`` and,
    with ``two_way``, two-way best.

    ``points2d`` (M, 2) px in the image SIFT ran on, whose intrinsics are ``camera`` (a
    downscaled copy with ``max_image_side``; ``input_camera`` is the caller's), ``points3d``
    (M, 3) metres, ``probability`` (M,) forest confidence, ``index2d`` / ``index3d`` (M,) into
    the query's keypoints and the map's 3D keypoints. ``num_keypoints`` SIFT keypoints,
    ``num_scored_pairs`` pairs the forest scored, ``timings_ms`` per stage so far;
    ``features`` the query's SIFT (in the image SIFT ran on).
    """

    points2d: np.ndarray
    points3d: np.ndarray
    probability: np.ndarray
    index2d: np.ndarray
    index3d: np.ndarray
    camera: Camera
    input_camera: Camera
    num_keypoints: int
    num_scored_pairs: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    features: Features2D | None = None
    # pairs (index2d, index3d) surviving each matching stage, in order: "shortlist" (fast
    # preset), "coarse" (the pairs the forest scored), "forest" (p > min_probability),
    # "two_way" (= the matches)
    stages: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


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
    # the map's resolved config is shared between requests: read only, merged when overridden
    if not overrides:
        return m.resolved_config
    cfg = merge_config(m.resolved_config, overrides, "config")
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
           features: FeatureCache | None = None) -> Matches:
    lcfg = cfg["localize"]
    full_camera = camera
    side = int(lcfg["max_image_side"])
    image, camera = scale_query(image, camera, side)
    f2d = (extract_2d(image, cfg["features2d"]) if features is None else
           features.get(cfg["features2d"], side, lambda: extract_2d(image, cfg["features2d"])))
    f2d = _undistorted(f2d, camera, distortion)
    lap("features2d")
    n_kp = len(f2d)
    if n_kp < 4:
        empty = np.zeros(0, np.int64)
        return Matches(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), empty, empty, camera,
                       full_camera, n_kp, 0, lap.t)
    # a prior keeps only the 3D keypoints a camera inside it could see
    visible = None if prior is None else prior.point_mask(
        m.xyz, float(lcfg["prior_max_distance_m"]), _half_fov_deg(camera))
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
                   features: FeatureCache | None = None) -> LocalizationResult:
    """Localize a (H, W, 3) BGR uint8 image whose intrinsics are ``camera``.

    ``distortion``: OpenCV coefficients (k1, k2, p1, p2[, k3]) of the photo's lens (None =
    an undistorted pinhole photo); the SIFT keypoints are undistorted (core.intrinsics) and
    everything after them sees an ideal pinhole camera with the same K, so the result's
    ``inlier_points2d`` are undistorted pixel positions.

    ``prior`` (core.prior): 3D keypoints no camera inside it could see are not matched, pose
    hypotheses outside it are dropped, and a refined pose outside it is not taken; an image
    the prior contradicts gets no pose.

    Poses in and out are in the scan's own frame: for a georeferenced map (``Map.origin``
    not zero) the prior is moved into the map's frame and the pose and inlier points back.

    ``features``: the same image's SIFT from its localization in other maps (core.multimap),
    reused where this map's features2d config and query scale are the same."""
    _check_query(image, camera)
    if prior is not None and not isinstance(prior, PosePrior):
        raise InvalidInputError(f"prior must be a core.prior.PosePrior, got {type(prior)}")
    dist = check_distortion(distortion)
    origin = m.origin
    if not np.any(origin):
        return _localize(m, image, camera, overrides, prior, dist, features)
    if prior is not None and prior.position is not None:
        prior = replace(prior, position=prior.position - origin)
    res = _localize(m, image, camera, overrides, prior, dist, features)
    pose = res.cam_from_world
    return replace(
        res, cam_from_world=None if pose is None else Pose(pose.R, pose.t - pose.R @ origin),
        inlier_points3d=None if res.inlier_points3d is None else res.inlier_points3d + origin)


def prior_reaches(m: Map, prior: PosePrior, cfg: Mapping[str, Any]) -> bool:
    """Whether a camera the prior admits (in the map's frame) could see any of the map's 3D
    keypoints within ``localize.prior_max_distance_m`` of ``cfg`` (the map's resolved
    config, or it with overrides), whatever its orientation. False routes a query away
    from a sub-map of a large site (core.multimap) before its SIFT is even extracted."""
    if prior.position is None:
        return True
    d = float(cfg["localize"]["prior_max_distance_m"])
    return bool(prior.point_mask(m.xyz, d, 180.0).any())


def _localize(m: Map, image: np.ndarray, camera: Camera, overrides: Mapping[str, Any] | None,
              prior: PosePrior | None, dist: np.ndarray | None = None,
              features: FeatureCache | None = None) -> LocalizationResult:
    """``localize_image`` in the map's frame."""
    cfg = _config(m, overrides)
    lap = _Laps()
    if prior is not None and not prior_reaches(m, prior, cfg):
        lap("prior")
        return LocalizationResult(
            False, None, 0, 0, 0, 0, 0.0,
            f"the prior lies outside this map: no 3D keypoint within "
            f"{float(cfg['localize']['prior_max_distance_m']):g} m of its ball", lap.t)
    mt = _match(m, image, camera, cfg, lap, prior, dist, features)
    t, n_kp, n_scored, n_match = lap.t, mt.num_keypoints, mt.num_scored_pairs, len(mt.points2d)
    if n_kp < 4:
        return LocalizationResult(False, None, n_kp, 0, 0, 0, 0.0,
                                  "too few image keypoints (textureless or tiny image)", t)
    if n_match < 4:
        return LocalizationResult(False, None, n_kp, n_scored, n_match, 0, 0.0,
                                  f"too few 2D-3D matches ({n_match})", t)
    est = estimate_pose(mt.points2d, mt.points3d, mt.camera, cfg["pose"], prior=mt.probability,
                        pose_prior=prior)
    lap("pose")
    if est is None:
        within = "" if prior is None else " within the prior"
        return LocalizationResult(False, None, n_kp, n_scored, n_match, 0, 0.0,
                                  f"no pose{within} consistent with enough matches", t)
    inl2d = unscale_pixels(mt.points2d[est.inliers], mt.input_camera, mt.camera)  # caller's px
    thr = float(cfg["pose"]["threshold_px"])
    ref = refine(m, mt, est.cam_from_world, thr, cfg["refine"])
    if ref is not None:
        lap("refine")
        if ref.accepted and prior is not None and not prior.admits_pose(ref.cam_from_world):
            ref = replace(ref, cam_from_world=est.cam_from_world, accepted=False,
                          reason="the refined pose lies outside the prior")
    pose = ref.cam_from_world if ref is not None else est.cam_from_world
    q = pose_quality(pose, mt.points2d, mt.points3d, mt.probability, mt.camera, thr)
    conf, model, gate, (sig_p, sig_r) = judge(m, q, est, n_match,
                                                cfg["localize"]["min_confidence"])
    lap("confidence")
    if conf < gate:
        return LocalizationResult(
            False, None, n_kp, n_scored, n_match, est.num_inliers, conf,
            f"confidence {conf:.3f} is below the success threshold {gate:.3f} "
            f"({q.num_inliers} inliers)", t, refinement=ref, quality=q,
            confidence_model=model, success_threshold=gate)
    return LocalizationResult(
        True, pose, n_kp, n_scored, n_match, est.num_inliers, conf, None, t, inl2d,
        mt.points3d[est.inliers], ref, q, model, gate, sig_p, sig_r)


def judge(m: Map, q: PoseQuality, est: PoseEstimate, num_matches: int,
          min_confidence: float | None) -> tuple[float, str, float, tuple[float, float]]:
    """(confidence, model name, success threshold, (position sigma m, rotation sigma deg)) of
    a pose: the map's calibrated model (core.confidence) or, for maps built without one, the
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


def refine(m: Map, mt: Matches, coarse: Pose, threshold_px: float,
           config: Mapping[str, Any]) -> Refinement | None:
    """The guided refinement of ``coarse`` (core.pose.refine) in the caller's pixels, or None
    when it is disabled or the map has no lifted keypoints (maps built without it)."""
    if not config["enabled"] or m.lifted is None or mt.features is None:
        return None
    kp = unscale_pixels(mt.features.keypoints, mt.input_camera, mt.camera)
    s = mt.input_camera.fx / mt.camera.fx
    learned = (unscale_pixels(mt.points2d, mt.input_camera, mt.camera), mt.points3d,
               threshold_px * s)
    return refine_pose(coarse, kp, mt.features.descriptors, mt.input_camera, m.lifted, config,
                       learned)
