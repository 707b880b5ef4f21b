"""Map-building jobs: records in SQLite (``models_dir/.jobs.sqlite3``, survive a restart) and
a background worker that runs ``core.build.mapbuild.build_map`` one job at a time (by default).

A job builds into ``models_dir/<map_id>`` (build_map writes atomically: the old map stays on
disk until the new one is complete), then loads it and swaps it into the registry. A failed
job leaves the served map and its files untouched. Jobs that were queued or running when the
process died are marked failed at the next startup ("interrupted by restart").
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import queue
import re
import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from app.buildproc import BuildCancelledError, BuildLimits, Unpack, run_build
from app.errors import ConflictError, JobNotFoundError
from app.registry import MapRegistry
from core.errors import ScanlocError

log = logging.getLogger(__name__)

ACTIVE = ("queued", "running")
INTERRUPTED = "interrupted by restart"
BuildFn = Callable[..., Any]  # core.build.mapbuild.build_map's signature
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]
JOB_STATES: tuple[JobState, ...] = ("queued", "running", "succeeded", "failed", "cancelled")
CANCELLED = "cancelled by a client (DELETE /jobs/{id})"
JobSource = Literal["upload", "scene_path"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
  id TEXT PRIMARY KEY, map_id TEXT NOT NULL, preset TEXT NOT NULL, source TEXT NOT NULL,
  overrides TEXT, state TEXT NOT NULL, stage TEXT, fraction REAL NOT NULL DEFAULT 0,
  error TEXT, map_version TEXT, created_at REAL NOT NULL, started_at REAL, finished_at REAL)
"""
_COLUMNS = ("id", "map_id", "preset", "source", "overrides", "state", "stage", "fraction",
            "error", "map_version", "created_at", "started_at", "finished_at")


@dataclass(frozen=True)
class Job:
    id: str
    map_id: str
    preset: str
    source: JobSource
    overrides: dict[str, Any] | None
    state: JobState
    stage: str | None
    fraction: float
    error: str | None
    map_version: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None


@dataclass(frozen=True)
class BuildRequest:
    map_id: str
    preset: str
    overrides: Mapping[str, Any] | None
    scene_dir: Path
    source: JobSource
    cleanup_dir: Path | None = None  # removed when the job ends (an uploaded archive)
    unpack: Unpack | None = None  # an uploaded archive, unpacked in the build's process


class JobStore:
    """Thread-safe job records; one connection in autocommit mode behind a lock."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self._db = self._open()
        except sqlite3.DatabaseError as e:
            aside = self.path.with_name(f"{self.path.name}.corrupt-{int(time.time())}")
            log.error("job database %s is unreadable (%s): moved to %s, starting empty",
                      self.path, e, aside)
            self.path.replace(aside)
            self._db = self._open()

    def _open(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        try:
            db.execute(_SCHEMA)
            db.execute("SELECT count(*) FROM jobs").fetchone()
        except sqlite3.DatabaseError:
            db.close()
            raise
        return db

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def create(self, req: BuildRequest) -> Job:
        job_id = uuid.uuid4().hex
        with self._lock:
            self._db.execute(
                "INSERT INTO jobs (id, map_id, preset, source, overrides, state, created_at) "
                "VALUES (?, ?, ?, ?, ?, 'queued', ?)",
                (job_id, req.map_id, req.preset, req.source,
                 json.dumps(req.overrides) if req.overrides is not None else None, time.time()))
        return self.get(job_id)

    def get(self, job_id: str) -> Job:
        with self._lock:
            row = self._db.execute(
                f"SELECT {', '.join(_COLUMNS)} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFoundError(f"no job {job_id!r}", job_id=job_id)
        rec = dict(zip(_COLUMNS, row, strict=True))
        rec["overrides"] = json.loads(rec["overrides"]) if rec["overrides"] else None
        return Job(**rec)

    def update(self, job_id: str, **fields: object) -> None:
        bad = set(fields) - set(_COLUMNS[5:])
        if bad:
            raise ValueError(f"not updatable: {sorted(bad)}")
        sets = ", ".join(f"{k} = ?" for k in fields)
        with self._lock:
            self._db.execute(f"UPDATE jobs SET {sets} WHERE id = ?", (*fields.values(), job_id))

    def list_jobs(self, state: JobState | None = None, map_id: str | None = None,
             limit: int = 100) -> list[Job]:
        """Jobs newest first, of one state and / or one map when given."""
        where, args = [], []
        for col, val in (("state", state), ("map_id", map_id)):
            if val is not None:
                where.append(f"{col} = ?")
                args.append(val)
        sql = (f"SELECT id FROM jobs {'WHERE ' + ' AND '.join(where) if where else ''} "
               "ORDER BY created_at DESC, rowid DESC LIMIT ?")
        with self._lock:
            ids = [str(r[0]) for r in self._db.execute(sql, (*args, limit)).fetchall()]
        return [self.get(i) for i in ids]

    def delete(self, job_id: str) -> None:
        with self._lock:
            self._db.execute("DELETE FROM jobs WHERE id = ?", (job_id,))

    def queue_position(self, job: Job) -> int | None:
        """1 for the queued job that starts next, 2 for the one after, ...; None unless
        ``job`` is queued."""
        if job.state != "queued":
            return None
        with self._lock:
            row = self._db.execute(
                "SELECT count(*) FROM jobs WHERE state = 'queued' AND (created_at < ? OR "
                "(created_at = ? AND rowid < (SELECT rowid FROM jobs WHERE id = ?)))",
                (job.created_at, job.created_at, job.id)).fetchone()
        return int(row[0]) + 1

    def active_for_map(self, map_id: str) -> str | None:
        with self._lock:
            row = self._db.execute(
                "SELECT id FROM jobs WHERE map_id = ? AND state IN ('queued', 'running') "
                "ORDER BY created_at LIMIT 1", (map_id,)).fetchone()
        return None if row is None else str(row[0])

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT state, count(*) FROM jobs GROUP BY state").fetchall()
        return {str(s): int(n) for s, n in rows}

    def mark_interrupted(self) -> int:
        """Jobs queued or running in a previous process can no longer finish: mark them failed."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET state = 'failed', finished_at = ?, error = CASE state "
                "WHEN 'running' THEN ? ELSE ? END WHERE state IN ('queued', 'running')",
                (time.time(), INTERRUPTED, INTERRUPTED + " (before it started)"))
            return int(cur.rowcount)


def _default_build(*args: Any, limits: BuildLimits, **kwargs: Any) -> Any:
    """core.build.mapbuild.build_map in its own process under ``limits``."""
    return run_build(*args, limits=limits, **kwargs)


def machine_memory_bytes() -> int:
    """Physical memory of this machine (bytes; 0 when unknown)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


def build_limits(memory_gb: float, cpu_s: float, timeout_s: float, disk_gb: float = 0.0,
                 models_dir: Path | None = None) -> BuildLimits:
    """The job limits of the settings (memory 0 = three quarters of the machine's; disk 0 =
    half the free space of ``models_dir``'s volume now)."""
    memory = int(memory_gb * 2**30) if memory_gb else machine_memory_bytes() * 3 // 4
    disk = int(disk_gb * 2**30)
    if not disk and models_dir is not None:
        with contextlib.suppress(OSError):
            disk = shutil.disk_usage(models_dir).free // 2
    return BuildLimits(memory_bytes=memory, cpu_s=cpu_s, wall_s=timeout_s, disk_bytes=disk)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_ABS_PATH = re.compile(r"(?<![\w.])/(?:[^\s/'\"():,]+/)+([^\s/'\"():,]*)")
MAX_JOB_ERROR_CHARS = 500


def job_error(message: str) -> str:
    """A failed job's error as a client sees it: in words, on one line, without server paths
    (an absolute path becomes its last component), terminal colour codes or library dumps
    beyond MAX_JOB_ERROR_CHARS. The log keeps the full message."""
    text = _ANSI.sub("", message)
    text = _ABS_PATH.sub(lambda m: m.group(1) or "(a server directory)", text)
    text = " ".join(text.split())
    return text if len(text) <= MAX_JOB_ERROR_CHARS else text[:MAX_JOB_ERROR_CHARS - 3] + "..."


def remove_leftovers(models_dir: Path) -> list[str]:
    """Delete what builds of a previous process left in models_dir: work dirs
    (``.<id>.work``), staging dirs of interrupted writes (``.<id>.staging-*``) and uploads of
    jobs that did not end (``.uploads/*``). Called at start by the one process that builds
    (never by a replica: the builder may be writing), before its job workers start. Returns
    the names removed."""
    removed = []
    for d in sorted(Path(models_dir).glob(".*")):
        if d.is_dir() and (d.name.endswith(".work") or ".staging-" in d.name):
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d.name)
    for d in sorted((Path(models_dir) / ".uploads").glob("*")):
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
        else:
            d.unlink(missing_ok=True)
        removed.append(f".uploads/{d.name}")
    return removed


class JobManager:
    """Runs build requests in ``workers`` daemon threads (a build cannot be interrupted; one
    still running at shutdown is marked failed at the next startup)."""

    PROGRESS_INTERVAL_S = 0.25

    def __init__(self, store: JobStore, registry: MapRegistry, workers: int = 1,
                 build: BuildFn | None = None, build_jobs: int = 1,
                 scheduler: str | None = None, limits: BuildLimits | None = None) -> None:
        self.store = store
        self.registry = registry
        # build_jobs / scheduler: where build_map runs its tasks (settings build_jobs and
        # dask_scheduler, as scanloc build-map --jobs / --scheduler)
        self.build: BuildFn = build or functools.partial(
            _default_build, jobs=build_jobs, scheduler=scheduler,
            limits=limits if limits is not None else BuildLimits())
        self._queue: queue.Queue[tuple[str, BuildRequest] | None] = queue.Queue()
        self._threads = [threading.Thread(target=self._work, name=f"scanloc-job-{i}",
                                          daemon=True) for i in range(workers)]
        self._submit_lock = threading.Lock()
        self._cancel: dict[str, threading.Event] = {}  # of the jobs not ended

    def start(self) -> None:
        n = self.store.mark_interrupted()
        if n:
            log.warning("marked %d job(s) of a previous run failed: %s", n, INTERRUPTED)
        for t in self._threads:
            t.start()

    def stop(self, timeout: float = 1.0) -> bool:
        """Drop the jobs not started (their records stay queued: failed at the next start),
        ask the workers to finish; True when none is still running a build."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._queue.get_nowait()
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            if t.is_alive():
                t.join(timeout)
        return not any(t.is_alive() for t in self._threads)

    def ensure_idle(self, map_id: str) -> None:
        """409 when ``map_id`` has a queued or running job."""
        active = self.store.active_for_map(map_id)
        if active is not None:
            raise ConflictError(f"map {map_id!r} has a job in progress (cancel it with DELETE "
                                f"/jobs/{active})", code="job_in_progress",
                                map_id=map_id, job_id=active)

    def submit(self, req: BuildRequest) -> Job:
        with self._submit_lock:  # one active job per map id
            self.ensure_idle(req.map_id)
            job = self.store.create(req)
            self._cancel[job.id] = threading.Event()
        self._queue.put((job.id, req))
        log.info("job %s queued: build map %r (preset %s)", job.id, req.map_id, req.preset)
        return job

    def cancel(self, job_id: str, wait_s: float = 10.0) -> Job:
        """Cancel a queued or running job and remove its record (an ended job's record is
        removed too): a queued one never starts, a running one's build process is killed
        (its work dir removed, the map served before stays). Returns the job's last record
        (state cancelled, or how it had ended), after at most ``wait_s`` for a running build
        to stop; a build that cannot be stopped (a custom build function) keeps running and
        its record stays."""
        with self._submit_lock:
            job = self.store.get(job_id)
            event = self._cancel.get(job_id)
            if job.state in ACTIVE and event is not None:
                event.set()
                if job.state == "queued":  # the worker skips it when it comes to it
                    self.store.update(job_id, state="cancelled", error=CANCELLED,
                                      finished_at=time.time())
        deadline = time.monotonic() + wait_s
        while self.store.get(job_id).state == "running" and time.monotonic() < deadline:
            time.sleep(0.05)
        job = self.store.get(job_id)
        if job.state != "running":
            self.store.delete(job_id)
            log.info("job %s (%s) removed", job_id, job.state)
        return job

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            self._run(*item)

    def _run(self, job_id: str, req: BuildRequest) -> None:
        with self._submit_lock:
            event = self._cancel.get(job_id) or threading.Event()
            if event.is_set():  # cancelled while queued
                self._cancel.pop(job_id, None)
                if req.cleanup_dir is not None:
                    shutil.rmtree(req.cleanup_dir, ignore_errors=True)
                return
            self.store.update(job_id, state="running", started_at=time.time(),
                              stage="starting")
        try:
            self._build(job_id, req, event)
        finally:
            with self._submit_lock:
                self._cancel.pop(job_id, None)

    def _build(self, job_id: str, req: BuildRequest, event: threading.Event) -> None:
        last = 0.0
        current = ["starting"]  # the latest stage, written or not (a failure names it)

        def progress(stage: str, frac: float) -> None:
            nonlocal last
            current[0] = stage
            now = time.monotonic()
            if now - last >= self.PROGRESS_INTERVAL_S:
                last = now
                self.store.update(job_id, stage=stage, fraction=float(min(max(frac, 0.0), 1.0)))

        out = self.registry.models_dir / req.map_id
        work = self.registry.models_dir / f".{req.map_id}.work"
        try:
            extra = {"unpack": req.unpack} if req.unpack is not None else {}
            self.build(req.scene_dir, out, preset=req.preset, overrides=req.overrides,
                       work_dir=work, progress=progress, cancelled=event.is_set, **extra)
            m = self.registry.load(req.map_id)
            shutil.rmtree(work, ignore_errors=True)
        except BuildCancelledError:
            shutil.rmtree(work, ignore_errors=True)
            for staging in out.parent.glob(f".{out.name}.staging-*"):
                shutil.rmtree(staging, ignore_errors=True)
            self.store.update(job_id, state="cancelled", error=CANCELLED, stage=current[0],
                              finished_at=time.time())
            log.info("job %s (map %r) cancelled in stage %r", job_id, req.map_id, current[0])
        except Exception as e:  # a failed build is a failed job, never a crash
            msg = e.message if isinstance(e, ScanlocError) else f"internal error: {e!r}"
            log.error("job %s (map %r) failed in stage %r: %s", job_id, req.map_id, current[0],
                      msg, exc_info=None if isinstance(e, ScanlocError) else e)
            shutil.rmtree(work, ignore_errors=True)  # nothing of a failed build is kept
            self.store.update(job_id, state="failed", error=job_error(msg), stage=current[0],
                              finished_at=time.time())
        else:
            self.store.update(job_id, state="succeeded", stage="done", fraction=1.0,
                              map_version=m.version, finished_at=time.time())
            log.info("job %s succeeded: map %r version %s is served", job_id, m.map_id,
                     m.version)
        finally:
            if req.cleanup_dir is not None:
                shutil.rmtree(req.cleanup_dir, ignore_errors=True)
