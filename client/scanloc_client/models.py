"""The API's responses as frozen dataclasses (openapi/openapi.json: LocalizeResponse, MapInfo,
MapList, JobInfo).

Frames and units: every position is in metres in the map's frame. ``cam_from_world`` maps a
map point into camera coordinates, ``x_cam = R @ x_world + t``, with OpenCV camera axes (x
right, y down, z forward); ``world_from_cam`` is its inverse (the camera's position and
orientation in the map, the same axes, which are ROS's camera optical frame);
``arkit_world_from_camera`` is that pose with ARKit/ARCore camera axes (x right, y up, looking
along -z). Fields the client does not know yet stay readable in ``raw``.
"""

from __future__ import annotations

import base64
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from .errors import InvalidResponse

__all__ = [
    "Bounds",
    "CamFromWorld",
    "FailedMap",
    "Job",
    "JobProgress",
    "Localization",
    "MapInfo",
    "MapList",
    "Timings",
    "WorldFromCam",
]

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Matrix = tuple[tuple[float, ...], ...]
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")


def _vec(v: Any, n: int, name: str) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise InvalidResponse(None, "invalid_response", f"{name} is not a list of {n} numbers")
    try:
        return tuple(float(x) for x in v)
    except (TypeError, ValueError) as e:
        raise InvalidResponse(None, "invalid_response", f"{name} holds a non-number") from e


def _mat(v: Any, rows: int, cols: int, name: str) -> Matrix:
    if not isinstance(v, list | tuple) or len(v) != rows:
        raise InvalidResponse(None, "invalid_response", f"{name} is not {rows}x{cols}")
    return tuple(_vec(r, cols, name) for r in v)


def _opt_float(v: Any) -> float | None:
    return None if v is None else float(v)


@dataclass(frozen=True)
class CamFromWorld:
    """``x_cam = rotation @ x_world + translation`` (OpenCV camera axes).

    quaternion_wxyz: unit quaternion (w, x, y, z) of ``rotation``; rotation: 3x3 row-major;
    translation: metres."""

    quaternion_wxyz: Quat
    rotation: Matrix
    translation: Vec3

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> CamFromWorld:
        q = _vec(d.get("quaternion_wxyz"), 4, "cam_from_world.quaternion_wxyz")
        t = _vec(d.get("translation"), 3, "cam_from_world.translation")
        return cls((q[0], q[1], q[2], q[3]), _mat(d.get("rotation"), 3, 3, "rotation"),
                   (t[0], t[1], t[2]))


@dataclass(frozen=True)
class WorldFromCam:
    """The camera's pose in the map frame (inverse of cam_from_world, OpenCV camera axes).

    position: camera centre, metres, map frame; quaternion_xyzw: unit quaternion (x, y, z, w)
    of the camera-to-map rotation (ROS, Eigen, Unity and three.js order)."""

    position: Vec3
    quaternion_xyzw: Quat

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> WorldFromCam:
        p = _vec(d.get("position"), 3, "world_from_cam.position")
        q = _vec(d.get("quaternion_xyzw"), 4, "world_from_cam.quaternion_xyzw")
        return cls((p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]))


@dataclass(frozen=True)
class Timings:
    """Milliseconds per stage of the server (0 for a stage that did not run); ``queue`` is
    the wait for a free worker, ``total`` decoding through pose estimation."""

    queue: float = 0.0
    decode: float = 0.0
    features2d: float = 0.0
    candidates: float = 0.0
    matcher: float = 0.0
    pose: float = 0.0
    refine: float = 0.0
    confidence: float = 0.0
    total: float = 0.0

    @classmethod
    def from_json(cls, d: Mapping[str, Any] | None) -> Timings:
        d = d or {}
        return cls(**{k: float(d.get(k) or 0.0) for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class MapAttempt:
    """How one of the maps a query named answered (Localization.attempts)."""

    map_id: str
    success: bool
    confidence: float
    num_inliers: int
    reason: str | None

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> MapAttempt:
        return cls(map_id=str(d["map_id"]), success=bool(d["success"]),
                   confidence=float(d.get("confidence") or 0.0),
                   num_inliers=int(d.get("num_inliers") or 0), reason=d.get("reason"))


@dataclass(frozen=True)
class UsedIntrinsics:
    """The intrinsics a photo was localized with (Localization.intrinsics), pixels of the
    displayed image. source: "request", "exif_35mm", "exif_focal_plane" or "estimated" (with
    the pose: intrinsics approximate or unknown); dist: OpenCV k1, k2, p1, p2[, k3] (the
    request's or the estimated k1); focal_sigma_px: 1-sigma of an estimated focal length;
    mode: how far the request trusted them; given: what the request came with (when the
    intrinsics were estimated)."""

    fx: float
    fy: float
    cx: float
    cy: float
    source: str
    dist: tuple[float, ...] | None = None
    focal_sigma_px: float | None = None
    mode: str | None = None
    given: UsedIntrinsics | None = None

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> UsedIntrinsics:
        dist, given = d.get("dist"), d.get("given")
        return cls(fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                   source=str(d.get("source")),
                   dist=None if dist is None else tuple(float(x) for x in dist),
                   focal_sigma_px=_opt_float(d.get("focal_sigma_px")), mode=d.get("mode"),
                   given=None if given is None else cls.from_json(given))


@dataclass(frozen=True)
class Localization:
    """The answer of POST /localize. ``success`` false is an answer, not an error: the pose
    fields are then None and ``reason`` says why (``confidence`` and ``num_inliers`` are still
    given when the confidence gate refused a pose).

    camera_center: metres, map frame (= world_from_cam.position); arkit_world_from_camera:
    row-major 4x4, ARKit/ARCore camera axes, metres (ARKit's simd_float4x4 is its transpose);
    confidence: probability that the pose is within 0.10 m and 5 deg of the truth;
    success_threshold: the confidence a pose needed; position_sigma_m (metres) and
    rotation_sigma_deg (degrees): estimated RMS errors; timings_ms: server stage timings;
    intrinsics: the ones used (estimated with the pose for approximate / unknown requests);
    warnings: why a found pose is not trusted (e.g. intrinsics the matches contradict)."""

    success: bool
    map_id: str
    map_version: str
    cam_from_world: CamFromWorld | None
    world_from_cam: WorldFromCam | None
    camera_center: Vec3 | None
    arkit_world_from_camera: Matrix | None
    num_keypoints: int
    num_scored_pairs: int
    num_matches: int
    num_inliers: int
    confidence: float
    confidence_model: str
    success_threshold: float | None
    position_sigma_m: float | None
    rotation_sigma_deg: float | None
    refined: bool
    reason: str | None
    timings_ms: Timings
    attempts: tuple[MapAttempt, ...] = ()
    intrinsics: UsedIntrinsics | None = None
    warnings: tuple[str, ...] = ()
    render_png: bytes | None = field(default=None, repr=False)  # with render=True: a PNG
    render_jpeg: bytes | None = field(default=None, repr=False)  # render_format="jpeg"
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Localization:
        try:
            cfw, wfc = d.get("cam_from_world"), d.get("world_from_cam")
            c = d.get("camera_center")
            center = None if c is None else _vec(c, 3, "camera_center")
            arkit = d.get("arkit_world_from_camera")
            return cls(
                success=bool(d["success"]), map_id=str(d["map_id"]),
                map_version=str(d["map_version"]),
                cam_from_world=None if cfw is None else CamFromWorld.from_json(cfw),
                world_from_cam=None if wfc is None else WorldFromCam.from_json(wfc),
                camera_center=None if center is None else (center[0], center[1], center[2]),
                arkit_world_from_camera=(None if arkit is None else
                                         _mat(arkit, 4, 4, "arkit_world_from_camera")),
                num_keypoints=int(d.get("num_keypoints") or 0),
                num_scored_pairs=int(d.get("num_scored_pairs") or 0),
                num_matches=int(d.get("num_matches") or 0),
                num_inliers=int(d.get("num_inliers") or 0),
                confidence=float(d.get("confidence") or 0.0),
                confidence_model=str(d.get("confidence_model") or "heuristic"),
                success_threshold=_opt_float(d.get("success_threshold")),
                position_sigma_m=_opt_float(d.get("position_sigma_m")),
                rotation_sigma_deg=_opt_float(d.get("rotation_sigma_deg")),
                refined=bool(d.get("refined", False)), reason=d.get("reason"),
                timings_ms=Timings.from_json(d.get("timings_ms")),
                attempts=tuple(MapAttempt.from_json(a) for a in d.get("attempts") or ()),
                intrinsics=(None if d.get("intrinsics") is None else
                            UsedIntrinsics.from_json(d["intrinsics"])),
                warnings=tuple(str(w) for w in d.get("warnings") or ()),
                render_png=(None if d.get("render_png") is None else
                            base64.b64decode(d["render_png"], validate=True)),
                render_jpeg=(None if d.get("render_jpeg") is None else
                             base64.b64decode(d["render_jpeg"], validate=True)),
                raw=dict(d))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InvalidResponse(None, "invalid_response",
                                  f"not a localization response ({type(e).__name__}: {e})") from e


@dataclass(frozen=True)
class Bounds:
    """Extent of a map's 3D keypoints: smallest and largest x, y, z, metres, map frame."""

    min: Vec3
    max: Vec3


@dataclass(frozen=True)
class MapInfo:
    """A served map (GET /maps/{id}); ``stats`` (build statistics) only with the admin key.

    n_keypoints3d: 3D keypoints; created_at: ISO 8601 UTC; default: the map used when a query
    names none; confidence_model: "calibrated" or "heuristic"."""

    id: str
    version: str
    preset: str | None
    n_keypoints3d: int
    created_at: str | None
    default: bool
    bounds: Bounds | None
    confidence_model: str
    stats: Mapping[str, Any] | None
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> MapInfo:
        try:
            b = d.get("bounds")
            bounds = None
            if b is not None:
                lo, hi = _vec(b.get("min"), 3, "bounds.min"), _vec(b.get("max"), 3, "bounds.max")
                bounds = Bounds((lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]))
            return cls(id=str(d["id"]), version=str(d["version"]), preset=d.get("preset"),
                       n_keypoints3d=int(d.get("n_keypoints3d") or 0),
                       created_at=d.get("created_at"), default=bool(d.get("default", False)),
                       bounds=bounds,
                       confidence_model=str(d.get("confidence_model") or "heuristic"),
                       stats=d.get("stats"), raw=dict(d))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InvalidResponse(None, "invalid_response",
                                  f"not a map description ({type(e).__name__}: {e})") from e


@dataclass(frozen=True)
class FailedMap:
    """A map directory the server could not load (admin only), with the reason."""

    id: str
    reason: str


@dataclass(frozen=True)
class MapList:
    """GET /maps: the served maps (iterable), the default map's id, and (admin only, else
    None) the map directories that failed to load."""

    default_map: str
    maps: tuple[MapInfo, ...]
    failed: tuple[FailedMap, ...] | None = None

    def __iter__(self) -> Iterator[MapInfo]:
        return iter(self.maps)

    def __len__(self) -> int:
        return len(self.maps)

    def ids(self) -> list[str]:
        return [m.id for m in self.maps]

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> MapList:
        try:
            failed = d.get("failed")
            return cls(default_map=str(d["default_map"]),
                       maps=tuple(MapInfo.from_json(m) for m in d["maps"]),
                       failed=None if failed is None else
                       tuple(FailedMap(str(f["id"]), str(f["reason"])) for f in failed))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InvalidResponse(None, "invalid_response",
                                  f"not a map list ({type(e).__name__}: {e})") from e


@dataclass(frozen=True)
class JobProgress:
    """The running stage (None before it starts), the fraction done, 0..1, and the seconds
    left at the rate so far (None before 2 % or when not running)."""

    stage: str | None
    fraction: float
    eta_s: float | None = None


@dataclass(frozen=True)
class Job:
    """A map-building job (GET /jobs/{id}). state: queued, running, succeeded, failed or
    cancelled; error: why it failed (or that it was cancelled); map_version: the map built
    (on success); queue_position: while queued, 1 = the next to start; times ISO 8601 UTC."""

    id: str
    map_id: str
    preset: str
    source: str
    state: JobState
    progress: JobProgress
    error: str | None
    map_version: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    queue_position: int | None = None

    @property
    def done(self) -> bool:
        """True once the job has succeeded, failed or been cancelled."""
        return self.state in ("succeeded", "failed", "cancelled")

    @property
    def succeeded(self) -> bool:
        return self.state == "succeeded"

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Job:
        try:
            state = d["state"]
            if state not in JOB_STATES:
                raise ValueError(f"unknown job state {state!r}")
            p = d.get("progress") or {}
            eta, pos = p.get("eta_s"), d.get("queue_position")
            return cls(id=str(d["id"]), map_id=str(d["map_id"]), preset=str(d.get("preset")),
                       source=str(d.get("source")), state=state,
                       progress=JobProgress(p.get("stage"), float(p.get("fraction") or 0.0),
                                            None if eta is None else float(eta)),
                       error=d.get("error"), map_version=d.get("map_version"),
                       created_at=str(d.get("created_at") or ""),
                       started_at=d.get("started_at"), finished_at=d.get("finished_at"),
                       queue_position=None if pos is None else int(pos))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InvalidResponse(None, "invalid_response",
                                  f"not a job ({type(e).__name__}: {e})") from e
