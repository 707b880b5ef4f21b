"""Bounded localization concurrency: at most ``max_concurrency`` running in worker threads and
``max_queue`` waiting; one more is refused at once with 503 + Retry-After (no unbounded queue).

A localization may get a deadline (``timeout``): past it the request gets 504 at once, but a
thread cannot be stopped, so the abandoned work keeps its slot (running, counted as admitted)
until it really ends; only then may another localization take it.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import TypeVar

import anyio
import anyio.from_thread
import anyio.lowlevel
import anyio.to_thread

from app.errors import DeadlineExceededError, OverloadedError

T = TypeVar("T")


class ConcurrencyLimiter:
    """Used from the event loop only, so the admission counter needs no lock."""

    def __init__(self, max_concurrency: int, max_queue: int, retry_after_s: int = 1) -> None:
        self.max_concurrency = max_concurrency
        self.max_queue = max_queue
        self.retry_after_s = retry_after_s
        self._threads = anyio.CapacityLimiter(max_concurrency)
        self._admitted = 0  # running + waiting

    @property
    def running(self) -> int:
        return int(self._threads.borrowed_tokens)

    @property
    def waiting(self) -> int:
        return self._admitted - self.running

    async def run(self, fn: Callable[[], T], timeout: float | None = None) -> T:
        """Run ``fn`` in a worker thread once a slot is free; 503 when the queue is full, 504
        when it has not returned ``timeout`` seconds after admission (queue wait included)."""
        if self._admitted >= self.max_concurrency + self.max_queue:
            raise OverloadedError(
                f"server busy: {self.max_concurrency} localizations running and "
                f"{self.max_queue} waiting; retry later",
                headers={"Retry-After": str(self.retry_after_s)},
                max_concurrency=self.max_concurrency, max_queue=self.max_queue)
        self._admitted += 1
        borrower = object()
        acquired = False
        # who releases the slot: the thread once fn has started (when fn really ends), else
        # this coroutine (the wait was cut short, or the thread never got to run fn)
        lock = threading.Lock()
        started = dropped = False
        token = anyio.lowlevel.current_token()

        def call() -> T:
            nonlocal started
            with lock:
                if dropped:  # nobody waits for the result any more
                    raise RuntimeError("localization dropped before it started")
                started = True
            try:
                return fn()
            finally:
                with contextlib.suppress(anyio.RunFinishedError):  # no loop, no limiter
                    anyio.from_thread.run_sync(self._release, borrower, True, token=token)

        try:
            with anyio.fail_after(timeout):
                await self._threads.acquire_on_behalf_of(borrower)
                acquired = True
                # abandon_on_cancel: the request gets its 504 at the deadline while the
                # thread runs on; its slot is released by call() when fn really returns
                return await anyio.to_thread.run_sync(call, abandon_on_cancel=True)
        except TimeoutError:
            raise DeadlineExceededError(
                f"localization did not finish within {timeout:g} s", timeout_s=timeout
            ) from None
        finally:
            with lock:
                dropped = not started
            if dropped:
                self._release(borrower, acquired)

    def _release(self, borrower: object, acquired: bool) -> None:
        if acquired:
            self._threads.release_on_behalf_of(borrower)
        self._admitted -= 1
