"""scanloc_client's map and job calls against a faked server (pytest-httpx): list, get, build
(JSON and archive upload), wait (succeeded, failed, timed out), delete."""

from __future__ import annotations

import io
import json
from pathlib import Path

import httpx
import pytest
import scanloc_client as sc
from pytest_httpx import HTTPXMock

from tests.client.fakes import (
    KEY,
    MAP,
    URL,
    FakeTime,
    error_body,
    form_parts,
    job_body,
    make_client,
)

JOB_ID = "0123456789abcdef0123456789abcdef"
JOB_URL = f"{URL}/jobs/{JOB_ID}"


def test_list_and_get_maps(httpx_mock: HTTPXMock) -> None:
    failed = [{"id": "broken", "reason": "map.json is missing"}]
    httpx_mock.add_response(method="GET", url=f"{URL}/maps", json={
        "default_map": "demo", "maps": [MAP, MAP | {"id": "lab", "default": False,
                                                   "bounds": None}], "failed": failed})
    httpx_mock.add_response(method="GET", url=f"{URL}/maps/lab", json=MAP | {"id": "lab"})
    with make_client(FakeTime()) as c:
        maps = c.list_maps()
        lab = c.get_map("lab")
    assert maps.default_map == "demo"
    assert maps.ids() == ["demo", "lab"]
    assert len(maps) == 2
    demo = next(iter(maps))
    assert demo.default is True
    assert demo.bounds == sc.Bounds((0.0, 0.0, 0.0), (4.0, 3.0, 2.5))
    assert demo.n_keypoints3d == 3000
    assert demo.confidence_model == "calibrated"
    assert maps.maps[1].bounds is None
    assert maps.failed == (sc.FailedMap("broken", "map.json is missing"),)
    assert lab.id == "lab"


def test_map_ids_are_quoted_into_the_path(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=f"{URL}/maps/..%2Fjobs", status_code=400,
                            json=error_body("invalid_input", "malformed map id"))
    with make_client(FakeTime()) as c, pytest.raises(sc.InvalidRequest):
        c.get_map("../jobs")


def test_unknown_map_is_not_found(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=f"{URL}/maps/nope", status_code=404,
                            json=error_body("map_not_found", "no map 'nope'", map_id="nope"))
    with make_client(FakeTime()) as c, pytest.raises(sc.NotFound) as info:
        c.get_map("nope")
    assert (info.value.code, info.value.details) == ("map_not_found", {"map_id": "nope"})


def test_build_from_a_scene_path_sends_json(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="POST", url=f"{URL}/maps", status_code=202,
                            json=job_body(), headers={"Location": f"/jobs/{JOB_ID}"})
    config = {"features3d": {"voxel_size": 0.02}}
    with make_client(FakeTime()) as c:
        job = c.build_map("office", scene_path="office-scan", preset="paper", config=config)
    assert (job.id, job.state, job.map_id, job.done) == (JOB_ID, "queued", "office", False)
    request = httpx_mock.get_request()
    assert request is not None
    assert request.headers["X-API-Key"] == KEY
    assert json.loads(request.content) == {"map_id": "office", "preset": "paper",
                                           "config": config, "scene_path": "office-scan"}


@pytest.mark.parametrize("kind", ["path", "bytes", "file"])
def test_build_from_an_archive_uploads_it(httpx_mock: HTTPXMock, tmp_path: Path,
                                          kind: str) -> None:
    data = b"\x1f\x8b fake tar.gz bytes"
    path = tmp_path / "office.tar.gz"
    path.write_bytes(data)
    archive: Path | bytes | io.BytesIO = (path if kind == "path" else data if kind == "bytes"
                                          else io.BytesIO(data))
    # a 503 first: the upload is sent again, whole
    httpx_mock.add_response(method="POST", url=f"{URL}/maps", status_code=503,
                            json=error_body("not_ready", "starting"), headers={"Retry-After": "0"})
    httpx_mock.add_response(method="POST", url=f"{URL}/maps", status_code=202, json=job_body())
    t = FakeTime()
    with make_client(t) as c:
        c.build_map("office", archive=archive, config={"matcher": {"grid_max_samples": 5000}})
    assert t.sleeps == [0.0]
    for request in httpx_mock.get_requests():
        parts = form_parts(request)
        assert parts["map_id"][2] == b"office"
        assert json.loads(parts["config"][2]) == {"matcher": {"grid_max_samples": 5000}}
        assert "preset" not in parts
        assert parts["archive"][2] == data
        assert parts["archive"][0] == ("office.tar.gz" if kind == "path" else "scene.tar")


def test_build_needs_exactly_one_scene_source(tmp_path: Path) -> None:
    with sc.Client(URL) as c:
        with pytest.raises(ValueError, match="exactly one"):
            c.build_map("office")
        with pytest.raises(ValueError, match="exactly one"):
            c.build_map("office", scene_path="s", archive=b"x")
        with pytest.raises(FileNotFoundError):
            c.build_map("office", archive=tmp_path / "missing.tar")


def test_build_is_not_retried_once_the_request_may_have_arrived(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_exception(httpx.RemoteProtocolError("server disconnected"), method="POST",
                             url=f"{URL}/maps")
    t = FakeTime()
    with make_client(t) as c, pytest.raises(sc.ConnectionFailed, match="not retried"):
        c.build_map("office", scene_path="office-scan")
    assert (len(httpx_mock.get_requests()), t.sleeps) == (1, [])


def test_build_is_retried_when_the_connection_was_refused(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_exception(httpx.ConnectError("refused"), method="POST", url=f"{URL}/maps")
    httpx_mock.add_response(method="POST", url=f"{URL}/maps", status_code=202, json=job_body())
    with make_client(FakeTime()) as c:
        assert c.build_map("office", scene_path="office-scan").state == "queued"


@pytest.mark.parametrize(("status", "code", "cls"), [
    (401, "unauthorized", sc.Unauthorized), (403, "scene_path_disabled", sc.Forbidden),
    (409, "conflict", sc.Conflict), (413, "payload_too_large", sc.PayloadTooLarge)])
def test_build_errors(httpx_mock: HTTPXMock, status: int, code: str,
                      cls: type[sc.ScanlocError]) -> None:
    httpx_mock.add_response(method="POST", url=f"{URL}/maps", status_code=status,
                            json=error_body(code))
    with make_client(FakeTime()) as c, pytest.raises(cls) as info:
        c.build_map("office", scene_path="office-scan")
    assert info.value.code == code


def test_wait_polls_until_the_job_succeeded(httpx_mock: HTTPXMock) -> None:
    for body in (job_body("queued"), job_body("running", fraction=0.3),
                 job_body("running", fraction=0.8), job_body("succeeded", fraction=1.0)):
        httpx_mock.add_response(method="GET", url=JOB_URL, json=body)
    t = FakeTime()
    with make_client(t) as c:
        job = c.wait(sc.Job.from_json(job_body()), timeout=60, poll=2.0)
    assert (job.state, job.succeeded, job.done) == ("succeeded", True, True)
    assert job.map_version == "20270101T000000Z-abc123"
    assert job.progress == sc.JobProgress("matcher", 1.0)
    assert t.sleeps == [2.0, 2.0, 2.0]


def test_wait_reports_progress_with_eta_and_queue_position(httpx_mock: HTTPXMock) -> None:
    """Issue 30 item 3: the client kept neither eta_s nor the queue position, and wait()
    took no callback."""
    queued = job_body("queued") | {"queue_position": 2}
    running = job_body("running", fraction=0.5)
    running["progress"]["eta_s"] = 42.5
    for body in (queued, running, job_body("succeeded", fraction=1.0)):
        httpx_mock.add_response(method="GET", url=JOB_URL, json=body)
    seen: list[tuple[str, int | None, float | None]] = []
    with make_client(FakeTime()) as c:
        c.wait(JOB_ID, poll=1.0, on_progress=lambda j: seen.append(
            (j.state, j.queue_position, j.progress.eta_s)))
    assert seen == [("queued", 2, None), ("running", None, 42.5), ("succeeded", None, None)]


def test_jobs_are_listed_and_cancelled(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=f"{URL}/jobs?limit=100&state=running",
                            json={"jobs": [job_body("running")]})
    cancelled = job_body("cancelled", error="cancelled by a client (DELETE /jobs/{id})")
    httpx_mock.add_response(method="DELETE", url=JOB_URL, json=cancelled)
    httpx_mock.add_response(method="DELETE", url=JOB_URL, status_code=404,
                            json=error_body("job_not_found", "no such job"))
    httpx_mock.add_response(method="GET", url=JOB_URL, json=cancelled)
    with make_client(FakeTime()) as c:
        jobs = c.jobs(state="running")
        assert [j.state for j in jobs] == ["running"]
        job = c.cancel(jobs[0])
        assert (job.state, job.done, job.succeeded) == ("cancelled", True, False)
        with pytest.raises(sc.NotFound):  # the record is removed with the cancel
            c.cancel(JOB_ID)
        with pytest.raises(sc.JobFailed) as failed:
            c.wait(JOB_ID)
        assert failed.value.job.state == "cancelled"


def test_wait_raises_job_failed(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=JOB_URL, json=job_body("running"))
    httpx_mock.add_response(method="GET", url=JOB_URL,
                            json=job_body("failed", error="the scene has no train images"))
    with make_client(FakeTime()) as c, pytest.raises(sc.JobFailed) as info:
        c.wait(JOB_ID, poll=0.5)
    e = info.value
    assert (e.status, e.code, e.message) == (None, "job_failed", "the scene has no train images")
    assert e.job.state == "failed"
    assert e.details == {"job_id": JOB_ID, "map_id": "office"}


def test_wait_times_out(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=JOB_URL, json=job_body("running"),
                            is_reusable=True)
    t = FakeTime()
    with make_client(t) as c, pytest.raises(sc.WaitTimeout) as info:
        c.wait(JOB_ID, timeout=5.0, poll=2.0)
    assert isinstance(info.value, sc.Timeout)
    assert info.value.job.state == "running"
    assert t.sleeps == [2.0, 2.0, 1.0]  # never past the deadline
    assert len(httpx_mock.get_requests()) == 4


def test_unknown_job_is_not_found(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=JOB_URL, status_code=404,
                            json=error_body("job_not_found", "no such job"))
    with make_client(FakeTime()) as c, pytest.raises(sc.NotFound) as info:
        c.job(JOB_ID)
    assert info.value.code == "job_not_found"


def test_delete_map(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="DELETE", url=f"{URL}/maps/lab", status_code=204)
    httpx_mock.add_response(method="DELETE", url=f"{URL}/maps/demo", status_code=409,
                            json=error_body("default_map", "pass force=true"))
    httpx_mock.add_response(method="DELETE", url=f"{URL}/maps/demo?force=true", status_code=204)
    with make_client(FakeTime()) as c:
        c.delete_map("lab")
        with pytest.raises(sc.Conflict) as info:
            c.delete_map("demo")
        assert info.value.code == "default_map"
        c.delete_map("demo", force=True)


def test_a_path_prefix_in_the_url_is_kept(httpx_mock: HTTPXMock) -> None:
    httpx_mock.add_response(method="GET", url=f"{URL}/scanloc/maps",
                            json={"default_map": "demo", "maps": [], "failed": None})
    with sc.Client(f"{URL}/scanloc") as c:
        maps = c.list_maps()
    assert (maps.maps, maps.failed) == ((), None)
    request = httpx_mock.get_request()
    assert request is not None
    assert "X-API-Key" not in request.headers
