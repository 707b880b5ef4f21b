"""Shared pieces of the client's tests: a client on a fake URL whose waits are recorded (no
real sleeping), a fake clock, sample API bodies, and a multipart parser for the requests."""

from __future__ import annotations

import email
import email.policy
from dataclasses import dataclass, field
from typing import Any

import httpx
from scanloc_client import Client

URL = "http://scanloc.test"
KEY = "admin-key"


@dataclass
class FakeTime:
    """time.monotonic and time.sleep that advance together: sleeps are recorded, not slept."""

    now: float = 1000.0
    sleeps: list[float] = field(default_factory=list)

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def make_client(t: FakeTime, retries: int = 3, backoff: float = 0.5,
                max_retry_after: float = 30.0, timeout: float = 30.0) -> Client:
    return Client(URL, api_key=KEY, timeout=timeout, retries=retries, backoff=backoff,
                  max_retry_after=max_retry_after, sleep=t.sleep, clock=t.clock)


def error_body(code: str, message: str = "something is wrong",
               **details: object) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "details": details}}


def form_parts(request: httpx.Request) -> dict[str, tuple[str | None, str | None, bytes]]:
    """{field name: (file name, content type, bytes)} of a multipart/form-data request."""
    head = f"Content-Type: {request.headers['content-type']}\r\n\r\n".encode()
    msg = email.message_from_bytes(head + request.content, policy=email.policy.HTTP)
    parts = {}
    for part in msg.iter_parts():
        name = part.get_param("name", header="content-disposition")
        payload = part.get_payload(decode=True)
        if not isinstance(name, str) or not isinstance(payload, bytes):
            raise ValueError(f"not a form-data part: {part}")
        ctype = part.get("content-type")
        parts[name] = (part.get_filename(), None if ctype is None else str(ctype), payload)
    return parts


def localize_body(success: bool = True) -> dict[str, Any]:
    """A POST /localize answer as the server gives it (values of a demo-map query)."""
    common: dict[str, Any] = {
        "map_id": "demo", "map_version": "20261216T142108Z-db9189", "success": success,
        "num_keypoints": 2000, "num_scored_pairs": 6004,
        "timings_ms": {"queue": 0.1, "decode": 4.1, "features2d": 93.0, "candidates": 40.2,
                       "matcher": 61.3, "pose": 12.0, "refine": 31.0, "confidence": 0.4,
                       "total": 246.0}}
    if not success:
        return common | {
            "cam_from_world": None, "world_from_cam": None, "camera_center": None,
            "arkit_world_from_camera": None, "num_matches": 12, "num_inliers": 5,
            "confidence": 0.02, "confidence_model": "calibrated", "success_threshold": 0.727,
            "position_sigma_m": None, "rotation_sigma_deg": None, "refined": False,
            "reason": "confidence 0.02 below the success threshold 0.727"}
    return common | {
        "cam_from_world": {"quaternion_wxyz": [0.5, 0.5, 0.5, -0.5],
                           "rotation": [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]],
                           "translation": [-1.12, 1.35, 2.43]},
        "world_from_cam": {"position": [2.43, 1.12, 1.35],
                           "quaternion_xyzw": [-0.5, -0.5, 0.5, 0.5]},
        "camera_center": [2.43, 1.12, 1.35],
        "arkit_world_from_camera": [[0.0, 0.0, 1.0, 2.43], [1.0, 0.0, 0.0, 1.12],
                                    [0.0, 1.0, 0.0, 1.35], [0.0, 0.0, 0.0, 1.0]],
        "num_matches": 641, "num_inliers": 603, "confidence": 0.999,
        "confidence_model": "calibrated", "success_threshold": 0.727,
        "position_sigma_m": 0.0021, "rotation_sigma_deg": 0.035, "refined": True,
        "reason": None, "warnings": [],
        "intrinsics": {"fx": 531.2, "fy": 531.2, "cx": 319.5, "cy": 239.5, "source": "estimated",
                       "dist": [-0.05, 0.0, 0.0, 0.0], "focal_sigma_px": 2.1,
                       "mode": "approximate",
                       "given": {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5,
                                 "source": "request", "dist": None}},
        "a_future_field": [1, 2]}


def job_body(state: str = "queued", error: str | None = None, fraction: float = 0.0,
             job_id: str = "0123456789abcdef0123456789abcdef") -> dict[str, Any]:
    return {"id": job_id, "map_id": "office", "preset": "fast", "source": "upload",
            "state": state, "progress": {"stage": None if state == "queued" else "matcher",
                                         "fraction": fraction},
            "error": error, "map_version": "20270101T000000Z-abc123" if state == "succeeded"
            else None, "created_at": "2027-01-01T00:00:00Z",
            "started_at": None if state == "queued" else "2027-01-01T00:00:01Z",
            "finished_at": "2027-01-01T00:01:00Z" if state in ("succeeded", "failed") else None}


MAP = {"id": "demo", "version": "20261216T142108Z-db9189", "preset": "fast",
       "n_keypoints3d": 3000, "created_at": "2026-12-16T14:21:08Z", "default": True,
       "bounds": {"min": [0.0, 0.0, 0.0], "max": [4.0, 3.0, 2.5]},
       "confidence_model": "calibrated", "stats": None}
