"""POST /maps builds run their tasks where the settings say (SCANLOC_BUILD_JOBS,
SCANLOC_DASK_SCHEDULER: as scanloc build-map --jobs / --scheduler); bad values refuse to start."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from app.jobs import BuildRequest, JobManager, JobStore
from app.registry import MapRegistry
from app.settings import Settings
from core.errors import SceneFormatError


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    assert (Settings().build_jobs, Settings().dask_scheduler) == (1, None)
    monkeypatch.setenv("SCANLOC_BUILD_JOBS", "2")
    monkeypatch.setenv("SCANLOC_DASK_SCHEDULER", "tcp://10.0.0.7:8786")
    s = Settings()
    assert (s.build_jobs, s.dask_scheduler) == (2, "tcp://10.0.0.7:8786")
    monkeypatch.setenv("SCANLOC_DASK_SCHEDULER", "")
    assert Settings().dask_scheduler is None


@pytest.mark.parametrize(("name", "value", "says"), [
    ("SCANLOC_BUILD_JOBS", "0", "jobs must be"),
    ("SCANLOC_DASK_SCHEDULER", "10.0.0.7", "tcp://HOST:PORT"),
])
def test_bad_settings_refuse_to_start(monkeypatch: pytest.MonkeyPatch, name: str, value: str,
                                      says: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match=says):
        Settings()


def test_jobs_build_with_the_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The job's build process gets the settings' workers, scheduler and limits."""
    import app.jobs
    from app.buildproc import BuildLimits

    calls: list[dict[str, Any]] = []

    def fake_run_build(scene: Path, out: Path, **kw: Any) -> None:
        calls.append(kw)
        raise SceneFormatError("fake")

    monkeypatch.setattr(app.jobs, "run_build", fake_run_build)
    store = JobStore(tmp_path / ".jobs.sqlite3")
    limits = BuildLimits(memory_bytes=2**30, cpu_s=60, wall_s=120)
    mgr = JobManager(store, MapRegistry(tmp_path), build_jobs=2,
                     scheduler="tcp://127.0.0.1:8786", limits=limits)
    mgr.start()
    job = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "scene_path"))
    deadline = time.monotonic() + 10
    while store.get(job.id).state != "failed":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    mgr.stop()
    store.close()
    assert [c["limits"] for c in calls] == [limits]
    assert [(c["jobs"], c["scheduler"]) for c in calls] == [(2, "tcp://127.0.0.1:8786")]
