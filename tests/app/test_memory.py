"""Bounded heap (issue 12, defect 6): the glibc arena cap and the heap trim once the service is
idle. The soak itself (RSS over 10 minutes of bursts) is bench/bench_soak.py."""

from __future__ import annotations

import os
from pathlib import Path

import anyio
import pytest

from app import memory
from app.limiter import ConcurrencyLimiter
from app.settings import Settings
from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, image_file, serve

GLIBC = memory._glibc() is not None


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_arena_cap_and_trim_on_glibc(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    assert memory.limit_arenas(0) is False  # 0 = glibc's default, untouched
    assert memory.limit_arenas(os.cpu_count() or 2) is True
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")  # already in force from the environment
    assert memory.limit_arenas(2) is False
    assert isinstance(memory.trim(), bool)


def test_defaults_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    s = Settings()
    assert (s.malloc_arena_max, s.idle_trim_s) == (2, 2.0)
    monkeypatch.setenv("SCANLOC_MALLOC_ARENA_MAX", "0")
    monkeypatch.setenv("SCANLOC_IDLE_TRIM_S", "0")
    s = Settings()
    assert (s.malloc_arena_max, s.idle_trim_s) == (0, 0.0)


@pytest.mark.anyio
async def test_trim_once_idle_after_work(monkeypatch: pytest.MonkeyPatch) -> None:
    trims: list[int] = []
    lim = ConcurrencyLimiter(1, 1)

    def fake_trim() -> bool:
        trims.append(lim.finished)
        return True

    monkeypatch.setattr(memory, "trim", fake_trim)
    async with anyio.create_task_group() as tg:
        tg.start_soon(memory.trim_when_idle, lim, 0.02)
        await anyio.sleep(0.1)
        assert trims == []  # nothing ended yet: nothing to give back
        held = lim.admit()  # an upload in progress: not idle
        assert await lim.run(lambda: 1) == 1  # another one, ended
        await anyio.sleep(0.1)
        assert trims == []
        held.close()
        with anyio.fail_after(5):
            while not trims:
                await anyio.sleep(0.01)
        await anyio.sleep(0.1)
        assert trims == [2]  # once per idle period, not on every look
        tg.cancel_scope.cancel()


@pytest.mark.anyio
async def test_the_service_trims_when_idle(models: Path, demo: Demo,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    trims: list[int] = []

    def fake_trim() -> bool:
        trims.append(1)
        return True

    monkeypatch.setattr(memory, "trim", fake_trim)
    q = demo.queries[0]

    def fake(m: object, image: object, camera: object, **kw: object) -> LocalizationResult:
        return LocalizationResult(False, None, 0, 0, 0, 0, 0.0, "fake", {"matcher": 1.0})

    async with serve(models, idle_trim_s=0.05) as (app, c):
        app.state.scanloc.localize = fake
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200, r.text
        with anyio.fail_after(5):
            while not trims:
                await anyio.sleep(0.01)
    async with serve(models, idle_trim_s=0) as (app, c):  # off
        app.state.scanloc.localize = fake
        trims.clear()
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
        await anyio.sleep(0.2)
        assert trims == []
