"""The application state built by the lifespan, and the dependency that hands it to routes.

The lifespan puts one ``AppState`` on ``app.state.scanloc`` and yields ``{"scanloc": state}``
so servers that support lifespan state expose it as ``request.state.scanloc``. Tests may
swap parts of it (e.g. ``localize`` for a slow fake) or override ``get_state``.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fastapi import Request

from app.clients import ClientGate
from app.errors import NotReadyError
from app.jobs import JobManager
from app.limiter import ConcurrencyLimiter
from app.metrics import Metrics
from app.registry import MapRegistry
from app.settings import Settings

if TYPE_CHECKING:
    from core.query.localize import LocalizationResult

# core.query.localize.localize_image: (map, image, camera, *, overrides=None, prior=None) -> result
Localizer = Callable[..., "LocalizationResult"]


@dataclass
class AppState:
    settings: Settings
    registry: MapRegistry
    jobs: JobManager
    limiter: ConcurrencyLimiter
    metrics: Metrics
    localize: Localizer
    clients: ClientGate


def get_state(request: Request) -> AppState:
    st = getattr(request.state, "scanloc", None) or getattr(request.app.state, "scanloc", None)
    if not isinstance(st, AppState):
        raise NotReadyError("the service is starting up (state not initialised)")
    return st


def iso(ts: float | None) -> str | None:
    """Epoch seconds -> ISO 8601 UTC ('...Z'), None stays None."""
    if ts is None:
        return None
    return dt.datetime.fromtimestamp(ts, dt.UTC).isoformat(timespec="milliseconds").replace(
        "+00:00", "Z")
