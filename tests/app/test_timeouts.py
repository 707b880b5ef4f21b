"""Server-side deadlines: a localization past SCANLOC_REQUEST_TIMEOUT_S gets 504 (its slot
stays taken until the work really ends), a /localize body that stalls past
SCANLOC_BODY_TIMEOUT_S gets 408."""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator
from pathlib import Path

import anyio
import pytest

from app.settings import Settings
from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio


def _fake_result() -> LocalizationResult:
    return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {"matcher": 1.0})


async def test_slow_localization_is_504_and_keeps_its_slot_until_it_ends(
        models: Path, demo: Demo) -> None:
    release = threading.Event()
    ended = threading.Event()

    def slow(m, image, camera, **kw):
        try:
            release.wait(20)
            return _fake_result()
        finally:
            ended.set()

    q = demo.queries[0]
    async with serve(models, request_timeout_s=0.3, max_concurrency=1, max_queue=0) as (app, c):
        st = app.state.scanloc
        st.localize = slow
        with anyio.fail_after(10):  # answered at the deadline, not when the work ends
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
        err = assert_error(r, 504, "timeout")
        assert err["details"] == {"timeout_s": 0.3}
        assert not ended.is_set()
        # the abandoned work still runs: it keeps the only slot, so the next one is refused
        assert st.limiter.running == 1
        assert st.limiter.waiting == 0
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert_error(r, 503, "overloaded")
        release.set()
        with anyio.fail_after(10):  # the slot comes back when the work really ends
            while st.limiter.running or st.limiter.waiting:
                await anyio.sleep(0.01)
        assert ended.is_set()
        st.localize = lambda m, image, camera, **kw: _fake_result()
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text
        assert st.limiter.running == 0
        assert st.limiter.waiting == 0


async def test_the_deadline_includes_the_queue_wait(models: Path, demo: Demo) -> None:
    release = threading.Event()
    calls = []

    def slow(m, image, camera, **kw):
        calls.append(1)
        release.wait(20)
        return _fake_result()

    q = demo.queries[0]
    async with serve(models, request_timeout_s=0.3, max_concurrency=1, max_queue=1) as (app, c):
        st = app.state.scanloc
        st.localize = slow
        async with anyio.create_task_group() as tg:
            answers = []

            async def one() -> None:
                answers.append(await c.post("/localize", files=image_file(q.data),
                                            data=q.form()))

            tg.start_soon(one)
            tg.start_soon(one)
        # one ran past its deadline, the other timed out waiting for the slot
        assert [a.status_code for a in answers] == [504, 504]
        assert calls == [1]
        assert st.limiter.running == 1
        assert st.limiter.waiting == 0
        release.set()
        with anyio.fail_after(10):
            while st.limiter.running or st.limiter.waiting:
                await anyio.sleep(0.01)
        assert calls == [1]  # the queued one never ran after its client got 504


async def test_fast_localization_is_not_cut(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models, request_timeout_s=30) as (app, c):
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text
        assert app.state.scanloc.limiter.running == 0


async def test_stalled_body_is_408(models: Path, demo: Demo) -> None:
    async def stalled() -> AsyncIterator[bytes]:
        yield b"--b\r\nContent-Disposition: form-data; name=image; filename=q\r\n\r\n"
        await anyio.sleep(30)  # the client stops sending
        yield b"--b--\r\n"

    async with serve(models, body_timeout_s=0.3) as (_, c):
        with anyio.fail_after(10):
            r = await c.post("/localize", content=stalled(),
                             headers={"content-type": "multipart/form-data; boundary=b"})
        err = assert_error(r, 408, "request_timeout")
        assert "0.3 s" in err["message"]
        assert r.headers["connection"] == "close"
        # a body that arrives in time is untouched by the deadline
        q = demo.queries[0]
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text


def test_timeout_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    s = Settings()
    assert (s.request_timeout_s, s.body_timeout_s, s.keep_alive_timeout_s) == (30.0, 30.0, 5)
    monkeypatch.setenv("SCANLOC_REQUEST_TIMEOUT_S", "2.5")
    monkeypatch.setenv("SCANLOC_BODY_TIMEOUT_S", "4")
    monkeypatch.setenv("SCANLOC_KEEP_ALIVE_TIMEOUT_S", "7")
    s = Settings()
    assert (s.request_timeout_s, s.body_timeout_s, s.keep_alive_timeout_s) == (2.5, 4.0, 7)
    for bad in ("0", "-1", "nan"):
        monkeypatch.setenv("SCANLOC_REQUEST_TIMEOUT_S", bad)
        with pytest.raises(ValueError, match="request_timeout_s"):
            Settings()
