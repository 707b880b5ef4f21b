"""The FastAPI application factory: ``uvicorn --factory app.main:create_app``.

Nothing happens at import time. ``create_app`` reads the settings (environment, once) and
wires routes, middlewares and error handlers; the lifespan caps glibc's malloc arenas, loads
the maps, opens the job database (in memory for a read-only replica, SCANLOC_ROLE=replica),
starts the job worker, the idle heap trim (app/memory.py) and the map poller (app/poller.py),
and puts one ``AppState`` on ``app.state.scanloc`` (yielded as lifespan state too, so it is
``request.state.scanloc`` under a server).
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware
from starlette.types import Scope

from app import openapi_doc
from app.bodyguard import BodyPace, BodyPaceMiddleware, BufferedBodyMiddleware
from app.clients import ClientGate, parse_client_keys
from app.errors import AppError, install_error_handlers
from app.jobs import JobManager, JobStore, build_limits, remove_leftovers
from app.limiter import ConcurrencyLimiter
from app.logs import RequestIdMiddleware, configure_logging
from app.memory import limit_arenas, trim_when_idle
from app.metrics import Metrics
from app.middleware import BodySizeLimitMiddleware, MetricsMiddleware
from app.poller import poll_maps
from app.registry import MapRegistry
from app.routes import health, jobs, localize, maps
from app.settings import MiB, Settings, cors_origins
from app.state import AppState
from core import __version__

log = logging.getLogger("app")

DESCRIPTION = """Localize a photo (6-DOF camera pose) directly in a dense 3D scan, after
Nadeem et al., "Unconstrained Matching of 2D and 3D Descriptors for 6-DOF Pose Estimation".

Errors always have the body `{"error": {"code", "message", "details"}}`. Admin endpoints
(maps, jobs) need the `X-API-Key` header."""


def build_state(settings: Settings, metrics: Metrics) -> AppState:
    """Everything the routes need; loads every map (blocking: run it off the event loop)."""
    from core.query.localize import localize_image

    models = settings.models_dir
    if settings.role == "replica":  # reads models_dir only: it may be a read-only volume
        store = JobStore(Path(":memory:"))  # sqlite's in-memory database: no job ever runs
    else:
        models.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(models / ".uploads", ignore_errors=True)  # extracted uploads of dead jobs
        store = JobStore(models / ".jobs.sqlite3")
    registry = MapRegistry(models)
    registry.load_all()
    if settings.default_map not in registry:
        log.warning("default map %r is not loaded: /readyz answers 503", settings.default_map)
    job_manager = JobManager(store, registry, workers=settings.job_workers,
                             build_jobs=settings.build_jobs,
                             scheduler=settings.dask_scheduler,
                             limits=build_limits(settings.job_memory_gb, settings.job_cpu_s,
                                                 settings.job_timeout_s, settings.job_disk_gb,
                                                 settings.models_dir))
    limiter = ConcurrencyLimiter(settings.max_concurrency, settings.max_queue,
                                 settings.retry_after_s)
    keys = settings.client_keys.get_secret_value() if settings.client_keys else ""
    admin = settings.api_key.get_secret_value() if settings.api_key else None
    clients = ClientGate(parse_client_keys(keys), settings.client_rate_per_min,
                         settings.client_burst, admin)
    return AppState(settings, registry, job_manager, limiter, metrics, localize_image, clients)


def refuse_when_full(scope: Scope) -> AppError | None:
    """A POST /localize is refused from its headers when the limiter is full already (its
    upload is not received only to be refused)."""
    state = (scope.get("state") or {}).get("scanloc") or getattr(
        getattr(scope.get("app"), "state", None), "scanloc", None)
    if scope.get("method") == "POST" and isinstance(state, AppState) and state.limiter.full:
        return state.limiter.overloaded()
    return None


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings if settings is not None else Settings()
    configure_logging(settings.log_level, settings.log_format)
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[dict[str, Any]]:
        limit_arenas(settings.malloc_arena_max)  # before the worker threads allocate
        state = await anyio.to_thread.run_sync(build_state, settings, metrics)
        app.state.scanloc = state
        if settings.role != "replica":  # the builder: nothing of its earlier builds runs now
            removed = remove_leftovers(settings.models_dir)
            if removed:
                log.warning("removed %d work / staging dir(s) a previous run left: %s",
                            len(removed), ", ".join(removed))
        state.jobs.start()
        log.info("scanloc ready (role %s): %d map(s) loaded from %s, default %r",
                 settings.role, len(state.registry), settings.models_dir, settings.default_map)
        try:
            async with anyio.create_task_group() as tg:
                if settings.idle_trim_s > 0:
                    tg.start_soon(trim_when_idle, state.limiter, settings.idle_trim_s)
                if settings.map_poll_s > 0:
                    tg.start_soon(poll_maps, state.registry, settings.map_poll_s)
                yield {"scanloc": state}
                tg.cancel_scope.cancel()
        finally:
            if state.jobs.stop():
                state.jobs.store.close()

    app = FastAPI(title="scanloc", version=__version__, description=DESCRIPTION,
                  lifespan=lifespan,
                  # stable, readable operation ids for generated clients: the handler's name
                  generate_unique_id_function=lambda route: route.name)
    for r in (localize.router, maps.public, maps.router, jobs.router, health.router):
        app.include_router(r)
    openapi_doc.install(app)  # examples and Retry-After in the document
    install_error_handlers(app)
    # bodies first (app/bodyguard.py, issue 33): a POST /localize is received in full, under
    # its deadline and minimum rate, before it takes a limiter place; a POST /maps archive is
    # streamed to disk under the same minimum rate and its own deadline
    rate, grace = settings.body_min_rate_bytes_s, settings.body_grace_s
    app.add_middleware(BodyPaceMiddleware, paces={
        "/maps": BodyPace(settings.maps_body_timeout_s, rate, grace)})
    app.add_middleware(BufferedBodyMiddleware, limits={"/localize": settings.max_image_bytes + MiB},
                       pace=BodyPace(settings.body_timeout_s, rate, grace),
                       max_buffered=settings.max_buffered_uploads,
                       retry_after_s=settings.retry_after_s, refuse=refuse_when_full)
    app.add_middleware(BodySizeLimitMiddleware, limits={"/maps": settings.max_upload_bytes + MiB})
    app.add_middleware(MetricsMiddleware, metrics=metrics)  # sees every request
    app.add_middleware(RequestIdMiddleware)  # the id is on every line and response
    origins = cors_origins(settings)
    if origins:  # outermost: a preflight is answered before any body is read
        app.add_middleware(
            CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Content-Type", "X-API-Key", "X-Request-ID"],
            expose_headers=["X-Request-ID", "Retry-After"], max_age=600)
    return app
