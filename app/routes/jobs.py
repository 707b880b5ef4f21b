"""Map-building jobs (admin): GET /jobs (list), GET /jobs/{job_id} (state and progress),
DELETE /jobs/{job_id} (cancel and remove)."""

from __future__ import annotations

import time
from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, Depends, Path, Query

from app.auth import require_admin
from app.jobs import Job, JobState, JobStore
from app.routes.common import JOB_ID_PATTERN, MAP_ID_PATTERN, error_responses
from app.schemas import JobInfo, JobList, JobProgress
from app.state import AppState, get_state, iso
from core.progress import eta_seconds

router = APIRouter(tags=["admin"], dependencies=[Depends(require_admin)])
State = Annotated[AppState, Depends(get_state)]
JobIdPath = Annotated[str, Path(json_schema_extra={"pattern": JOB_ID_PATTERN},
                                description="the job's id (32 hex digits), from POST /maps")]


def _eta(job: Job) -> float | None:
    if job.state != "running" or job.started_at is None:
        return None
    return eta_seconds(time.time() - job.started_at, job.fraction)


def job_info(job: Job, store: JobStore | None = None) -> JobInfo:
    """The job as the API shows it (with ``store``: its queue position while queued)."""
    return JobInfo(
        id=job.id, map_id=job.map_id, preset=job.preset, source=job.source, state=job.state,
        progress=JobProgress(stage=job.stage, fraction=job.fraction, eta_s=_eta(job)),
        queue_position=store.queue_position(job) if store is not None else None,
        error=job.error,
        map_version=job.map_version, created_at=iso(job.created_at) or "",
        started_at=iso(job.started_at), finished_at=iso(job.finished_at))


@router.get("/jobs", response_model=JobList, responses=error_responses(401, 403, 422))
async def list_jobs(
    state: State,
    job_state: Annotated[JobState | None, Query(alias="state",
                                                description="only jobs in this state")] = None,
    map_id: Annotated[str | None, Query(description="only the jobs of this map",
                                        pattern=MAP_ID_PATTERN)] = None,
    limit: Annotated[int, Query(ge=1, le=1000, description="at most this many")] = 100,
) -> JobList:
    """The build jobs, newest first (records survive restarts), optionally of one state
    (queued, running, succeeded, failed, cancelled) and one map."""
    store = state.jobs.store
    jobs = store.list_jobs(job_state, map_id, limit)
    return JobList(jobs=[job_info(j, store) for j in jobs])


@router.get("/jobs/{job_id}", response_model=JobInfo,
            responses=error_responses(401, 403, 404, 422))
async def get_job(job_id: JobIdPath, state: State) -> JobInfo:
    """A job's state (queued, running, succeeded, failed, cancelled), progress (and queue
    position while queued), error and timestamps. Records survive restarts; a job cut off by
    a restart is failed ("interrupted by restart")."""
    store = state.jobs.store
    return job_info(store.get(job_id), store)


@router.delete("/jobs/{job_id}", response_model=JobInfo,
               responses=error_responses(401, 403, 404, 422))
async def cancel_job(job_id: JobIdPath, state: State) -> JobInfo:
    """Cancel a job and remove its record: a queued job never starts; a running one's build
    is stopped (its process killed, its work dir removed) and the map served before stays;
    an ended job's record is removed. Answers the job's last record (state cancelled, or how
    it had ended); GET /jobs/{id} is then 404."""
    return job_info(await anyio.to_thread.run_sync(state.jobs.cancel, job_id))
