"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.errors import NotReadyError
from app.routes.common import error_responses
from app.schemas import Health, Ready
from app.state import AppState, get_state
from core import __version__

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process is alive (always 200), and its version."""
    return Health(status="ok", version=__version__)


@router.get("/readyz", response_model=Ready, responses=error_responses(503))
async def readyz(state: Annotated[AppState, Depends(get_state)]) -> Ready:
    """200 once the default map is loaded; 503 otherwise."""
    default = state.settings.default_map
    if default not in state.registry:
        raise NotReadyError(f"default map {default!r} is not loaded", default_map=default,
                            maps_loaded=len(state.registry))
    return Ready(status="ready", default_map=default, maps_loaded=len(state.registry))


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}},
                             "description": "Prometheus text exposition format"}})
async def metrics(state: Annotated[AppState, Depends(get_state)]) -> Response:
    """Request counts by route and status, latency histograms (per route and per
    localization stage), maps loaded, jobs by state, localizations in flight."""
    lim = state.limiter
    body = state.metrics.render(len(state.registry), state.jobs.store.counts(),
                                lim.running + lim.waiting)
    return Response(body, media_type=CONTENT_TYPE_LATEST)
