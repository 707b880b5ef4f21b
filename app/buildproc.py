"""Map builds in their own process, under limits (issue 33 item 2).

A POST /maps job parses uploaded files (clouds in five formats, E57, images) and runs for
minutes: a parser that loops, allocates without bound or crashes natively must fail its job,
never the service. ``run_build`` runs core.build.mapbuild.build_map in a fresh interpreter
(``spawn``: no threads or locks inherited from the server) with

- an address-space limit (RLIMIT_AS, ``memory_bytes``): an allocation past it raises
  MemoryError inside the build;
- a CPU-time limit (RLIMIT_CPU, ``cpu_s``), the kernel's SIGXCPU / SIGKILL past it;
- a wall-time limit (``wall_s``): the process is killed when it runs longer;
- a disk limit (``disk_bytes``): no file may grow past it (RLIMIT_FSIZE: the write fails),
  and the process is killed once the files in the dirs the build writes (its work dir, the
  map's staging dir, the unpacked upload) add up to more;

and relays its progress through a pipe. An uploaded scene archive is unpacked there too
(``unpack``, core.io.archive.unpack_scene): the server process never parses an upload.
Whatever ends the process, the caller gets the build's own ScanlocError (the same class and
message as in process) or a BuildFailedError that says in words what happened (limit,
signal, exit code).
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import multiprocessing
import os
import resource
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from core import errors as core_errors
from core.errors import ScanlocError
from core.io.archive import Limits as ArchiveLimits

Progress = Callable[[str, float], None]
POLL_S = 0.2


class BuildFailedError(ScanlocError):
    """The build process ended without a result: a limit, a crash, a kill."""

    code = "build_failed"


class BuildCancelledError(ScanlocError):
    """The build was stopped because its job was cancelled."""

    code = "cancelled"


@dataclass(frozen=True)
class BuildLimits:
    """0 = no limit. ``memory_bytes``: the build process's address space; ``cpu_s``: its CPU
    seconds (worker processes of ``jobs`` > 1 count on their own); ``wall_s``: seconds from
    start to result; ``disk_bytes``: bytes of files the build may write (each file and all
    of them together)."""

    memory_bytes: int = 0
    cpu_s: float = 0.0
    wall_s: float = 0.0
    disk_bytes: int = 0


@dataclass(frozen=True)
class Unpack:
    """An uploaded scene archive to unpack into ``dest`` (a new dir) before the build; the
    build's scene is the scene dir found in it."""

    archive: Path
    dest: Path
    limits: ArchiveLimits


BUILDER = "core.build.mapbuild:build_map"


def run_build(scene_dir: str | Path, out_dir: str | Path, *, limits: BuildLimits,
              progress: Progress | None = None, builder: str = BUILDER,
              unpack: Unpack | None = None, cancelled: Callable[[], bool] | None = None,
              **kwargs: Any) -> None:
    """``build_map(scene_dir, out_dir, progress=..., **kwargs)`` in a child process under
    ``limits`` (with ``unpack``: on the scene unpacked from an uploaded archive, not
    ``scene_dir``); raises what the build raised (ScanlocError subclasses by name),
    BuildFailedError, or BuildCancelledError once ``cancelled()`` is true (checked every
    POLL_S; the process is killed). ``builder`` ("module:function") names the build
    function the child imports (tests name misbehaving ones)."""
    ctx = multiprocessing.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, name="scanloc-build", daemon=True,
                       args=(send, builder, str(scene_dir), str(out_dir), kwargs, limits,
                             unpack))
    proc.start()
    send.close()
    t0 = time.monotonic()
    out = Path(out_dir)
    watched = [Path(kwargs["work_dir"])] if kwargs.get("work_dir") else []
    watched += [unpack.dest] if unpack is not None else []
    disk = DiskWatch(watched, out.parent, f".{out.name}.staging-", limits.disk_bytes)
    try:
        result = _relay(receive, proc, progress, limits, t0, disk, cancelled)
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(10)
        receive.close()
    if result is None:
        raise _died(proc.exitcode, limits, time.monotonic() - t0)
    if result[0] == "error":
        raise _rebuild_error(result[1], result[2])


class DiskWatch:
    """Bytes in the files under ``dirs`` and under ``parent``'s dirs named ``prefix``*,
    checked against ``limit`` at most every DISK_POLL_S (0 = no limit)."""

    DISK_POLL_S = 1.0

    def __init__(self, dirs: list[Path], parent: Path, prefix: str, limit: int) -> None:
        self.dirs, self.parent, self.prefix, self.limit = dirs, parent, prefix, limit
        self._next = 0.0

    def used(self) -> int:
        roots = list(self.dirs)
        with contextlib.suppress(OSError):
            roots += [p for p in self.parent.iterdir() if p.name.startswith(self.prefix)]
        return sum(_tree_bytes(r) for r in roots)

    def over(self) -> bool:
        now = time.monotonic()
        if not self.limit or now < self._next:
            return False
        self._next = now + self.DISK_POLL_S
        return self.used() > self.limit


def _tree_bytes(root: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(root):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(dirpath, name)).st_size
    return total


def _relay(receive: Connection, proc: Any, progress: Progress | None, limits: BuildLimits,
           t0: float, disk: DiskWatch, cancelled: Callable[[], bool] | None
           ) -> tuple[str, ...] | None:
    """Messages of the child until its result (None when it ended without one)."""
    while True:
        if cancelled is not None and cancelled():
            proc.kill()
            raise BuildCancelledError("the job was cancelled (DELETE /jobs/{id})")
        if limits.wall_s and time.monotonic() - t0 > limits.wall_s:
            proc.kill()
            raise BuildFailedError(f"the build ran longer than the job time limit of "
                                   f"{limits.wall_s:g} s (SCANLOC_JOB_TIMEOUT_S) and was "
                                   "stopped", limit="wall_s")
        if disk.over():
            proc.kill()
            raise BuildFailedError(_disk_message(limits), limit="disk_bytes")
        if receive.poll(POLL_S):
            try:
                msg = receive.recv()
            except (EOFError, OSError):
                return None
            if msg[0] == "progress":
                if progress is not None:
                    progress(msg[1], msg[2])
                continue
            return tuple(msg)
        if not proc.is_alive() and not receive.poll(0):
            return None


def _disk_message(limits: BuildLimits) -> str:
    n = limits.disk_bytes
    size = f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"
    return (f"the build wrote more than the job disk limit of {size} (SCANLOC_JOB_DISK_GB) "
            "and was stopped")


def _died(code: int | None, limits: BuildLimits, seconds: float) -> BuildFailedError:
    if code is not None and code < 0:
        sig = signal.Signals(-code)
        if sig == signal.SIGXCPU or (sig == signal.SIGKILL and limits.cpu_s
                                     and seconds >= limits.cpu_s):
            return BuildFailedError(f"the build used more than the job CPU limit of "
                                    f"{limits.cpu_s:g} s (SCANLOC_JOB_CPU_S)", limit="cpu_s")
        what = {signal.SIGSEGV: "crashed (segmentation fault: a corrupt input file?)",
                signal.SIGBUS: "crashed (bus error: a corrupt or truncated input file?)",
                signal.SIGABRT: "aborted (a library gave up on an input)",
                signal.SIGKILL: "was killed (out of memory?)"}.get(sig, f"ended by {sig.name}")
        return BuildFailedError(f"the build process {what}", signal=sig.name)
    return BuildFailedError(f"the build process exited with status {code} without a result",
                            exit_code=code)


def _rebuild_error(kind: str, message: str) -> ScanlocError:
    cls = getattr(core_errors, kind, None)
    if kind == "BuildFailedError":
        return BuildFailedError(message)
    if isinstance(cls, type) and issubclass(cls, ScanlocError):
        return cls(message)
    return BuildFailedError(f"internal error in the build: {message}")


def _child(send: Connection, builder: str, scene_dir: str, out_dir: str,
           kwargs: Mapping[str, Any], limits: BuildLimits, unpack: Unpack | None) -> None:
    """The build process: limits first, then the unpacking and the build; one result
    message."""
    if limits.disk_bytes:  # a write past it fails with EFBIG (Python ignores SIGXFSZ)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limits.disk_bytes, limits.disk_bytes))
    if limits.memory_bytes:
        resource.setrlimit(resource.RLIMIT_AS, (limits.memory_bytes, limits.memory_bytes))
    if limits.cpu_s:
        soft = max(1, int(limits.cpu_s))
        resource.setrlimit(resource.RLIMIT_CPU, (soft, soft + 5))
    os.environ.setdefault("OMP_NUM_THREADS", str(os.cpu_count() or 1))
    try:
        module, name = builder.split(":")
        build = getattr(importlib.import_module(module), name)
        if unpack is not None:
            from core.io.archive import unpack_scene

            send.send(("progress", "unpacking the upload", 0.0))
            scene_dir = str(unpack_scene(unpack.archive, unpack.dest, unpack.limits))
        build(scene_dir, out_dir, progress=lambda s, f: send.send(("progress", s, f)), **kwargs)
        send.send(("done",))
    except ScanlocError as e:  # by the nearest class the server knows (core.errors)
        kind = type(e).__name__ if isinstance(e, BuildFailedError) else next(
            c.__name__ for c in type(e).__mro__ if getattr(core_errors, c.__name__, None) is c)
        send.send(("error", kind, e.message))
    except OSError as e:
        if e.errno == errno.EFBIG:
            send.send(("error", "BuildFailedError", _disk_message(limits)))
        else:
            send.send(("error", "internal", f"{type(e).__name__}: {e}"))
    except MemoryError:
        send.send(("error", "BuildFailedError",
                   f"the build needed more memory than the job limit of "
                   f"{limits.memory_bytes / 2**30:.1f} GiB (SCANLOC_JOB_MEMORY_GB)"))
    except BaseException as e:  # the result must reach the server whatever happened
        send.send(("error", "internal", f"{type(e).__name__}: {e}"))
    finally:
        send.close()
