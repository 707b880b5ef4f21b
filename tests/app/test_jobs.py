"""JobManager with a fake build: one job at a time, progress, failure, stop and restart."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from app.errors import ConflictError, JobNotFoundError
from app.jobs import BuildRequest, JobManager, JobStore
from app.registry import MapRegistry
from core.errors import SceneFormatError


def wait_for(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_one_job_at_a_time_progress_failure_and_restart(tmp_path: Path) -> None:
    started: list[str] = []
    release = threading.Event()

    def build(scene, out, **kw):
        started.append(out.name)
        kw["progress"]("features3d: detecting", 0.4)
        release.wait(10)
        raise SceneFormatError("fake failure")

    store = JobStore(tmp_path / ".jobs.sqlite3")
    mgr = JobManager(store, MapRegistry(tmp_path), workers=1, build=build)
    mgr.start()
    a = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "scene_path"))
    b = mgr.submit(BuildRequest("b", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(a.id).stage == "features3d: detecting")
    ja = store.get(a.id)
    assert ja.state == "running"
    assert ja.fraction == pytest.approx(0.4)
    assert ja.started_at
    assert store.get(b.id).state == "queued"
    assert started == ["a"]
    with pytest.raises(ConflictError):
        mgr.submit(BuildRequest("a", "fast", None, tmp_path, "upload"))
    assert store.counts() == {"running": 1, "queued": 1}
    assert mgr.stop(timeout=0.05) is False  # 'a' is still building; 'b' is dropped
    release.set()
    wait_for(lambda: store.get(a.id).state == "failed")
    assert store.get(a.id).error == "fake failure"
    assert store.get(a.id).finished_at
    # the stopped manager's worker ends after 'a' (stop() is then true): it never took 'b'
    wait_for(lambda: mgr.stop(timeout=0.05))
    assert started == ["a"]
    assert store.get(b.id).state == "queued"
    store.close()

    store2 = JobStore(tmp_path / ".jobs.sqlite3")  # the next process
    mgr2 = JobManager(store2, MapRegistry(tmp_path), build=build)
    mgr2.start()
    jb = store2.get(b.id)
    assert jb.state == "failed"
    assert jb.error == "interrupted by restart (before it started)"
    assert store2.get(a.id).error == "fake failure"  # finished jobs are left alone
    assert mgr2.stop() is True
    store2.close()


def test_unexpected_build_error_fails_the_job(tmp_path: Path) -> None:
    def build(scene, out, **kw):
        raise ZeroDivisionError("oops")

    store = JobStore(tmp_path / ".jobs.sqlite3")
    mgr = JobManager(store, MapRegistry(tmp_path), build=build)
    mgr.start()
    cleanup = tmp_path / "upload"
    cleanup.mkdir()
    job = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "upload", cleanup))
    wait_for(lambda: store.get(job.id).state == "failed")
    assert "ZeroDivisionError" in (store.get(job.id).error or "")
    wait_for(lambda: not cleanup.exists())
    assert mgr.stop() is True
    store.close()


def test_job_error_is_words_without_server_paths_or_colour_codes() -> None:
    """Issue 33 item 6: job errors leaked server paths, libE57 dumps and open3d colour codes."""
    from app.jobs import MAX_JOB_ERROR_CHARS, job_error

    msg = ("\x1b[1;31m[Open3D ERROR] Read PLY failed: unable to open file: "
           "/srv/scanloc/models/.uploads/abc123/scene/cloud.ply\x1b[0m\n  at /usr/lib/x.so")
    out = job_error(msg)
    assert "/srv" not in out
    assert "/usr" not in out
    assert "\x1b" not in out
    assert "\n" not in out
    assert "cloud.ply" in out
    assert "Read PLY failed" in out
    assert len(job_error("dump " * 1000)) == MAX_JOB_ERROR_CHARS


def test_failed_job_names_its_stage_and_leaves_no_work_dir(tmp_path: Path) -> None:
    def build(scene, out, **kw):
        (kw["work_dir"]).mkdir(parents=True)
        kw["progress"]("features3d: detecting", 0.1)
        kw["progress"]("matcher: grid", 0.5)  # within the write interval: not stored yet
        raise SceneFormatError(f"cannot read {tmp_path}/secret/cloud.ply")

    store = JobStore(tmp_path / ".jobs.sqlite3")
    mgr = JobManager(store, MapRegistry(tmp_path), workers=1, build=build)
    mgr.start()
    job = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(job.id).state == "failed")
    failed = store.get(job.id)
    assert failed.stage == "matcher: grid"
    assert failed.error == "cannot read cloud.ply"
    assert not (tmp_path / ".a.work").exists()
    assert mgr.stop()
    store.close()


def test_leftover_work_and_staging_dirs_are_removed(tmp_path: Path) -> None:
    from app.jobs import remove_leftovers

    for name in (".a.work", ".b.staging-x1y2", ".uploads", ".uploads/0f1e", "demo"):
        (tmp_path / name).mkdir()
    (tmp_path / ".uploads" / "0f1e" / "upload").write_bytes(b"an interrupted job's upload")
    assert remove_leftovers(tmp_path) == [".a.work", ".b.staging-x1y2", ".uploads/0f1e"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".uploads", "demo"]
    assert not any((tmp_path / ".uploads").iterdir())


def test_jobs_are_listed_queued_in_order_and_cancelled(tmp_path: Path) -> None:
    """Issue 30 item 3: list (newest first, by state / map), queue position, cancel of a
    queued job (never starts) and of a running one (its build stops, its work dir goes);
    DELETE removes the record (of an ended job too)."""
    release = threading.Event()
    started: list[str] = []

    def build(scene, out, **kw):
        started.append(out.name)
        (kw["work_dir"]).mkdir(parents=True, exist_ok=True)
        kw["progress"]("features3d: detecting", 0.3)
        while not kw["cancelled"]():  # as run_build: it polls cancelled() and stops
            if release.wait(0.02):
                raise SceneFormatError("released")
        from app.buildproc import BuildCancelledError
        raise BuildCancelledError("stopped")

    store = JobStore(tmp_path / ".jobs.sqlite3")
    mgr = JobManager(store, MapRegistry(tmp_path), workers=1, build=build)
    mgr.start()
    a = mgr.submit(BuildRequest("a", "fast", None, tmp_path, "scene_path"))
    upload = tmp_path / ".uploads" / "b"
    upload.mkdir(parents=True)
    b = mgr.submit(BuildRequest("b", "fast", None, tmp_path, "upload", cleanup_dir=upload))
    c = mgr.submit(BuildRequest("c", "fast", None, tmp_path, "scene_path"))
    wait_for(lambda: store.get(a.id).state == "running")
    assert [j.id for j in store.list_jobs()] == [c.id, b.id, a.id]
    assert [j.id for j in store.list_jobs(state="queued")] == [c.id, b.id]
    assert [j.id for j in store.list_jobs(map_id="b")] == [b.id]
    assert [j.id for j in store.list_jobs(limit=1)] == [c.id]
    assert [store.queue_position(store.get(j.id)) for j in (a, b, c)] == [None, 1, 2]

    jb = mgr.cancel(b.id)
    assert jb.state == "cancelled"
    assert jb.error == "cancelled by a client (DELETE /jobs/{id})"
    assert store.queue_position(store.get(c.id)) == 1
    with pytest.raises(JobNotFoundError):  # its record is removed
        mgr.cancel(b.id)

    ja = mgr.cancel(a.id)  # running: the build sees cancelled() and stops
    assert ja.state == "cancelled"
    assert ja.stage == "features3d: detecting"
    assert not (tmp_path / ".a.work").exists()
    wait_for(lambda: store.get(c.id).state == "running")
    assert started == ["a", "c"]  # b never started
    assert not upload.exists()  # its upload is gone
    release.set()
    wait_for(lambda: store.get(c.id).state == "failed")
    assert store.counts() == {"failed": 1}
    assert mgr.cancel(c.id).state == "failed"  # an ended job: its record removed
    assert store.list_jobs() == []
    assert mgr.stop()
    store.close()
