"""Service configuration from ``SCANLOC_*`` environment variables (read once, in create_app)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from core.map.ids import MAP_ID_RE

MiB = 1024 * 1024


class Settings(BaseSettings):
    """Every field can be set as ``SCANLOC_<NAME>`` (e.g. ``SCANLOC_API_KEY``)."""

    model_config = SettingsConfigDict(env_prefix="SCANLOC_", extra="ignore")

    models_dir: Path = Field(default=Path("models"), description="one sub-directory per map")
    default_map: str = Field(default="demo", description="map used when a query names none")
    api_key: SecretStr | None = Field(
        default=None, description="key of the admin endpoints (X-API-Key); unset = disabled")
    client_keys: SecretStr | None = Field(
        default=None,
        description="keys POST /localize requires in X-API-Key, 'name:key,name:key' (keys "
                    "of 16 characters or more; the admin key works too); unset = /localize "
                    "is open to everyone")
    client_rate_per_min: float = Field(
        default=0.0, ge=0, allow_inf_nan=False,
        description="localizations a minute each client key may start (429 with "
                    "Retry-After past it); 0 = no limit")
    client_burst: int = Field(default=10, ge=1,
                              description="localizations a client key may start at once "
                                          "before its rate applies")
    max_image_bytes: int = Field(default=10 * MiB, gt=0, description="largest query upload")
    max_image_pixels: int = Field(default=4096 * 4096, gt=0, description="largest width*height")
    # The admission limits bound the latency of an admitted request: about
    # (1 + max_queue / max_concurrency) localization times (one runs per core); why these
    # defaults: docs/decisions/0016. Raise both together on a bigger machine.
    max_concurrency: int = Field(default=2, ge=1,
                                 description="localizations running at once (one per core)")
    max_queue: int = Field(
        default=2, ge=0,
        description="requests admitted beyond the running localizations (waiting, or still "
                    "uploading) before 503: an admitted request takes at most about "
                    "(1 + max_queue / max_concurrency) localization times")
    retry_after_s: int = Field(default=1, ge=0, description="Retry-After seconds of a 503")
    scene_root: Path | None = Field(
        default=None, description="root that POST /maps scene_path must lie under; unset = off")
    job_workers: int = Field(default=1, ge=1, description="map builds running at once")
    build_jobs: int = Field(
        default=1, ge=-1,
        description="local worker processes of each map build's tasks (scanloc build-map "
                    "--jobs): 1 = in the job's thread, -1 = one per core")
    dask_scheduler: str | None = Field(
        default=None,
        description="tcp://HOST:PORT of a dask.distributed scheduler whose workers run each "
                    "map build's tasks (scanloc build-map --scheduler); set, it wins over "
                    "build_jobs; the map is the same bit for bit either way")
    # every map build runs in its own process under these limits (app/buildproc.py)
    job_memory_gb: float = Field(
        default=0.0, ge=0,
        description="address space of a map build's process, GiB (an allocation past it fails "
                    "the job); 0 = three quarters of the machine's memory")
    job_cpu_s: float = Field(default=0.0, ge=0,
                             description="CPU seconds of a map build's process; 0 = no limit")
    job_timeout_s: float = Field(default=6 * 3600.0, ge=0,
                                 description="wall seconds of a map build; 0 = no limit")
    job_disk_gb: float = Field(
        default=0.0, ge=0,
        description="GiB of files a map build may write (the unpacked upload, its work dir, "
                    "the new map; each file and all together); 0 = half the free space of "
                    "the models dir's volume when the server starts")
    max_upload_bytes: int = Field(default=2048 * MiB, gt=0, description="largest scene archive")
    max_unpacked_bytes: int = Field(
        default=8192 * MiB, gt=0, description="largest total size of an archive's files")
    max_archive_files: int = Field(default=100_000, gt=0, description="most archive entries")
    cors_origins: str = Field(
        default="",
        description="origins (comma-separated, e.g. 'https://app.example,https://ar.example'; "
                    "'*' = any) whose browser pages may call the API: CORS preflights from "
                    "them are answered and their responses carry Access-Control-Allow-Origin; "
                    "empty = off (no cross-origin browser calls)")
    log_level: str = Field(default="info", description="level of the 'app' loggers")
    log_format: Literal["json", "text"] = Field(
        default="json", description="'json': one JSON object per log line, with the request "
                                    "id (app/logs.py); 'text': one plain line")
    request_timeout_s: float = Field(
        default=30.0, gt=0, allow_inf_nan=False,
        description="deadline of one localization, queue wait included: 504 (code 'timeout') "
                    "when exceeded; the worker thread cannot be stopped, so its concurrency "
                    "slot stays taken until the work really ends")
    body_timeout_s: float = Field(
        default=30.0, gt=0, allow_inf_nan=False,
        description="a POST /localize body must arrive within this many seconds of its "
                    "headers: 408 (code 'request_timeout') and the connection closed "
                    "otherwise. The body is received in full before the request takes a "
                    "localization place (max_concurrency + max_queue), so a stalled upload "
                    "never holds one")
    body_min_rate_bytes_s: float = Field(
        default=1024.0, ge=0, allow_inf_nan=False,
        description="after the first body_grace_s seconds, a POST /localize or POST /maps "
                    "body must arrive at an average of at least this many bytes/s: 408 (code "
                    "'request_timeout', the upload too slow) and the connection closed "
                    "otherwise; 0 = off")
    body_grace_s: float = Field(
        default=5.0, ge=0, allow_inf_nan=False,
        description="seconds from a request's headers before body_min_rate_bytes_s applies")
    max_buffered_uploads: int = Field(
        default=64, ge=1,
        description="POST /localize bodies being received at once (each held in memory, up "
                    "to max_image_bytes + 1 MiB, until it is complete): one more gets 503 "
                    "(code 'overloaded', Retry-After) at once")
    maps_body_timeout_s: float = Field(
        default=3600.0, gt=0, allow_inf_nan=False,
        description="a POST /maps body (a scene archive, streamed to disk, not held in "
                    "memory) must arrive within this many seconds of its headers: 408 "
                    "otherwise (2 GiB in an hour is 0.6 MB/s)")
    keep_alive_timeout_s: int = Field(
        default=5, ge=1,
        description="idle keep-alive connections are closed after this many seconds (uvicorn "
                    "timeout_keep_alive); read by the launcher (python -m app.server: "
                    "scripts/serve.sh and the container entrypoint), not by the app")
    header_timeout_s: float = Field(
        default=10.0, gt=0, allow_inf_nan=False,
        description="a connection whose request headers are not complete within this many "
                    "seconds of its opening (or of the first byte of its next request after "
                    "a response) is closed; applied by the launcher (python -m app.server)")
    max_pending_connections: int = Field(
        default=512, ge=1,
        description="most connections waiting for request headers (new, or idle between "
                    "keep-alive requests): beyond it the oldest of them is closed; applied "
                    "by the launcher (python -m app.server)")
    malloc_arena_max: int = Field(
        default=2, ge=0,
        description="at most this many glibc malloc arenas (mallopt M_ARENA_MAX at start-up; "
                    "0 = glibc's default of 8 per core; an explicit MALLOC_ARENA_MAX "
                    "environment variable wins): one arena per worker thread kept the peak "
                    "of every thread's buffers and RSS grew by half over a 3-minute soak "
                    "(app/memory.py)")
    idle_trim_s: float = Field(
        default=2.0, ge=0, allow_inf_nan=False,
        description="every this many seconds, if localizations ended since the last look and "
                    "none is admitted, return the freed heap to the OS (malloc_trim); 0 = off")
    # Serving replicas (docker-compose.yml): several processes serve the maps of one models
    # dir, which one builder writes (docs/deploy.md, app/registry.py refresh).
    role: Literal["all", "replica"] = Field(
        default="all",
        description="'all': serve and build maps (POST/DELETE /maps; writes the job database "
                    "and uploads in models_dir); 'replica': serve only and never write to "
                    "models_dir (it may be a read-only volume): POST and DELETE /maps answer "
                    "403 (code 'read_only'), job records are kept in memory, and new maps "
                    "arrive through the map poller")
    map_poll_s: float = Field(
        default=5.0, ge=0, le=3600, allow_inf_nan=False,
        description="every this many seconds, look for map directories added, changed (a new "
                    "version in map.json) or removed in models_dir and load, swap in or drop "
                    "them without a restart; 0 = off (maps change only through this "
                    "process's own jobs)")

    @field_validator("default_map")
    @classmethod
    def _map_id(cls, v: str) -> str:
        if not MAP_ID_RE.fullmatch(v):
            raise ValueError("default_map must be a map id ([a-z0-9][a-z0-9_-]{0,63})")
        return v

    @field_validator("api_key")
    @classmethod
    def _empty_key_is_none(cls, v: SecretStr | None) -> SecretStr | None:
        return v if v is not None and v.get_secret_value() else None

    @field_validator("client_keys")
    @classmethod
    def _client_keys(cls, v: SecretStr | None) -> SecretStr | None:
        if v is None or not v.get_secret_value().strip():
            return None
        from app.clients import parse_client_keys

        parse_client_keys(v.get_secret_value())  # ValueError in words
        return v

    @field_validator("build_jobs")
    @classmethod
    def _jobs(cls, v: int) -> int:
        from core.parallel import check_jobs

        check_jobs(v)  # InvalidInputError is a ValueError
        return v

    @field_validator("dask_scheduler")
    @classmethod
    def _scheduler(cls, v: str | None) -> str | None:
        from core.parallel import check_scheduler

        return check_scheduler(v)

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        v = v.upper()
        if v not in ("CRITICAL", "ERROR", "WARNING", "INFO", "DEBUG"):
            raise ValueError("log_level must be one of debug, info, warning, error, critical")
        return v


def cors_origins(settings: Settings) -> list[str]:
    """The allowed CORS origins of ``settings.cors_origins``, in order, without blanks."""
    return [o.strip().rstrip("/") for o in settings.cors_origins.split(",") if o.strip()]
