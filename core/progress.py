"""Progress of long runs (map build, imports, evaluation) on a console, with an ETA.

Stages report ``(stage, fraction)`` with ``fraction`` the share of the whole run done (0-1).
On a terminal ``ConsoleProgress`` redraws one line, a bar with the percentage, the stage and
the time left; elsewhere (logs, CI) it writes a plain line when the stage changes or the
fraction has advanced by at least ``step``. ``eta_seconds`` is the same estimate for the
service's job records (GET /jobs/{id}).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping
from typing import TextIO

MIN_FRACTION_FOR_ETA = 0.02  # below this the estimate is noise


def eta_seconds(elapsed_s: float, fraction: float) -> float | None:
    """Seconds left at a constant rate: ``elapsed * (1 - f) / f``; None while too early."""
    if not math.isfinite(elapsed_s) or fraction < MIN_FRACTION_FOR_ETA or fraction > 1.0:
        return None
    return max(0.0, elapsed_s * (1.0 - fraction) / fraction)


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "--"
    s = round(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else (
        f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


class ConsoleProgress:
    """A progress callback ``(stage, fraction)`` writing to ``stream`` (stderr)."""

    def __init__(self, stream: TextIO | None = None, step: float = 0.05, width: int = 24) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.step, self.width = step, width
        self.t0 = time.monotonic()
        self.stage: str | None = None
        self.last = -1.0

    def __call__(self, stage: str, fraction: float) -> None:
        f = min(max(float(fraction), 0.0), 1.0)
        eta = format_duration(eta_seconds(time.monotonic() - self.t0, f))
        if self.tty:
            filled = round(f * self.width)
            bar = "#" * filled + "." * (self.width - filled)
            end = "\n" if f >= 1.0 else ""
            if self.stage is not None and stage != self.stage and f < 1.0:
                self.stream.write("\n")
            self.stream.write(f"\r[{bar}] {f * 100:5.1f}% {stage[:40]:<40} {eta} left{end}")
        elif stage != self.stage or f - self.last >= self.step or f >= 1.0 > self.last:
            self.stream.write(f"[{f * 100:5.1f}%] {stage} (about {eta} left)\n")
            self.last = f
        self.stage = stage
        self.stream.flush()


class StagedProgress:
    """Progress of a run made of named stages, each reporting its own fraction (0-1 within
    the stage): mapped to the share of the whole run by the stages' ``weights`` (their
    expected seconds, in run order), and never below a share reported before (a stage whose
    own fraction goes back, or restarts, holds the bar). ``say`` (label, share) gets the
    result; None: nothing is reported."""

    def __init__(self, say: Callable[[str, float], None] | None,
                 weights: Mapping[str, float]) -> None:
        total = float(sum(weights.values()))
        if not weights or total <= 0 or min(weights.values()) < 0:
            raise ValueError("stage weights must be non-negative with a positive sum")
        self._say = say
        self.spans: dict[str, tuple[float, float]] = {}
        start = 0.0
        for name, w in weights.items():
            self.spans[name] = (start / total, (start + w) / total)
            start += w
        self.last = 0.0

    def report(self, stage: str, label: str, fraction: float) -> None:
        """Stage ``stage`` is ``fraction`` done; ``label`` is what the bar shows."""
        a, b = self.spans[stage]
        f = a + (b - a) * min(max(float(fraction), 0.0), 1.0)
        self.last = max(self.last, f)
        if self._say is not None:
            self._say(label, self.last)

    def stage(self, stage: str) -> Callable[[str, float], None]:
        """The ``(label, fraction within the stage)`` callback of one stage."""
        if stage not in self.spans:
            raise KeyError(f"unknown stage {stage!r}; known: {list(self.spans)}")
        return lambda label, fraction: self.report(stage, label, fraction)

    def done(self, label: str = "done") -> None:
        self.last = 1.0
        if self._say is not None:
            self._say(label, 1.0)
