"""Response and request models (they are the OpenAPI contract: openapi/openapi.json)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.jobs import JobSource, JobState

Vec3 = list[float]
Mat = list[list[float]]

# core.map.ids.MAP_ID_RE (\A...\Z, Python) in JSON Schema's ECMA-262 regex dialect, where `$`
# never matches before a final newline; the routes enforce it (400 invalid_input, field map_id)
MAP_ID_PATTERN = "^[a-z0-9][a-z0-9_-]{0,63}$"
MAP_ID_TEXT = "map id: [a-z0-9][a-z0-9_-]{0,63} (lower-case letters, digits, - and _)"
# the ids app.jobs.JobStore issues (uuid4().hex); GET /jobs/{job_id} is 404 for any other
JOB_ID_PATTERN = "^[0-9a-f]{32}$"
# scene_path: every OS call refuses a NUL byte (400)
NO_NUL_PATTERN = "^[^\\u0000]*$"


def config_schema() -> dict[str, Any]:
    """JSON Schema of POST /maps ``config``: every stage of core.build.presets.STAGE_DEFAULTS
    and its options, nested as there; an unknown key or a non-object where the defaults hold
    an object is refused (400), and so is every value the stages' own checks refuse at
    submission (core.build.presets.STAGE_SCHEMAS: the localize, cloud and matcher options,
    declared beside those checks). Option values are otherwise not checked when the job is
    submitted (a job with unusable ones fails)."""
    from core.build.presets import STAGE_DEFAULTS, STAGE_SCHEMAS

    def section(defaults: dict[str, Any]) -> dict[str, Any]:
        return {"type": "object", "additionalProperties": False, "properties": {
            k: section(v) if isinstance(v, dict) else {} for k, v in defaults.items()}}

    def merge(into: dict[str, Any], constraints: dict[str, Any]) -> None:
        for key, value in constraints.items():
            props = into["properties"]
            if "properties" in value and key in props and "properties" in props[key]:
                merge(props[key], value["properties"])
            else:
                props[key] = value

    schema = section(STAGE_DEFAULTS)
    for stage, constraints in STAGE_SCHEMAS.items():
        merge(schema["properties"][stage], constraints)
    return schema


def _config_field(schema: dict[str, Any]) -> None:
    schema["anyOf"] = [config_schema(), {"type": "null"}]


class CamFromWorld(BaseModel):
    """x_cam = rotation @ x_world + translation; OpenCV camera axes (x right, y down, z fwd)."""

    quaternion_wxyz: list[float] = Field(description="unit quaternion (w, x, y, z) of rotation")
    rotation: Mat = Field(description="3x3, row-major")
    translation: Vec3 = Field(description="metres")


class WorldFromCam(BaseModel):
    """The camera's pose in the map frame (the inverse of cam_from_world): where it is and how
    it is turned, OpenCV camera axes (x right, y down, z forward; ROS's camera optical frame).
    For ARKit / ARCore's camera axes use arkit_world_from_camera."""

    position: Vec3 = Field(description="camera centre in the map frame, metres")
    quaternion_xyzw: list[float] = Field(
        description="unit quaternion (x, y, z, w) of the camera-to-map rotation (ROS, Eigen "
                    "coefficients, Unity and three.js order)")


class Timings(BaseModel):
    """Milliseconds per stage; 0 for a stage that did not run (e.g. candidates in the paper
    preset, pose after too few matches). ``queue`` is the wait for a free worker, ``total``
    the wall time from the start of decoding to the end of pose estimation."""

    queue: float = 0.0
    decode: float = 0.0
    features2d: float = 0.0
    candidates: float = 0.0
    matcher: float = 0.0
    pose: float = 0.0
    refine: float = 0.0
    confidence: float = 0.0
    total: float = 0.0
    render: float = Field(default=0.0, description="drawing render_png (render=true), after "
                                                   "total")


class QueryIntrinsicsGiven(BaseModel):
    """The intrinsics a request came with (or their EXIF / guessed values)."""

    fx: float
    fy: float
    cx: float
    cy: float
    source: Literal["request", "exif_35mm", "exif_focal_plane", "guess"]
    dist: list[float] | None = None


class QueryIntrinsics(BaseModel):
    """The intrinsics the photo was localized with (pixels of the displayed image)."""

    fx: float = Field(description="focal length, pixels")
    fy: float = Field(description="focal length, pixels")
    cx: float = Field(description="principal point, pixels (the request's, else the image "
                                  "centre (width - 1) / 2)")
    cy: float = Field(description="principal point, pixels (the request's, else the image "
                                  "centre (height - 1) / 2)")
    source: Literal["request", "exif_35mm", "exif_focal_plane", "guess", "estimated"] = Field(
        description="where fx, fy came from: the request, the JPEG's EXIF "
                    "FocalLengthIn35mmFilm (f35 / 36 mm times the image's long side; an "
                    "approximation for photos that are not 3:2) or its FocalLength with the "
                    "FocalPlaneXResolution (sensor pixels per millimetre), a guess (0.8 times "
                    "the longer side; inside 'given' only), or 'estimated' with the pose "
                    "(intrinsics approximate or unknown)")
    dist: list[float] | None = Field(
        default=None, description="OpenCV distortion coefficients k1, k2, p1, p2[, k3]: the "
                                  "request's, or the estimated k1 (null: an undistorted "
                                  "pinhole photo)")
    focal_sigma_px: float | None = Field(
        default=None, description="estimated intrinsics: 1-sigma of the focal length, pixels")
    mode: Literal["exact", "approximate", "unknown"] | None = Field(
        default=None, description="how far the sent intrinsics were trusted (the request's "
                                  "intrinsics field, or its default)")
    given: QueryIntrinsicsGiven | None = Field(
        default=None, description="the intrinsics as sent, from the EXIF or guessed, before "
                                  "any estimation")


class MapAttempt(BaseModel):
    """How one of the maps a query named answered."""

    map_id: str
    success: bool
    confidence: float = Field(ge=0.0, le=1.0, description="as the response's confidence")
    num_inliers: int = Field(description="pose inliers in this map")
    reason: str | None = Field(description="why it failed in this map (null on success)")


class LocalizeResponse(BaseModel):
    map_id: str = Field(description="the map the pose is in: the one named, or of several the "
                                    "one with the best-supported answer")
    map_version: str
    success: bool
    cam_from_world: CamFromWorld | None = Field(
        description="null when no pose was found; with success false and a pose, the pose was "
                    "found but refused (confidence below success_threshold, or warnings): "
                    "reason says why, confidence and the sigmas say how far to trust it")
    world_from_cam: WorldFromCam | None = Field(
        default=None, description="the same pose as the camera's position and orientation in "
                                  "the map frame; null when no pose was found")
    camera_center: Vec3 | None = Field(description="camera centre in the map frame, metres")
    arkit_world_from_camera: Mat | None = Field(
        description="4x4 world_from_camera in the ARKit/ARCore camera convention (x right, "
                    "y up, camera looking along -z), world = the map's frame, metres. "
                    "Row-major nested list T[row][col] acting on column vectors; translation "
                    "in T[0..2][3]. ARKit simd_float4x4 / OpenGL float[16] are column-major: "
                    "use its transpose.")
    num_keypoints: int = Field(description="SIFT keypoints in the query")
    num_scored_pairs: int = Field(
        default=0, description="(2D, 3D) descriptor pairs the matcher's forest scored")
    num_matches: int = Field(description="2D-3D matches kept (p > 0.5, two-way best)")
    num_inliers: int = Field(description="matches consistent with the pose (also given when "
                                         "the confidence gate refused it)")
    confidence: float = Field(
        ge=0.0, le=1.0, description="probability that the pose is within 0.10 m and 5 deg of "
        "the truth: fitted at map build on images with known poses the matcher did not train "
        "on and on images of other places (confidence_model 'calibrated'); maps built without "
        "a calibration give the older hand-set heuristic ('heuristic'). Also given when "
        "success is false because the confidence fell short of success_threshold")
    confidence_model: Literal["calibrated", "heuristic"] = Field(
        default="heuristic", description="how confidence and the sigmas were computed")
    success_threshold: float | None = Field(
        default=None, description="confidence a pose needed to be a success: the request's "
        "min_confidence, else the map's (chosen at build for <= 1 % false successes on its "
        "calibration images; 0.5 for heuristic maps); null when no pose was found")
    position_sigma_m: float | None = Field(
        default=None, description="estimated RMS camera-centre error, metres (the pose "
        "covariance's sigma, scaled and with a floor added at map build so that it covers "
        "about 68 % of the errors of the map's calibration images; uncalibrated for heuristic "
        "maps). Errors the map's own images cannot show (the query's reference disagreeing "
        "with the scan) are not in it; null on failure")
    rotation_sigma_deg: float | None = Field(
        default=None, description="estimated RMS rotation error, degrees (as position_sigma_m)")
    refined: bool = Field(
        default=False, description="true when the guided refinement (matches to the map's "
        "lifted training keypoints around the first pose) replaced the first pose; false when "
        "it did not run (paper preset, maps built without it) or kept the first pose")
    reason: str | None = Field(description="why localization failed (null on success)")
    warnings: list[str] = Field(
        default_factory=list, description="what the pixels say against the request, e.g. a "
        "focal length the matches contradict (success is then false)")
    intrinsics: QueryIntrinsics | None = Field(
        default=None, description="the intrinsics the photo was localized with and their source")
    attempts: list[MapAttempt] | None = Field(
        default=None, description="every named map's answer, in the order named (one entry "
                                  "for a single map); the response's pose is the best of them")
    render_png: str | None = Field(
        default=None, description="with render=true: the picture of the localization as a "
                                  "base64-encoded PNG (photo | the map's cloud rendered from "
                                  "the pose | inliers and reprojections); else null")
    render_jpeg: str | None = Field(
        default=None, description="with render=true and render_format=jpeg: the same picture "
                                  "as a base64-encoded JPEG (render_png is then null); else "
                                  "null")
    timings_ms: Timings = Field(description="milliseconds per stage; with several maps, the "
                                            "stages' times summed over the maps")


class Bounds(BaseModel):
    min: Vec3 = Field(description="smallest x, y, z of the map's 3D keypoints, metres, map frame")
    max: Vec3 = Field(description="largest x, y, z of the map's 3D keypoints, metres, map frame")


class TradeoffPoint(BaseModel):
    threshold: float = Field(description="a success threshold (min_confidence)")
    success_rate_good: float = Field(description="share of the good poses (within 10 cm, 5 "
                                                 "deg) that succeed at it")
    false_success_rate: float = Field(description="share of the successes that are wrong")
    successes: int = Field(description="calibration images that succeed at it")


class MapInfo(BaseModel):
    """A served map. Everyone sees the non-secret fields; ``stats`` (build statistics) only
    with the admin key."""

    id: str
    version: str
    preset: str | None
    n_keypoints3d: int
    created_at: str | None = Field(description="ISO 8601, UTC")
    default: bool = Field(description="the map used when a query names none")
    bounds: Bounds | None = Field(default=None, description="extent of the map's 3D keypoints")
    confidence_model: Literal["calibrated", "heuristic"] = Field(
        default="heuristic", description="how the map's localizations compute confidence")
    success_threshold: float | None = Field(
        default=None, description="the confidence a pose needs to be a success by default "
                                  "(calibrated maps); a request's min_confidence overrides it")
    success_tradeoff: list[TradeoffPoint] | None = Field(
        default=None, description="what a min_confidence trades on the map's calibration "
        "images (out of fold: each scored by a model fitted without its trajectory block): per "
        "threshold, the share of good poses that succeed and of successes that are wrong; "
        "null for heuristic maps")
    stats: dict[str, Any] | None = Field(default=None, description="build statistics (admin)")


class FailedMap(BaseModel):
    id: str
    reason: str


class MapList(BaseModel):
    default_map: str
    maps: list[MapInfo]
    failed: list[FailedMap] | None = Field(
        default=None, description="map directories that could not be loaded (admin; null "
                                  "without the admin key)")


class JobProgress(BaseModel):
    stage: str | None
    fraction: float = Field(ge=0.0, le=1.0, description="share of the whole build done")
    eta_s: float | None = Field(
        default=None, description="seconds left at the rate so far (null before 2 % or when "
                                  "not running)")


class JobInfo(BaseModel):
    id: str
    map_id: str
    preset: str
    source: JobSource
    state: JobState
    progress: JobProgress
    queue_position: int | None = Field(
        default=None, ge=1, description="while queued: 1 = the next job to start")
    error: str | None
    map_version: str | None = Field(description="version of the map built (on success)")
    created_at: str
    started_at: str | None
    finished_at: str | None


class JobList(BaseModel):
    jobs: list[JobInfo] = Field(description="newest first")


class CreateMapRequest(BaseModel):
    """POST /maps as JSON (scene_path) or multipart form (archive upload or scene_path)."""

    model_config = ConfigDict(extra="forbid")

    map_id: str = Field(description=MAP_ID_TEXT + "; an existing map is replaced",
                        json_schema_extra={"pattern": MAP_ID_PATTERN})
    preset: Literal["paper", "fast"] = "fast"
    config: dict[str, Any] | None = Field(
        None, description="config overrides merged over the preset (unknown keys are refused)",
        json_schema_extra=_config_field)
    scene_path: str | None = Field(
        None, description="server-side scene directory under SCANLOC_SCENE_ROOT (relative "
                          "paths are taken from that root); or upload `archive` instead",
        json_schema_extra={"pattern": NO_NUL_PATTERN})


class Health(BaseModel):
    status: str
    version: str = Field(description="the scanloc version serving (as `scanloc --version` "
                                     "and the OpenAPI info give it)")


class Ready(BaseModel):
    status: str
    default_map: str
    maps_loaded: int
