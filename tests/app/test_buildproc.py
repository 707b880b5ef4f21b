"""app.buildproc: a map build in its own process fails its job, never the server: errors keep
their class and message, crashes and limits are reported in words (issue 33 item 2)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from app.buildproc import BuildFailedError, BuildLimits, run_build
from core.errors import SceneFormatError

FAKES = "tests.app.buildfakes"


def test_a_build_runs_in_its_process_and_relays_progress(tmp_path: Path) -> None:
    seen: list[tuple[str, float]] = []
    run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:succeeds",
              progress=lambda s, f: seen.append((s, f)), preset="fast")
    assert seen == [("features3d: detecting", 0.5)]
    assert (tmp_path / "m" / "built").read_text() == "['preset']"


def test_the_builds_own_error_keeps_its_class_and_message(tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError, match=r"images\[3\] lacks key 'K'"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:scene_error")


def test_a_crash_in_the_build_is_a_failed_build_not_a_dead_server(tmp_path: Path) -> None:
    with pytest.raises(BuildFailedError, match="segmentation fault") as e:
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(), builder=f"{FAKES}:segfaults")
    assert e.value.details["signal"] == "SIGSEGV"


def test_memory_past_the_limit_fails_the_build(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(BuildFailedError, match=r"more memory than the job limit of 1\.0 GiB"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(memory_bytes=2**30),
                  builder=f"{FAKES}:allocates")
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
def test_wall_and_cpu_limits_stop_the_build(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with pytest.raises(BuildFailedError, match="longer than the job time limit of 3 s"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(wall_s=3),
                  builder=f"{FAKES}:hangs")
    assert time.monotonic() - t0 < 20
    with pytest.raises(BuildFailedError, match="CPU limit of 2 s"):
        run_build(tmp_path, tmp_path / "m", limits=BuildLimits(cpu_s=2),
                  builder=f"{FAKES}:spins")


def test_a_crashing_build_fails_its_job_and_the_next_job_runs(tmp_path: Path) -> None:
    """The job manager runs builds through run_build: a segfault is a failed job with a
    clear message, and the worker goes on with the next job."""
    import functools

    from app.jobs import BuildRequest, JobManager, JobStore
    from app.registry import MapRegistry
    from tests.app.test_jobs import wait_for

    calls = iter(["segfaults", "scene_error"])

    def build(scene: Path, out: Path, **kw: Any) -> None:
        run_build(scene, out, limits=BuildLimits(), builder=f"{FAKES}:{next(calls)}", **kw)

    store = JobStore(tmp_path / ".jobs.sqlite3")
    mgr = JobManager(store, MapRegistry(tmp_path), build=functools.partial(build))
    mgr.start()
    a = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(a.id).state == "failed")
    assert store.get(a.id).error == "the build process crashed (segmentation fault: a corrupt " \
                                    "input file?)"
    assert store.get(a.id).stage == "loading cloud"
    b = mgr.submit(BuildRequest("b", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(b.id).state == "failed")
    assert store.get(b.id).error == "cameras.json images[3] lacks key 'K'"
    assert mgr.stop()
    store.close()
