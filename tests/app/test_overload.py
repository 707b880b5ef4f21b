"""Bounded concurrency: max_concurrency running + max_queue waiting, then 503 + Retry-After."""

from __future__ import annotations

import threading
from pathlib import Path

import anyio
import httpx
import pytest

from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio


async def test_503_when_running_and_queue_are_full(models: Path, demo: Demo) -> None:
    release = threading.Event()
    running = []

    def slow(m, image, camera, **kw):
        running.append(1)
        release.wait(20)
        return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {"matcher": 1.0})

    q = demo.queries[0]
    async with serve(models, max_concurrency=1, max_queue=2, retry_after_s=3) as (app, c):
        st = app.state.scanloc
        st.localize = slow
        answers: list[httpx.Response] = []

        async def one() -> None:
            answers.append(await c.post("/localize", files=image_file(q.data), data=q.form()))

        async with anyio.create_task_group() as tg:
            for _ in range(3):  # 1 running + 2 waiting
                tg.start_soon(one)
            with anyio.fail_after(20):
                while not (st.limiter.running == 1 and st.limiter.waiting == 2):
                    await anyio.sleep(0.01)
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            err = assert_error(r, 503, "overloaded")
            assert r.headers["retry-after"] == "3"
            assert err["details"] == {"max_concurrency": 1, "max_queue": 2}
            metrics = (await c.get("/metrics")).text  # not queued behind localizations
            assert "scanloc_localize_in_flight 3.0" in metrics
            release.set()
        assert [a.status_code for a in answers] == [200, 200, 200]
        assert all(a.json()["timings_ms"]["queue"] >= 0 for a in answers)
        assert max(a.json()["timings_ms"]["queue"] for a in answers) > 0
        # capacity is back once they are done
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200
        metrics = (await c.get("/metrics")).text
        assert 'scanloc_http_requests_total{method="POST",route="/localize",status="503"} 1.0' \
            in metrics
