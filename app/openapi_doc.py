"""What the OpenAPI document says beyond the models: an example for every request body and
response (values of a real demo-map query and build), and the Retry-After header of the 503
that overload answers. ``install`` wraps ``app.openapi`` so that the served /openapi.json and
openapi/openapi.json (app/openapi_export.py) carry them; tests/app/test_contract.py checks
that every operation has them and that each example is valid against its schema.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from fastapi import FastAPI

from core import __version__
from core.geometry import Pose
from core.query.result import pose_fields


def _rounded(v: Any) -> Any:
    if isinstance(v, float):
        return round(v, 6) + 0.0  # no -0.0
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_rounded(x) for x in v]
    return v


def _pose_example() -> dict[str, Any]:
    """The pose fields as the service writes them (core.query.result.pose_fields) for a camera
    at (2.43, 1.12, 1.35) m looking along the map's -x axis, z up (issue 30: a hand-written
    quaternion encoded R^T and contradicted its matrix)."""
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    center = np.array([2.43, 1.12, 1.35])
    return dict(_rounded(pose_fields(Pose(R, -R @ center))))


_POSE = _pose_example()
LOCALIZED: dict[str, Any] = {
    "map_id": "demo", "map_version": "20261216T142108Z-db9189", "success": True, **_POSE,
    "num_keypoints": 2000, "num_scored_pairs": 6004, "num_matches": 641, "num_inliers": 603,
    "confidence": 0.999, "confidence_model": "calibrated", "success_threshold": 0.727,
    "position_sigma_m": 0.0021, "rotation_sigma_deg": 0.035, "refined": True, "reason": None,
    "warnings": [],
    "intrinsics": {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "source": "request",
                   "dist": None, "focal_sigma_px": None, "mode": "exact", "given": None},
    "attempts": [{"map_id": "demo", "success": True, "confidence": 0.999,
                  "num_inliers": 603, "reason": None}],
    "render_png": None, "render_jpeg": None,
    "timings_ms": {"queue": 0.1, "decode": 4.1, "features2d": 93.0, "candidates": 40.2,
                   "matcher": 61.3, "pose": 12.0, "refine": 31.0, "confidence": 0.4,
                   "total": 246.0, "render": 0.0},
}
MAP_INFO: dict[str, Any] = {
    "id": "demo", "version": "20261216T142108Z-db9189", "preset": "demo",
    "n_keypoints3d": 9734, "created_at": "2026-12-16T14:21:08.412Z", "default": True,
    "bounds": {"min": [-0.52, -0.31, 0.12], "max": [4.61, 3.22, 2.55]},
    "confidence_model": "calibrated", "success_threshold": 0.958,
    "success_tradeoff": [
        {"threshold": 0.5, "success_rate_good": 0.97, "false_success_rate": 0.05,
         "successes": 131},
        {"threshold": 0.958, "success_rate_good": 0.81, "false_success_rate": 0.0,
         "successes": 99}],
    "stats": None,
}
JOB: dict[str, Any] = {
    "id": "0123456789abcdef0123456789abcdef", "map_id": "office", "preset": "fast",
    "source": "upload", "state": "running",
    "progress": {"stage": "matcher", "fraction": 0.42, "eta_s": 95.0},
    "queue_position": None, "error": None, "map_version": None,
    "created_at": "2026-12-16T15:00:00.000Z",
    "started_at": "2026-12-16T15:00:01.250Z", "finished_at": None,
}


def _error(code: str, message: str, **details: Any) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "details": details}}


# one example error per status; ``_ERRORS_BY_ROUTE`` overrides where a route's is other
_ERRORS: dict[int, dict[str, Any]] = {
    400: _error("invalid_input", "map id must match [a-z0-9][a-z0-9_-]{0,63} (lower-case "
                "letters, digits, - and _)", field="map_id"),
    401: _error("unauthorized", "missing X-API-Key header"),
    403: _error("forbidden", "wrong API key"),
    404: _error("map_not_found", "no map 'office' is loaded", map_id="office"),
    408: _error("request_timeout", "the request body did not arrive within 30 s"),
    409: _error("job_in_progress", "map 'office' has a build in progress",
                job_id="0123456789abcdef0123456789abcdef"),
    413: _error("payload_too_large", "image is larger than the limit of 10485760 bytes",
                max_bytes=10485760),
    415: _error("unsupported_media_type", "image must be a JPEG or PNG file"),
    422: _error("invalid_field", "prior.radius_m must be a positive number of metres",
                field="prior.radius_m"),
    429: _error("too_many_requests", "client 'arapp' is over its rate of 60 localizations a "
                "minute; retry after 1 s", client="arapp", rate_per_min=60.0),
    503: _error("overloaded", "server busy: 2 localizations running and 2 waiting; retry "
                "later", max_concurrency=2, max_queue=2),
    504: _error("timeout", "the localization did not finish within 30 s"),
}
_ERRORS_BY_ROUTE: dict[tuple[str, str, int], dict[str, Any]] = {
    ("get", "/jobs/{job_id}", 404): _error("job_not_found", "no job "
                                          "'0123456789abcdef0123456789abcdef'"),
    ("delete", "/jobs/{job_id}", 404): _error("job_not_found", "no job "
                                             "'0123456789abcdef0123456789abcdef'"),
    ("post", "/localize", 409): _error(
        "no_preview", "map 'demo' was built without a preview cloud, so render=true has "
        "nothing to draw: rebuild the map", map_id="demo"),
    ("get", "/readyz", 503): _error("not_ready", "default map 'demo' is not loaded",
                                    default_map="demo", maps_loaded=0),
    ("delete", "/maps/{map_id}", 409): _error(
        "default_map", "'demo' is the default map: pass force=true to delete it"),
    ("post", "/maps", 400): _error("invalid_input", "unknown option config.pose.treshold_px; "
                                   "known: ['max_iterations', 'sampling', 'threshold_px']"),
    ("post", "/maps", 415): _error("unsupported_media_type", "scene archive must be a tar "
                                   "(optionally gzip, bzip2 or xz compressed) or zip file"),
}
_OK: dict[tuple[str, str, int], Any] = {
    ("get", "/healthz", 200): {"status": "ok", "version": __version__},
    ("get", "/readyz", 200): {"status": "ready", "default_map": "demo", "maps_loaded": 2},
    ("post", "/localize", 200): LOCALIZED,
    ("get", "/maps", 200): {"default_map": "demo", "maps": [MAP_INFO], "failed": None},
    ("get", "/maps/{map_id}", 200): MAP_INFO,
    ("post", "/maps", 202): JOB | {"state": "queued", "progress": {
        "stage": None, "fraction": 0.0, "eta_s": None}, "queue_position": 1,
        "started_at": None},
    ("get", "/jobs/{job_id}", 200): JOB,
    ("get", "/jobs", 200): {"jobs": [JOB]},
    ("delete", "/jobs/{job_id}", 200): JOB | {
        "state": "cancelled", "progress": {"stage": "matcher", "fraction": 0.42, "eta_s": None},
        "error": "cancelled by a client (DELETE /jobs/{id})",
        "finished_at": "2026-12-16T15:00:40.500Z"},
    ("get", "/metrics", 200): (
        "# HELP scanloc_http_requests_total HTTP requests by route and status\n"
        "# TYPE scanloc_http_requests_total counter\n"
        'scanloc_http_requests_total{route="/localize",status="200"} 42.0\n'),
}
# request bodies by (method, path, media type); binary parts as a placeholder string
_REQUESTS: dict[tuple[str, str, str], dict[str, Any]] = {
    ("post", "/localize", "multipart/form-data"): {
        "image": "(the JPEG or PNG file)", "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5,
        "map_id": ["demo"]},
    ("post", "/maps", "application/json"): {
        "map_id": "office", "preset": "fast", "scene_path": "office-scan"},
    ("post", "/maps", "multipart/form-data"): {
        "map_id": "office", "preset": "fast", "archive": "(the scene as .tar.gz or .zip)"},
}
RETRY_AFTER = {"description": "seconds to wait before retrying (503 overloaded)",
               "schema": {"type": "integer", "minimum": 0}}


def add_examples(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with the examples and the Retry-After header added (in place)."""
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            for code, resp in op.get("responses", {}).items():
                status = int(code)
                example = (_OK.get((method, path, status)) if status < 400 else
                           _ERRORS_BY_ROUTE.get((method, path, status), _ERRORS.get(status)))
                for content in resp.get("content", {}).values():
                    if example is not None:
                        content["example"] = example
                if (path, status) == ("/localize", 503):
                    resp.setdefault("headers", {})["Retry-After"] = RETRY_AFTER
            for media, content in op.get("requestBody", {}).get("content", {}).items():
                if (method, path, media) in _REQUESTS:
                    content["example"] = _REQUESTS[(method, path, media)]
    return doc


def install(app: FastAPI) -> None:
    """Make ``app.openapi()`` return the document with ``add_examples`` applied."""
    base: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = add_examples(base())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
