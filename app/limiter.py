"""Bounded localization concurrency: at most ``max_concurrency`` running in worker threads and
``max_queue`` waiting; one more is refused at once with 503 + Retry-After (no unbounded queue).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import anyio
import anyio.to_thread

from app.errors import OverloadedError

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

    async def run(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in a worker thread once a slot is free; 503 when the queue is full."""
        if self._admitted >= self.max_concurrency + self.max_queue:
            raise OverloadedError(
                f"server busy: {self.max_concurrency} localizations running and "
                f"{self.max_queue} waiting; retry later",
                headers={"Retry-After": str(self.retry_after_s)},
                max_concurrency=self.max_concurrency, max_queue=self.max_queue)
        self._admitted += 1
        try:
            return await anyio.to_thread.run_sync(fn, limiter=self._threads)
        finally:
            self._admitted -= 1
