"""The 2D-3D matches of one query (``Matches``), the pixels they live in, and the guided
refinement run on them (core.pose.refine in the caller's pixels)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from core.features.features2d import Features2D
from core.geometry import Camera, Pose
from core.map.mapio import Map
from core.pose.refine import Refinement, refine_pose
from core.query.intrinsics import undistort_pixels


def unscale_pixels(xy: np.ndarray, full: Camera, scaled: Camera) -> np.ndarray:
    """Pixels (N, 2) of the resampled copy (``core.query.localize.scale_image``) back in the input
    image: x = (x' + 0.5) / s - 0.5 per axis, the inverse of its mapping."""
    s = np.array([full.fx / scaled.fx, full.fy / scaled.fy])
    return (xy + 0.5) * s - 0.5


@dataclass(frozen=True)
class Matches:
    """The 2D-3D matches of one query image: forest probability > ``min_probability`` and,
    with ``two_way``, two-way best.

    ``points2d`` (M, 2) px in the image SIFT ran on, whose intrinsics are ``camera`` (a
    resampled copy, ``core.query.localize.query_scale``; ``input_camera`` is the caller's),
    ``points3d`` (M, 3) metres, ``probability`` (M,) forest confidence, ``index2d`` /
    ``index3d`` (M,) into the query's keypoints and the map's 3D keypoints. ``num_keypoints``
    SIFT keypoints, ``num_scored_pairs`` pairs the forest scored, ``timings_ms`` per stage so
    far; ``features`` the query's SIFT (in the image SIFT ran on). With an estimated camera
    (``with_camera``), ``k1`` is its radial coefficient, the keypoints are undistorted by it
    and ``raw_keypoints`` (K, 2) px are the keypoints as detected (after the request's own
    ``dist``).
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
    k1: float = 0.0
    raw_keypoints: np.ndarray | None = None
    focal_sigma_px: float = float("nan")  # of the estimated camera, in ``camera``'s pixels
    principal_sigma_px: float = float("nan")  # likewise, of its principal point

    @property
    def scale(self) -> np.ndarray:
        """(2,) input pixels per pixel of the image SIFT ran on, per axis."""
        return np.array([self.input_camera.fx / self.camera.fx,
                         self.input_camera.fy / self.camera.fy])


def detected_keypoints(mt: Matches) -> np.ndarray:
    """(K, 2) px: the query's keypoints as detected (after the request's own ``dist``), before
    any undistortion by an estimated k1 (``with_camera``)."""
    if mt.raw_keypoints is not None:
        return mt.raw_keypoints
    if mt.features is None:
        raise ValueError("the matches hold no features")
    return mt.features.keypoints


def with_camera(mt: Matches, camera: Camera, k1: float = 0.0,
                focal_sigma_px: float = float("nan")) -> Matches:
    """``mt`` as seen by ``camera`` (the same pixels' intrinsics, e.g. an estimated focal
    length and principal point; size as ``mt.camera``'s) with radial coefficient ``k1``: the
    keypoints and match pixels undistorted by it (a keypoint whose inverse does not converge is
    put far outside the image), ``input_camera`` scaled alike."""
    if mt.features is None:
        raise ValueError("with_camera needs the matches' features")
    raw = detected_keypoints(mt)
    kp = raw
    if k1 != 0.0:
        kp = undistort_pixels(raw, camera, np.array([k1, 0.0, 0.0, 0.0]))
        kp[~np.all(np.isfinite(kp), axis=1)] = -1e6
    s = mt.scale
    c = mt.input_camera
    full = Camera(camera.fx * s[0], camera.fy * s[1], (camera.cx + 0.5) * s[0] - 0.5,
                  (camera.cy + 0.5) * s[1] - 0.5, c.width, c.height)
    f = mt.features
    feats = Features2D(kp, f.descriptors, f.scales, f.angles)
    return replace(mt, points2d=kp[mt.index2d], camera=camera, input_camera=full,
                   features=feats, k1=float(k1), raw_keypoints=raw,
                   focal_sigma_px=float(focal_sigma_px))


def guided_refinement(m: Map, mt: Matches, coarse: Pose, threshold_px: float,
                      config: Mapping[str, Any]) -> Refinement | None:
    """The guided refinement of ``coarse`` (core.pose.refine) in the caller's pixels, or None
    when it is disabled or the map has no lifted keypoints (maps built without it)."""
    if not config["enabled"] or m.lifted is None or mt.features is None:
        return None
    kp = unscale_pixels(mt.features.keypoints, mt.input_camera, mt.camera)
    s = float(mt.scale[0])
    learned = (unscale_pixels(mt.points2d, mt.input_camera, mt.camera), mt.points3d,
               threshold_px * s)
    return refine_pose(coarse, kp, mt.features.descriptors, mt.input_camera, m.lifted, config,
                       learned)
