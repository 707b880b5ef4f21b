"""Where the map build's independent tasks run: in this process, on local worker processes
(joblib's loky backend) or on a dask.distributed cluster (joblib's dask backend).

``Parallel(jobs, scheduler)`` is a context manager (it holds the cluster connection, if any);
``map(fn, items, shared)`` calls ``fn(item, **shared)`` for every item and returns the results
in the items' order, whichever backend and however many workers. ``shared`` holds the large
read-only inputs every task reads (the cloud, the training rows, the fold map's arrays): they
reach each worker once per ``map``, not once per task (loky: joblib memory-maps arrays over
1 MB into a shared temporary folder; dask: ``client.scatter(..., broadcast=True)`` up front).
A task must not write into them (they are read-only memory maps on loky).

Determinism is the callers' part, and holds by construction when they keep two rules: a
task's result depends only on its item and the shared inputs (seeds derived from the item,
never from the worker or the order of completion), and whatever combines the results does so
in the parent, in item order. Then a map is the same bit for bit whichever backend builds it.

Functions sent to workers must be importable module-level functions; dask workers need
scanloc installed (the same version) where they run. Tasks read no files: what they need
(image bytes included) travels with them.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from types import TracebackType
from typing import Any, TypeVar

from core.errors import InvalidInputError, ScanlocError

R = TypeVar("R")
CONNECT_TIMEOUT_S = 10.0  # reaching the scheduler, and it having at least one worker
SCHEDULER_RE = re.compile(r"\A(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})\Z")


class ParallelError(ScanlocError):
    """The dask cluster cannot be reached or used, or a worker died in a task (a build job
    fails with its message; never an HTTP answer of its own)."""


def check_jobs(jobs: object) -> int:
    """Worker processes: an integer >= 1, or -1 for one per core."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or not (jobs >= 1 or jobs == -1):
        raise InvalidInputError(f"jobs must be a number of worker processes >= 1, or -1 for "
                                f"one per core; got {jobs!r}")
    return jobs if jobs >= 1 else max(1, os.cpu_count() or 1)


def check_scheduler(address: str | None) -> str | None:
    """A dask scheduler address ``tcp://HOST:PORT`` (or tls://); None or blank: none."""
    if address is None or not address.strip():
        return None
    address = address.strip()
    m = SCHEDULER_RE.fullmatch(address)
    if m is None or not 0 < int(m.group(3)) < 65536:
        raise InvalidInputError(f"the dask scheduler address must be tcp://HOST:PORT (or "
                                f"tls://HOST:PORT), got {address!r}")
    return address


class Parallel:
    """The build's task runner (module docstring). ``jobs``: local worker processes (1: in
    this process, no workers); ``scheduler``: a dask.distributed scheduler address, which
    takes precedence over ``jobs`` (the cluster's workers run the tasks). Enter it before
    calling ``map``; in-process it needs no entering."""

    def __init__(self, jobs: int = 1, scheduler: str | None = None,
                 connect_timeout_s: float | None = None) -> None:
        self.scheduler = check_scheduler(scheduler)
        self.jobs = 1 if self.scheduler else check_jobs(jobs)
        self.connect_timeout_s = float(connect_timeout_s or CONNECT_TIMEOUT_S)
        self._client: Any = None

    @property
    def backend(self) -> str:
        """'dask', 'loky' (local worker processes) or 'inprocess'."""
        return "dask" if self.scheduler else "loky" if self.jobs > 1 else "inprocess"

    @property
    def in_process(self) -> bool:
        """True when tasks run in this process (they may then use its threads, e.g.
        scikit-learn's n_jobs); in workers a task runs on one thread."""
        return self.backend == "inprocess"

    def __repr__(self) -> str:
        where = self.scheduler if self.scheduler else f"jobs={self.jobs}"
        return f"Parallel({self.backend}, {where})"

    def __enter__(self) -> Parallel:
        if self.scheduler is not None and self._client is None:
            self._client = _connect(self.scheduler, self.connect_timeout_s)
        return self

    def __exit__(self, typ: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._client is not None:
            client, self._client = self._client, None
            client.close()

    def map(self, fn: Callable[..., R], items: Iterable[Any],
            shared: Mapping[str, Any] | None = None, threads: int = 1) -> list[R]:
        """``[fn(item, **shared) for item in items]``, run by the backend."""
        return list(self.imap(fn, items, shared, threads))

    def imap(self, fn: Callable[..., R], items: Iterable[Any],
             shared: Mapping[str, Any] | None = None, threads: int = 1) -> Iterator[R]:
        """As ``map``, yielding each result (in item order) as soon as it and those before it
        are done; ``items`` is consumed lazily. ``threads``: in-process only, run up to this
        many tasks at once on threads (for tasks that release the GIL; results and their
        order are the same)."""
        kw = dict(shared or {})
        if self.in_process:
            if threads <= 1:
                for item in items:
                    yield fn(item, **kw)
                return
            with ThreadPoolExecutor(max_workers=threads) as pool:
                yield from pool.map(lambda item: fn(item, **kw), items)
            return
        yield from self._joblib(fn, items, kw)

    def _joblib(self, fn: Callable[..., R], items: Iterable[Any], kw: dict[str, Any]
                ) -> Iterator[R]:
        import joblib

        try:
            if self.backend == "loky":
                yield from joblib.Parallel(n_jobs=self.jobs, backend="loky",
                                           return_as="generator")(
                    joblib.delayed(fn)(item, **kw) for item in items)
                return
            if self._client is None:
                raise RuntimeError("enter the Parallel context before mapping on a cluster")
            yield from self._dask(fn, items, kw)
        except ModuleNotFoundError as e:
            raise ParallelError(f"a build worker cannot import {e.name!r}: install scanloc "
                                "where the dask workers run") from e
        except Exception as e:
            if type(e).__name__ in ("TerminatedWorkerError", "KilledWorker", "CommClosedError"):
                raise ParallelError(f"a build worker died ({self!r}): {e}".splitlines()[0]
                                    ) from e
            raise


    def _dask(self, fn: Callable[..., R], items: Iterable[Any], kw: dict[str, Any]
              ) -> Iterator[R]:
        """The map on the cluster: the shared inputs (but plain numbers and strings) go to
        every worker once, up front, as futures the tasks' arguments name (unhashed keys: a
        scatter keyed by content could collide with the same input of a previous map being
        released)."""
        import joblib

        big = [k for k, v in kw.items() if not isinstance(v, int | float | str | None)]
        futures = (self._client.scatter([kw[k] for k in big], broadcast=True, hash=False)
                   if big else [])
        args = kw | dict(zip(big, futures, strict=True))
        try:
            with joblib.parallel_config(backend="dask", client=self._client,
                                        wait_for_workers_timeout=self.connect_timeout_s):
                yield from joblib.Parallel(n_jobs=-1, return_as="generator")(
                    joblib.delayed(fn)(item, **args) for item in items)
        finally:
            self._client.cancel(futures)


def _connect(address: str, timeout_s: float) -> Any:
    """A distributed.Client of the scheduler at ``address`` with at least one worker."""
    from distributed import Client

    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as e:
        raise ParallelError(f"cannot connect to the dask scheduler at {address} within "
                            f"{timeout_s:g} s: is it running (dask scheduler) and reachable?"
                            ) from e
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (OSError, TimeoutError) as e:
        client.close()
        raise ParallelError(f"the dask scheduler at {address} has no workers after "
                            f"{timeout_s:g} s (start some: dask worker {address})") from e
    return client
