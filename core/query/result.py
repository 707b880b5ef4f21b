"""The outcome of one localization (``core.query.localize.localize_image``) and its JSON shape."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.geometry import Camera, Pose
from core.pose.confidence import PoseQuality
from core.pose.refine import Refinement
from core.query.conventions import arkit_world_from_camera, world_from_cam
from core.query.intrinsics import Mode

# the intrinsics modes of a query (core.query.intrinsics, where they are checked)
IntrinsicsMode = Mode


@dataclass(frozen=True)
class CameraEstimate:
    """The query camera as estimated with the pose (intrinsics ``approximate`` or
    ``unknown``): ``camera`` in the caller's pixels, its radial coefficient ``k1`` (OpenCV,
    normalised coordinates; 0 when not estimated), 1-sigma ``focal_sigma_px`` (NaN when not
    determined)."""

    camera: Camera
    k1: float
    focal_sigma_px: float

    def to_dict(self) -> dict[str, Any]:
        c = self.camera
        sig = self.focal_sigma_px
        return {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "source": "estimated",
                "dist": [self.k1, 0.0, 0.0, 0.0] if self.k1 else None,
                "focal_sigma_px": sig if math.isfinite(sig) else None}


@dataclass(frozen=True)
class LocalizationResult:
    """Outcome of one query. ``success`` False: ``reason`` says why; ``cam_from_world`` is
    None when no pose was found, and the refused pose when one was found but not trusted (its
    confidence below ``success_threshold``, or ``warnings``). Counts: SIFT keypoints, pairs the
    forest scored, matches kept (p > 0.5, two-way best), pose inliers. ``timings_ms`` per
    stage."""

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
    # the intrinsics as estimated with the pose (intrinsics "approximate" / "unknown")
    camera_estimate: CameraEstimate | None = None
    # what the pixels say against the request (e.g. a focal length they contradict)
    warnings: tuple[str, ...] = ()

    @property
    def refined(self) -> bool:
        """True when the guided refinement replaced the pose stage's pose."""
        return self.refinement is not None and self.refinement.accepted

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON, one shape for the CLI and the HTTP API (app.schemas.
        LocalizeResponse documents every field): the pose as ``cam_from_world`` (x_cam = R
        x_world + t, OpenCV camera axes), ``world_from_cam`` (camera position and xyzw
        quaternion in the map frame), ``camera_center`` and ``arkit_world_from_camera``
        (core.query.conventions); all None without a finite pose (a refused pose is given, with
        ``success`` false). ``estimated_intrinsics``: the
        camera estimated with the pose (None when the request's intrinsics were used)."""
        p = self.cam_from_world
        if p is not None and not (np.all(np.isfinite(p.R)) and np.all(np.isfinite(p.t))):
            p = None  # never NaN in JSON
        pose = pose_fields(p)
        lost = self.success and p is None
        conf = self.confidence if math.isfinite(self.confidence) else 0.0
        est = self.camera_estimate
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
            "estimated_intrinsics": None if est is None else est.to_dict(),
            "warnings": list(self.warnings),
            "timings_ms": self.timings_ms,
        }


def _finite(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


def pose_fields(p: Pose | None) -> dict[str, Any]:
    """An answer's pose fields of ``cam_from_world`` ``p`` (all None without a pose):
    ``cam_from_world`` (quaternion_wxyz, rotation, translation), ``world_from_cam``
    (position, quaternion_xyzw), ``camera_center`` and ``arkit_world_from_camera``."""
    if p is None:
        return {"cam_from_world": None, "world_from_cam": None, "camera_center": None,
                "arkit_world_from_camera": None}
    position, quat_xyzw = world_from_cam(p)
    return {"cam_from_world": {"quaternion_wxyz": p.quat_wxyz.tolist(),
                               "rotation": p.R.tolist(), "translation": p.t.tolist()},
            "world_from_cam": {"position": position, "quaternion_xyzw": quat_xyzw},
            "camera_center": position,
            "arkit_world_from_camera": arkit_world_from_camera(p).tolist()}
