"""scanloc_client against a faked server (pytest-httpx): POST /localize's request and answer,
the error classes built from the API's error body, and the retries."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TypedDict

import cv2
import httpx
import numpy as np
import pytest
import scanloc_client as sc
from pytest_httpx import HTTPXMock

from tests.client.fakes import (
    KEY,
    URL,
    FakeTime,
    error_body,
    form_parts,
    localize_body,
    make_client,
)

LOCALIZE = f"{URL}/localize"


class Intrinsics(TypedDict):
    fx: float
    fy: float
    cx: float
    cy: float


INTRINSICS = Intrinsics(fx=525.0, fy=526.0, cx=319.5, cy=239.5)


def png(h: int = 8, w: int = 12) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((h, w, 3), 128, np.uint8))
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return bytes(buf.tobytes())


def test_localize_parses_every_field_and_sends_the_form(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, json=localize_body(),
                            headers={"X-Request-ID": "r1"})
    prior = {"position": [2.4, 1.1, 1.3], "radius_m": 1.0}
    with make_client(FakeTime()) as c:
        loc = c.localize(png(), **INTRINSICS, map_id="demo", prior=prior, width=12, height=8,
                         min_confidence=0.8)
    assert loc.success is True
    assert loc.map_id == "demo"
    assert loc.map_version == "20261216T142108Z-db9189"
    assert loc.cam_from_world is not None
    assert loc.world_from_cam is not None
    assert loc.cam_from_world.quaternion_wxyz == (0.5, 0.5, 0.5, -0.5)
    assert loc.cam_from_world.rotation[1] == (0.0, 0.0, -1.0)
    assert loc.cam_from_world.translation == (-1.12, 1.35, 2.43)
    assert loc.world_from_cam.position == (2.43, 1.12, 1.35)
    assert loc.world_from_cam.quaternion_xyzw == (-0.5, -0.5, 0.5, 0.5)
    assert loc.camera_center == (2.43, 1.12, 1.35)
    assert loc.arkit_world_from_camera is not None
    assert loc.arkit_world_from_camera[3] == (0.0, 0.0, 0.0, 1.0)
    assert (loc.num_keypoints, loc.num_scored_pairs, loc.num_matches, loc.num_inliers) == (
        2000, 6004, 641, 603)
    assert loc.confidence == 0.999
    assert loc.confidence_model == "calibrated"
    assert loc.success_threshold == 0.727
    assert loc.position_sigma_m == 0.0021
    assert loc.rotation_sigma_deg == 0.035
    assert loc.refined is True
    assert loc.reason is None
    assert loc.timings_ms.total == 246.0
    assert loc.timings_ms.matcher == 61.3
    assert loc.raw["a_future_field"] == [1, 2]  # fields the client does not know yet
    # issue 30 item 5: the intrinsics used (and the warnings) were only in .raw
    assert loc.intrinsics is not None
    assert (loc.intrinsics.fx, loc.intrinsics.source, loc.intrinsics.mode) == (
        531.2, "estimated", "approximate")
    assert loc.intrinsics.dist == (-0.05, 0.0, 0.0, 0.0)
    assert loc.intrinsics.focal_sigma_px == 2.1
    assert loc.intrinsics.given == sc.UsedIntrinsics(525.0, 525.0, 319.5, 239.5, "request")
    assert loc.warnings == ()
    with pytest.raises(AttributeError):
        loc.success = False  # type: ignore[misc]  # frozen

    request = httpx_mock.get_request()
    assert request is not None
    assert request.headers["X-API-Key"] == KEY
    assert request.headers["user-agent"].startswith("scanloc-client/")
    parts = form_parts(request)
    assert {k: float(parts[k][2]) for k in INTRINSICS} == INTRINSICS
    assert parts["map_id"][2] == b"demo"
    assert json.loads(parts["prior"][2]) == prior
    assert (parts["width"][2], parts["height"][2]) == (b"12", b"8")
    assert float(parts["min_confidence"][2]) == 0.8
    name, ctype, data = parts["image"]
    assert (name, ctype, data) == ("query.png", "image/png", png())


def test_image_from_a_path_bytes_or_an_array(httpx_mock: HTTPXMock, tmp_path: Path) -> None:
    arr = np.random.default_rng(0).integers(0, 255, (6, 9, 3), dtype=np.uint8)
    jpeg = cv2.imencode(".jpg", arr)[1].tobytes()
    path = tmp_path / "photo.jpg"
    path.write_bytes(jpeg)
    for _ in range(4):
        httpx_mock.add_response(method="POST", url=LOCALIZE, json=localize_body())
    with make_client(FakeTime()) as c:
        for image in (path, str(path), jpeg, arr):
            assert c.localize(image, **INTRINSICS).success

    sent = [form_parts(r)["image"] for r in httpx_mock.get_requests()]
    assert sent[0] == ("photo.jpg", "image/jpeg", jpeg)
    assert sent[1] == ("photo.jpg", "image/jpeg", jpeg)
    assert sent[2] == ("query.jpg", "image/jpeg", jpeg)
    name, ctype, data = sent[3]
    assert (name, ctype) == ("query.png", "image/png")
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, arr)  # lossless, BGR kept as given
    for part in ("map_id", "prior", "width", "height", "min_confidence"):
        assert part not in form_parts(httpx_mock.get_requests()[0])


def test_array_images_are_checked_and_need_opencv(monkeypatch: pytest.MonkeyPatch) -> None:
    with sc.Client(URL) as c:
        with pytest.raises(ValueError, match="uint8"):
            c.localize(np.zeros((4, 4), np.float32), **INTRINSICS)
        with pytest.raises(ValueError, match="shape"):
            c.localize(np.zeros((4, 4, 2), np.uint8), **INTRINSICS)
        with pytest.raises(TypeError, match="path, JPEG/PNG bytes or an array"):
            c.localize(42, **INTRINSICS)  # type: ignore[arg-type]
        monkeypatch.setitem(sys.modules, "cv2", None)  # as if OpenCV were not installed
        with pytest.raises(ImportError, match=r"scanloc-client\[arrays\]"):
            c.localize(np.zeros((4, 4), np.uint8), **INTRINSICS)


def test_success_false_is_an_answer_not_an_error(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, json=localize_body(success=False))
    with make_client(FakeTime()) as c:
        loc = c.localize(png(), **INTRINSICS)
    assert loc.success is False
    assert loc.cam_from_world is None
    assert loc.world_from_cam is None
    assert loc.camera_center is None
    assert loc.arkit_world_from_camera is None
    assert loc.position_sigma_m is None
    assert loc.reason is not None
    assert "below the success threshold" in loc.reason
    assert (loc.confidence, loc.num_inliers) == (0.02, 5)


@pytest.mark.parametrize(("status", "code", "cls"), [
    (400, "invalid_image", sc.InvalidRequest),
    (415, "unsupported_media_type", sc.InvalidRequest),
    (422, "validation_error", sc.InvalidRequest),
    (401, "unauthorized", sc.Unauthorized),
    (403, "forbidden", sc.Forbidden),
    (404, "map_not_found", sc.NotFound),
    (409, "conflict", sc.Conflict),
    (413, "payload_too_large", sc.PayloadTooLarge),
    (408, "request_timeout", sc.Timeout),
    (504, "timeout", sc.Timeout),
    (500, "internal", sc.ServerError),
    (502, "bad_gateway", sc.ServerError),
])
def test_error_classes_from_the_error_body(httpx_mock: HTTPXMock, status: int, code: str,
                                           cls: type[sc.ScanlocError]) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=status,
                            json=error_body(code, "fx: must be > 0", field="fx"),
                            headers={"X-Request-ID": "req-7"})
    t = FakeTime()
    with make_client(t) as c, pytest.raises(cls) as info:
        c.localize(png(), **INTRINSICS)
    e = info.value
    assert type(e) is cls
    assert isinstance(e, sc.ScanlocError)
    assert (e.status, e.code, e.message, e.details) == (status, code, "fx: must be > 0",
                                                        {"field": "fx"})
    assert e.request_id == "req-7"
    assert f"HTTP {status} {code}" in str(e)
    assert t.sleeps == []  # only 503s and connection failures are retried


def test_503_is_retried_after_retry_after_then_succeeds(httpx_mock: HTTPXMock) -> None:
    overloaded = error_body("overloaded", "too many localizations in progress")
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=503, json=overloaded,
                            headers={"Retry-After": "2"})
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=503, json=overloaded,
                            headers={"Retry-After": "600"})  # capped at max_retry_after
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=503, json=overloaded)
    httpx_mock.add_response(method="POST", url=LOCALIZE, json=localize_body())
    t = FakeTime()
    with make_client(t, retries=3, backoff=0.25, max_retry_after=10.0) as c:
        assert c.localize(png(), **INTRINSICS).success
    # Retry-After honoured, then capped, then (none sent) the backoff of the third retry
    assert t.sleeps == [2.0, 10.0, 1.0]
    requests = httpx_mock.get_requests()
    assert len(requests) == 4
    assert all(form_parts(r) == form_parts(requests[0]) for r in requests)  # the same upload


def test_503_after_the_retries_is_overloaded(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=503, is_reusable=True,
                            json=error_body("overloaded", "busy"), headers={"Retry-After": "1"})
    t = FakeTime()
    with make_client(t, retries=2) as c, pytest.raises(sc.Overloaded) as info:
        c.localize(png(), **INTRINSICS)
    assert (info.value.status, info.value.code, info.value.retry_after) == (503, "overloaded", 1)
    assert t.sleeps == [1.0, 1.0]
    assert len(httpx_mock.get_requests()) == 3


def test_retries_zero_raises_the_first_503(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=503,
                            json=error_body("not_ready", "default map is not loaded"))
    t = FakeTime()
    with make_client(t, retries=0) as c, pytest.raises(sc.Overloaded) as info:
        c.localize(png(), **INTRINSICS)
    assert (info.value.code, info.value.retry_after, t.sleeps) == ("not_ready", None, [])


@pytest.mark.parametrize(("content", "headers", "message"), [
    (b"<html><body>Internal Server Error</body></html>", {"Content-Type": "text/html"},
     "<html><body>Internal Server Error</body></html>"),
    (b"", {}, "Internal Server Error"),
    (b'{"detail": "not the API\'s shape"}', {"Content-Type": "application/json"},
     '{"detail": "not the API\'s shape"}'),
    (b"\xff\xfe\x00 not utf-8", {}, None),
])
def test_a_non_json_500_is_a_server_error(httpx_mock: HTTPXMock, content: bytes,
                                          headers: dict[str, str], message: str | None) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, status_code=500, content=content,
                            headers=headers)
    with make_client(FakeTime()) as c, pytest.raises(sc.ServerError) as info:
        c.localize(png(), **INTRINSICS)
    assert (info.value.status, info.value.code) == (500, "http_500")
    assert info.value.details == {}
    if message is not None:
        assert info.value.message == message


def test_a_200_that_is_not_the_api_is_an_invalid_response(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="POST", url=LOCALIZE, html="<html>a login page</html>")
    httpx_mock.add_response(method="POST", url=LOCALIZE, json={"status": "ok"})
    with make_client(FakeTime()) as c:
        with pytest.raises(sc.InvalidResponse, match="not JSON"):
            c.localize(png(), **INTRINSICS)
        with pytest.raises(sc.InvalidResponse, match="not a localization"):
            c.localize(png(), **INTRINSICS)


def test_connection_failures_are_retried_by_localize(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_exception(httpx.ConnectError("refused"), method="POST", url=LOCALIZE)
    httpx_mock.add_exception(httpx.ReadError("connection reset"), method="POST", url=LOCALIZE)
    httpx_mock.add_response(method="POST", url=LOCALIZE, json=localize_body())
    t = FakeTime()
    with make_client(t, backoff=0.5) as c:
        assert c.localize(png(), **INTRINSICS).success
    assert t.sleeps == [0.5, 1.0]


def test_connection_failures_after_the_retries(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_exception(httpx.ConnectError("refused"), is_reusable=True)
    t = FakeTime()
    with make_client(t, retries=2) as c, pytest.raises(sc.ConnectionFailed) as info:
        c.localize(png(), **INTRINSICS)
    assert (info.value.status, info.value.code) == (None, "connection_error")
    assert isinstance(info.value.__cause__, httpx.ConnectError)
    assert len(httpx_mock.get_requests()) == 3


def test_the_clients_own_timeout_is_raised_not_retried(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_exception(httpx.ReadTimeout("timed out"), method="POST", url=LOCALIZE)
    t = FakeTime()
    with make_client(t, timeout=0.5) as c, pytest.raises(sc.Timeout) as info:
        c.localize(png(), **INTRINSICS)
    assert (info.value.status, info.value.code, t.sleeps) == (None, "client_timeout", [])


def test_client_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="retries"):
        sc.Client(URL, retries=-1)
    with pytest.raises(ValueError, match="backoff"):
        sc.Client(URL, backoff=-1.0)


def test_intrinsics_may_be_left_to_exif_and_distortion_is_sent(httpx_mock) -> None:
    """fx..cy omitted are not sent (the server reads the JPEG's EXIF); dist as k1,k2,p1,p2."""
    from tests.client.fakes import URL, FakeTime, form_parts, localize_body, make_client

    httpx_mock.add_response(method="POST", url=f"{URL}/localize", json=localize_body())
    with make_client(FakeTime()) as c:
        c.localize(b"\xff\xd8\xff\xd9", dist=(-0.2, 0.05, 0.0, 0.0))
    parts = form_parts(httpx_mock.get_requests()[0])
    assert parts["dist"][2] == b"-0.2,0.05,0.0,0.0"
    assert not {"fx", "fy", "cx", "cy"} & set(parts)


def test_several_maps_are_sent_as_repeated_fields_and_attempts_parsed(
        httpx_mock: HTTPXMock) -> None:
    attempts = [{"map_id": "floor1", "success": False, "confidence": 0.04, "num_inliers": 9,
                 "reason": "confidence 0.040 is below the success threshold 0.600"},
                {"map_id": "demo", "success": True, "confidence": 0.999, "num_inliers": 603,
                 "reason": None}]
    httpx_mock.add_response(method="POST", url=LOCALIZE,
                            json=localize_body() | {"attempts": attempts})
    with make_client(FakeTime()) as c:
        loc = c.localize(png(), **INTRINSICS, map_id=["floor1", "demo"])
    request = httpx_mock.get_request()
    assert request is not None
    body = request.content  # one map_id part per map, in order
    assert body.count(b'name="map_id"') == 2
    assert body.index(b"\r\n\r\nfloor1\r\n") < body.index(b"\r\n\r\ndemo\r\n")
    assert loc.map_id == "demo"
    assert [a.map_id for a in loc.attempts] == ["floor1", "demo"]
    assert loc.attempts[0] == sc.MapAttempt(
        "floor1", False, 0.04, 9, "confidence 0.040 is below the success threshold 0.600")
    assert loc.attempts[1].success is True


def test_render_asks_for_the_picture_and_decodes_it(httpx_mock: HTTPXMock) -> None:
    import base64

    httpx_mock.add_response(method="POST", url=f"{LOCALIZE}?render=true",
                            json=localize_body() | {"render_png": base64.b64encode(
                                png()).decode()})
    with make_client(FakeTime()) as c:
        loc = c.localize(png(), **INTRINSICS, render=True)
    assert loc.render_png == png()
    httpx_mock.add_response(method="POST", url=LOCALIZE,
                            json=localize_body() | {"render_png": "not base64!"})
    with make_client(FakeTime()) as c, pytest.raises(sc.InvalidResponse):
        c.localize(png(), **INTRINSICS)
