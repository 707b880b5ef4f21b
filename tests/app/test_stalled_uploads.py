"""Stalled uploads, slow headers and half-open connections (issue 33, item 1).

In process (httpx's ASGI transport): a POST /localize takes its limiter place only once its
body has arrived (app/bodyguard.py), a body below the minimum rate gets 408 after the grace,
at most ``max_buffered_uploads`` bodies arrive at once, and POST /maps has the same minimum
rate. Against the real launcher (``python -m app.server`` on a loopback port, app/server.py):
4 and 40 stalled uploads (a full header block with a real upload's Content-Length, 100 body
bytes, then nothing) do not stop normal /localize requests, headers trickled past
``header_timeout_s`` are cut off, and hundreds of half-open sockets are capped at
``max_pending_connections`` while /healthz and /localize answer.
"""

from __future__ import annotations

import os
import select
import shutil
import socket
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import anyio
import httpx
import pytest

from app import devserver
from app.server import GuardedH11Protocol, build_config, guarded_protocol, parse_args
from app.settings import Settings
from core.query.localize import LocalizationResult
from tests.app.conftest import ADMIN, Demo, Query, assert_error, image_file, serve

MULTIPART = {"content-type": "multipart/form-data; boundary=b"}
PART_HEAD = b"--b\r\nContent-Disposition: form-data; name=image; filename=q.png\r\n\r\n"


def _fake_result() -> LocalizationResult:
    return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {"matcher": 1.0})


async def _stalls(gate: anyio.Event | None = None) -> AsyncIterator[bytes]:
    """A multipart upload that stops after its first bytes (until ``gate`` is set, if any;
    else for longer than any test)."""
    yield PART_HEAD
    if gate is None:
        await anyio.sleep(60)
    else:
        await gate.wait()
    yield b"\x00" * 10 + b"\r\n--b--\r\n"


# --- in process -----------------------------------------------------------------------------
@pytest.mark.anyio
async def test_a_request_is_admitted_only_after_its_body(models: Path, demo: Demo) -> None:
    async with serve(models, max_concurrency=1, max_queue=0) as (app, c):
        st = app.state.scanloc
        st.localize = lambda m, image, camera, **kw: _fake_result()
        gate = anyio.Event()
        answers: list[httpx.Response] = []
        async with anyio.create_task_group() as tg:
            async def upload() -> None:
                answers.append(await c.post("/localize", content=_stalls(gate),
                                            headers=MULTIPART))

            tg.start_soon(upload)
            await anyio.sleep(0.2)
            assert st.limiter.idle  # the upload is not complete: no place taken
            gate.set()
        # admitted once complete, then parsed (ten zero bytes are no image: 415), place back
        assert_error(answers[0], 415, "unsupported_media_type")
        assert st.limiter.idle
        assert st.limiter.finished == 1


@pytest.mark.anyio
async def test_an_upload_below_the_minimum_rate_is_408(models: Path, demo: Demo) -> None:
    async with serve(models, body_min_rate_bytes_s=1000, body_grace_s=0.3,
                     body_timeout_s=30) as (_, c):
        with anyio.fail_after(10):
            r = await c.post("/localize", content=_stalls(), headers=MULTIPART)
        err = assert_error(r, 408, "request_timeout")
        assert "too slow" in err["message"]
        assert err["details"] == {"received_bytes": len(PART_HEAD), "min_rate_bytes_s": 1000}
        assert r.headers["connection"] == "close"
        q = demo.queries[0]  # a body at a normal rate is untouched
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text


@pytest.mark.anyio
async def test_at_most_max_buffered_uploads_arrive_at_once(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models, max_buffered_uploads=2, retry_after_s=4,
                     body_timeout_s=1.0) as (_, c):
        stalled: list[httpx.Response] = []
        async with anyio.create_task_group() as tg:
            async def upload() -> None:
                stalled.append(await c.post("/localize", content=_stalls(),
                                            headers=MULTIPART))

            tg.start_soon(upload)
            tg.start_soon(upload)
            await anyio.sleep(0.2)
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            err = assert_error(r, 503, "overloaded")
            assert err["details"] == {"max_buffered_uploads": 2}
            assert r.headers["retry-after"] == "4"
            assert r.headers["connection"] == "close"
            assert not stalled
        assert [s.status_code for s in stalled] == [408, 408]
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text
        metrics = (await c.get("/metrics")).text  # answered before routing, still labelled
        assert 'route="/localize",status="503"} 1.0' in metrics


@pytest.mark.anyio
async def test_a_maps_upload_has_the_minimum_rate_and_its_deadline(models: Path) -> None:
    async def stalled_archive() -> AsyncIterator[bytes]:
        yield (b"--b\r\nContent-Disposition: form-data; name=archive; filename=s.tgz\r\n"
               b"Content-Type: application/gzip\r\n\r\n")
        await anyio.sleep(60)
        yield b"--b--\r\n"

    for kw, words in (({"body_grace_s": 0.3}, "too slow"),
                      ({"maps_body_timeout_s": 0.3, "body_min_rate_bytes_s": 0}, "within 0.3 s")):
        async with serve(models, **kw) as (_, c):
            with anyio.fail_after(10):
                r = await c.post("/maps", content=stalled_archive(),
                                 headers=ADMIN | MULTIPART)
            err = assert_error(r, 408, "request_timeout")
            assert words in err["message"]
            assert r.headers["connection"] == "close"
    assert not (models / "x").exists()


def test_guard_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    s = Settings()
    assert (s.body_min_rate_bytes_s, s.body_grace_s, s.max_buffered_uploads,
            s.maps_body_timeout_s, s.header_timeout_s, s.max_pending_connections) == \
        (1024.0, 5.0, 64, 3600.0, 10.0, 512)
    for name, value in (("BODY_MIN_RATE_BYTES_S", "10"), ("BODY_GRACE_S", "1"),
                        ("MAX_BUFFERED_UPLOADS", "3"), ("HEADER_TIMEOUT_S", "2.5"),
                        ("MAX_PENDING_CONNECTIONS", "7"), ("KEEP_ALIVE_TIMEOUT_S", "9")):
        monkeypatch.setenv(f"SCANLOC_{name}", value)
    s = Settings()
    config = build_config(s, "127.0.0.1", 0)  # what the launcher gives uvicorn
    assert config.timeout_keep_alive == 9
    proto = config.http
    assert isinstance(proto, type)
    assert issubclass(proto, GuardedH11Protocol)
    assert (proto.header_timeout_s, proto.max_pending) == (2.5, 7)
    assert build_config(s, timeout_keep_alive=3).timeout_keep_alive == 3
    assert guarded_protocol(1, 2).fresh is not guarded_protocol(1, 2).fresh
    a = parse_args(["--host", "0.0.0.0", "--port", "9", "--log-level", "debug"])
    assert (a.host, a.port, a.log_level, a.no_access_log) == ("0.0.0.0", 9, "debug", False)
    for bad in (("HEADER_TIMEOUT_S", "0"), ("MAX_PENDING_CONNECTIONS", "0"),
                ("BODY_MIN_RATE_BYTES_S", "-1"), ("MAX_BUFFERED_UPLOADS", "0")):
        monkeypatch.setenv(f"SCANLOC_{bad[0]}", bad[1])
        with pytest.raises(ValueError, match=bad[0].lower()):
            Settings()
        monkeypatch.delenv(f"SCANLOC_{bad[0]}")


# --- the real launcher ----------------------------------------------------------------------
def _launch(tmp: Path, demo: Demo, **env: str) -> Iterator[str]:
    models = tmp / "models"
    shutil.copytree(demo.map_dir, models / "demo")
    full = os.environ | {"SCANLOC_MODELS_DIR": str(models), "SCANLOC_DEFAULT_MAP": "demo",
                        "SCANLOC_LOG_LEVEL": "warning"} | {f"SCANLOC_{k.upper()}": v
                                                           for k, v in env.items()}
    with devserver.serve(full, tmp / "server.log") as srv:
        yield srv.url


@pytest.fixture(scope="module")
def crowded(tmp_path_factory: pytest.TempPathFactory, demo: Demo) -> Iterator[str]:
    """Stalled uploads last (grace 60 s), headers may take 60 s, at most 50 wait for them,
    idle keep-alive connections last 30 s."""
    yield from _launch(tmp_path_factory.mktemp("crowded"), demo, body_grace_s="60",
                       header_timeout_s="60", max_pending_connections="50",
                       keep_alive_timeout_s="30")


@pytest.fixture(scope="module")
def impatient(tmp_path_factory: pytest.TempPathFactory, demo: Demo) -> Iterator[str]:
    """Headers must be complete within 1 s; idle keep-alive connections last 30 s."""
    yield from _launch(tmp_path_factory.mktemp("impatient"), demo, header_timeout_s="1",
                       keep_alive_timeout_s="30")


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def _closed(s: socket.socket, wait: float = 0.0) -> bool:
    """The server closed ``s`` (within ``wait`` seconds); bytes it sent (read and dropped
    here) count as open."""
    if not select.select([s], [], [], wait)[0]:
        return False
    try:
        return s.recv(65536) == b""
    except (ConnectionResetError, BrokenPipeError):
        return True


def _stalled_upload(url: str, content_length: int) -> socket.socket:
    """A full POST /localize header block, 100 body bytes, then nothing."""
    s = _connect(url)
    head = (f"POST /localize HTTP/1.1\r\nHost: test\r\nContent-Type: multipart/form-data; "
            f"boundary=b\r\nContent-Length: {content_length}\r\n\r\n").encode()
    s.sendall(head + PART_HEAD.ljust(100, b"\x00"))
    return s


def _healthz(s: socket.socket) -> bytes:
    """GET /healthz on ``s`` (keep-alive): its whole response."""
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n")
    buf = b""
    while b"\r\n\r\n" not in buf or len(buf.partition(b"\r\n\r\n")[2]) < int(
            buf.lower().partition(b"content-length: ")[2].split(b"\r\n")[0] or 0):
        chunk = s.recv(65536)
        assert chunk, "closed before the response was complete"
        buf += chunk
    return buf


def _localize(c: httpx.Client, url: str, q: Query) -> tuple[int, float]:
    t0 = time.perf_counter()
    r = c.post(f"{url}/localize", files=image_file(q.data), data=q.form())
    return r.status_code, time.perf_counter() - t0


@pytest.mark.parametrize("n_stalled", [4, 40])
def test_stalled_uploads_do_not_shut_out_localize(crowded: str, demo: Demo,
                                                  n_stalled: int) -> None:
    """Before the fix the 4 stalled uploads took the 4 places (2 running + 2 waiting) from
    their headers and every normal request got 503 for the body deadline."""
    q = demo.queries[0]
    real = len(httpx.Request("POST", crowded, files=image_file(q.data), data=q.form()).read())
    stalled = [_stalled_upload(crowded, max(real, 2_000_000)) for _ in range(n_stalled)]
    try:
        time.sleep(0.5)  # the server has every stalled request's headers
        with httpx.Client(timeout=60) as c:
            answers = [_localize(c, crowded, q) for _ in range(5)]
        print(f"{n_stalled} stalled uploads open: statuses {[a[0] for a in answers]}, "
              f"latencies {[round(a[1], 3) for a in answers]} s")
        assert [a[0] for a in answers] == [200] * 5
        assert max(a[1] for a in answers) < 30
        assert not any(_closed(s) for s in stalled)  # still stalled and open meanwhile
    finally:
        for s in stalled:
            s.close()


def test_headers_trickled_past_the_header_timeout_are_cut_off(impatient: str) -> None:
    def trickle(s: socket.socket) -> float:
        """Seconds until the server closes ``s`` while a header line trickles in."""
        t0 = time.monotonic()
        for _ in range(100):  # a byte every 0.1 s: never a complete header block
            if _closed(s, 0.1):
                return time.monotonic() - t0
            s.sendall(b"x")
        return float("inf")

    with _connect(impatient) as s:  # a new connection
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\nX-Slow: ")
        assert trickle(s) < 8
    with _connect(impatient) as s:  # the next request of a keep-alive connection
        assert _healthz(s).startswith(b"HTTP/1.1 200")
        time.sleep(1.5)  # idle past the header timeout: kept (keep-alive is 30 s here)
        assert not _closed(s)
        s.sendall(b"GET /healthz HTTP/1.1\r\nX-Slow: ")
        assert trickle(s) < 8
    with httpx.Client(timeout=30) as c:  # a normal request is not affected
        assert c.get(f"{impatient}/healthz").status_code == 200


def test_half_open_connections_are_capped(crowded: str, demo: Demo) -> None:
    """300 sockets that never complete their headers (a third of them send nothing): the
    oldest beyond 50 are closed, an idle keep-alive connection that has served a request
    before them is kept, and the service answers; before the fix all were held."""
    sockets = []
    with _connect(crowded) as keep_alive:
        assert _healthz(keep_alive).startswith(b"HTTP/1.1 200")
        try:
            for i in range(300):
                s = _connect(crowded)
                if i % 3:
                    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: te")
                sockets.append(s)
            q = demo.queries[0]
            with httpx.Client(timeout=30) as c:
                assert c.get(f"{crowded}/healthz").status_code == 200
                status, seconds = _localize(c, crowded, q)
                assert status == 200
                assert seconds < 30
            time.sleep(0.5)
            n_closed = sum(_closed(s) for s in sockets)
            print(f"300 half-open sockets: {n_closed} closed by the server")
            assert n_closed >= 300 - 50
            assert not any(_closed(s) for s in sockets[-40:])  # the newest are kept
            assert _healthz(keep_alive).startswith(b"HTTP/1.1 200")  # and the served one
        finally:
            for s in sockets:
                s.close()
