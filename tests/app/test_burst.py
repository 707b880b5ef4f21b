"""Admission and refusal (issue 12, defect 5; issue 33): when the limiter is full a POST
/localize is refused from its headers alone, so its 503 never waits for its own upload or
behind the admitted work; otherwise it is admitted once its body has arrived (a stalled upload
holds no place); a request that ends before localizing gives its place back."""

from __future__ import annotations

import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path

import anyio
import httpx
import pytest

from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio

SLOW_S = 3.0  # how long the fake localizer holds its slot


def _fake_result() -> LocalizationResult:
    return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {"matcher": 1.0})


def _slow_localizer(release: threading.Event):
    def slow(m, image, camera, **kw):
        release.wait(SLOW_S)
        return _fake_result()

    return slow


async def _stalled_upload() -> AsyncIterator[bytes]:
    yield b"--b\r\nContent-Disposition: form-data; name=image; filename=q.png\r\n\r\n"
    await anyio.sleep(30)  # the rest of the upload never comes (in the test's time)
    yield b"--b--\r\n"


STALLED_HEADERS = {"content-type": "multipart/form-data; boundary=b"}


async def _wait_until(cond, timeout: float = 10) -> None:
    with anyio.fail_after(timeout):
        while not cond():
            await anyio.sleep(0.01)


async def test_a_refused_request_does_not_wait_for_its_body(models: Path, demo: Demo) -> None:
    """The limiter is full: the 503 goes out after the headers, while the upload is still
    stalled (before the fix the body was read and parsed first: this waited for the body
    deadline and got 408)."""
    release = threading.Event()
    q = demo.queries[0]
    async with serve(models, max_concurrency=1, max_queue=0, retry_after_s=2,
                     body_timeout_s=20) as (app, c):
        st = app.state.scanloc
        st.localize = _slow_localizer(release)
        async with anyio.create_task_group() as tg:
            answers: list[httpx.Response] = []

            async def admitted() -> None:
                answers.append(await c.post("/localize", files=image_file(q.data),
                                            data=q.form()))

            tg.start_soon(admitted)
            await _wait_until(lambda: st.limiter.running == 1)
            t0 = time.perf_counter()
            with anyio.fail_after(5):
                r = await c.post("/localize", content=_stalled_upload(),
                                 headers=STALLED_HEADERS)
            assert time.perf_counter() - t0 < SLOW_S / 2
            err = assert_error(r, 503, "overloaded")
            assert r.headers["retry-after"] == "2"
            assert err["details"] == {"max_concurrency": 1, "max_queue": 0}
            assert not release.is_set()  # answered while the admitted work still runs
            release.set()
        assert [a.status_code for a in answers] == [200]
    assert st.limiter.running == 0
    assert st.limiter.waiting == 0


async def test_burst_503s_come_back_well_before_the_work(models: Path, demo: Demo) -> None:
    """20 simultaneous requests on 1 running + 2 waiting places: 3 are admitted and wait for
    the slow fake, the 17 others get their 503 in well under its duration."""
    release = threading.Event()
    q = demo.queries[0]
    async with serve(models, max_concurrency=1, max_queue=2) as (app, c):
        st = app.state.scanloc
        st.localize = _slow_localizer(release)
        t0 = time.perf_counter()
        refused: list[float] = []
        statuses: list[int] = []

        async def one() -> None:
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            statuses.append(r.status_code)
            if r.status_code == 503:
                refused.append(time.perf_counter() - t0)

        async with anyio.create_task_group() as tg:
            for _ in range(20):
                tg.start_soon(one)
            await _wait_until(lambda: len(refused) == 17, timeout=SLOW_S)
            assert not release.is_set()
            assert max(refused) < SLOW_S / 2
            release.set()
        assert sorted(statuses) == [200] * 3 + [503] * 17


async def test_an_upload_in_progress_holds_no_place(models: Path, demo: Demo) -> None:
    """A request is admitted once its body has arrived (issue 33; from its headers before):
    while its upload stalls it holds no place, so the one place serves another request, and
    the stalled one ends with 408 at the body deadline."""
    q = demo.queries[0]
    async with serve(models, max_concurrency=1, max_queue=0, body_timeout_s=1.0) as (app, c):
        st = app.state.scanloc
        st.localize = lambda m, image, camera, **kw: _fake_result()
        async with anyio.create_task_group() as tg:
            stalled: list[httpx.Response] = []

            async def upload() -> None:
                stalled.append(await c.post("/localize", content=_stalled_upload(),
                                            headers=STALLED_HEADERS))

            tg.start_soon(upload)
            await anyio.sleep(0.2)
            assert (st.limiter.running, st.limiter.waiting) == (0, 0)
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            assert r.status_code == 200, r.text
            assert not stalled
        assert_error(stalled[0], 408, "request_timeout")
        assert (st.limiter.running, st.limiter.waiting) == (0, 0)


@pytest.mark.parametrize(("form", "status"), [
    ({"fx": "-1"}, 422),  # invalid field: refused before localizing
    ({"map_id": "nope"}, 404),
])
async def test_a_request_refused_before_localizing_gives_its_place_back(
        models: Path, demo: Demo, form: dict[str, str], status: int) -> None:
    q = demo.queries[0]
    async with serve(models, max_concurrency=1, max_queue=0) as (app, c):
        st = app.state.scanloc
        st.localize = lambda m, image, camera, **kw: _fake_result()
        for _ in range(3):
            r = await c.post("/localize", files=image_file(q.data), data=q.form(**form))
            assert r.status_code == status, r.text
            assert (st.limiter.running, st.limiter.waiting) == (0, 0)
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text
