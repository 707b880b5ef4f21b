"""Maps: build them in the background (POST /maps, admin), list and inspect them (everyone;
admins see build statistics and failed maps), delete them (admin)."""

from __future__ import annotations

import json
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, Depends, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from app.auth import OPTIONAL_ADMIN, is_admin, require_admin
from app.buildproc import Unpack
from app.errors import (
    ConflictError,
    ForbiddenError,
    PayloadTooLargeError,
    UnsupportedMediaTypeError,
)
from app.jobs import BuildRequest, JobSource
from app.routes.common import MapIdPath, checked_map_id, error_responses
from app.routes.jobs import job_info
from app.schemas import (
    Bounds,
    CreateMapRequest,
    FailedMap,
    JobInfo,
    MapInfo,
    MapList,
    TradeoffPoint,
)
from app.settings import Settings
from app.state import AppState, get_state, iso
from core.build.presets import STAGE_DEFAULTS, build_config
from core.errors import InvalidInputError, SceneFormatError
from core.io.archive import NOT_AN_ARCHIVE, archive_kind
from core.io.archive import Limits as ArchiveLimits
from core.map.mapio import Map

router = APIRouter(tags=["admin"], dependencies=[Depends(require_admin)])
public = APIRouter(tags=["maps"])  # map discovery: open, admins see more
State = Annotated[AppState, Depends(get_state)]

def _create_body() -> dict[str, Any]:
    """POST /maps' request body: as strict as _submit (the model, the map id pattern, the
    config keys, exactly one of `archive` and `scene_path`)."""
    model = CreateMapRequest.model_json_schema()
    props = model["properties"]
    # JSON can only name a server-side scene: scene_path is required there (400 otherwise)
    json_schema = model | {"required": ["map_id", "scene_path"], "properties": props | {
        "scene_path": {k: v for k, v in props["scene_path"].items() if k != "anyOf"}
        | {"type": "string"}}}
    multipart = {
        "type": "object", "required": ["map_id"], "additionalProperties": False,
        "properties": {
            "map_id": props["map_id"],
            "preset": props["preset"],
            "config": props["config"]["anyOf"][0]
            | {"description": "JSON object of config overrides (a JSON part)"},
            "scene_path": json_schema["properties"]["scene_path"],
            "archive": {"type": "string", "format": "binary",
                        "description": "tar, tar.gz/.bz2/.xz or zip of a scene directory"},
        },
        # exactly one scene source (400 otherwise)
        "oneOf": [{"required": ["archive"]}, {"required": ["scene_path"]}],
    }
    return {"requestBody": {"required": True, "content": {
        "application/json": {"schema": json_schema},
        "multipart/form-data": {"schema": multipart, "encoding": {
            "config": {"contentType": "application/json"},
            "archive": {"contentType": "application/x-tar, application/gzip, "
                                       "application/x-bzip2, application/x-xz, "
                                       "application/zip"}}},
    }}}


_CREATE_BODY = _create_body()


def _tradeoff(m: Map) -> list[TradeoffPoint] | None:
    curve = None if m.calibration is None else m.calibration.tradeoff()
    return None if curve is None else [TradeoffPoint.model_validate(p) for p in curve]


def map_info(m: Map, default_map: str, admin: bool = True) -> MapInfo:
    """A map's description; build statistics only for admins."""
    meta = m.meta
    stats: dict[str, Any] | None = None
    if admin:
        stats = dict(meta.get("stats") or {})
        scene = meta.get("scene") or {}
        stats.update({k: scene[k] for k in ("n_train_images", "n_points") if k in scene})
    created = meta.get("created_at")
    # in the scan's own frame, as the poses (georeferenced maps store xyz minus their origin)
    bounds = (Bounds(min=(m.xyz.min(axis=0) + m.origin).tolist(),
                     max=(m.xyz.max(axis=0) + m.origin).tolist()) if len(m.xyz) else None)
    return MapInfo(id=m.map_id, version=m.version, preset=meta.get("preset"),
                   n_keypoints3d=m.n_keypoints, default=m.map_id == default_map, stats=stats,
                   created_at=iso(float(created)) if isinstance(created, int | float) else None,
                   bounds=bounds,
                   confidence_model="calibrated" if m.calibration is not None else "heuristic",
                   success_threshold=(None if m.calibration is None
                                      else m.calibration.success_threshold),
                   success_tradeoff=_tradeoff(m))


def _require_builder(state: AppState) -> None:
    """403 (code 'read_only') on a read-only replica: it never writes to models_dir."""
    if state.settings.role == "replica":
        raise ForbiddenError("this server is a read-only replica (SCANLOC_ROLE=replica): build "
                             "and delete maps on the builder; the replicas pick its maps up",
                             code="read_only")


def _validation_error(e: ValidationError) -> RequestValidationError:
    return RequestValidationError(
        [{"loc": ("body", *err["loc"]), "msg": err["msg"], "type": err["type"]}
         for err in e.errors()])


def _scene_under_root(settings: Settings, scene_path: str) -> Path:
    if settings.scene_root is None:
        raise ForbiddenError("scene_path is disabled on this server (SCANLOC_SCENE_ROOT is "
                             "not set): upload an archive instead", code="scene_path_disabled")
    if "\x00" in scene_path:  # Path.resolve and every OS call refuse it (ValueError)
        raise InvalidInputError("scene_path must not contain a NUL byte", field="scene_path")
    root = settings.scene_root.resolve()
    try:
        p = (root / scene_path).resolve()
    except (OSError, ValueError, RuntimeError) as e:  # a symlink loop, a name too long...
        # (not the exception's text in the response: it names absolute server paths)
        raise InvalidInputError(f"scene_path {scene_path!r} cannot be resolved "
                                f"({type(e).__name__})", field="scene_path") from e
    if not p.is_relative_to(root):
        raise InvalidInputError("scene_path must lie under the server's scene root",
                                field="scene_path")
    if not p.is_dir():
        raise InvalidInputError(f"scene_path {scene_path!r} is not a directory",
                                field="scene_path")
    return p


def _check_scene(scene_dir: Path) -> None:
    from core.io.scenes import read_scene

    if not read_scene(scene_dir).split("train"):
        raise SceneFormatError("the scene has no images in the 'train' split")


def _store_upload(upload: UploadFile, dest: Path, settings: Settings) -> Unpack:
    """The uploaded archive, sniffed (415 unless its first bytes are a tar, compressed tar or
    zip) and copied to ``dest``/upload; the job's build process unpacks it (nothing of it is
    parsed here)."""
    head = upload.file.read(512)
    upload.file.seek(0)
    if archive_kind(head) is None:
        raise UnsupportedMediaTypeError(NOT_AN_ARCHIVE)
    dest.mkdir(parents=True)
    try:
        with open(dest / "upload", "wb") as f:
            shutil.copyfileobj(upload.file, f, 1 << 20)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return Unpack(dest / "upload", dest / "scene",
                  ArchiveLimits(settings.max_unpacked_bytes, settings.max_archive_files))


def _json_type(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int | float):
        return "a number"
    return "a string" if isinstance(v, str) else "an array"


def integral(value: Any) -> Any:
    """``value`` (parsed JSON) with every float of integral value as an int: JSON Schema's
    ``integer`` includes 32.0, and the options' checks take ints (a schema-valid
    ``"min_image_side": 32.0`` was a 400)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, dict):
        return {k: integral(v) for k, v in value.items()}
    if isinstance(value, list):
        return [integral(v) for v in value]
    return value


def _check_sections(config: Mapping[str, Any], defaults: Mapping[str, Any],
                    where: str = "config") -> None:
    """400 for a non-object where the defaults hold a section of options (merge_config would
    replace the whole section with it: the job, or localize's config check, would fail on it
    later; issue 12: ``{"localize": 5}`` was a 500). Unknown keys are build_config's."""
    for key, value in config.items():
        section = defaults.get(key)
        if isinstance(section, Mapping):
            if not isinstance(value, Mapping):
                raise InvalidInputError(
                    f"{where}.{key} must be a JSON object of options (known: "
                    f"{sorted(section)}), got {_json_type(value)}", field=f"{where}.{key}")
            _check_sections(value, section, f"{where}.{key}")


async def _submit(state: AppState, raw: dict[str, Any], upload: UploadFile | None) -> JobInfo:
    try:
        req = CreateMapRequest.model_validate(raw)
    except ValidationError as e:
        raise _validation_error(e) from e
    map_id = checked_map_id(req.map_id)
    if req.config is not None:
        config: dict[str, Any] = integral(req.config)
        req = req.model_copy(update={"config": config})
        _check_sections(config, STAGE_DEFAULTS)
    build_config(req.preset, req.config)  # unknown preset keys -> 400 now, not a failed job
    if (upload is None) == (req.scene_path is None):
        raise InvalidInputError("give exactly one of an `archive` upload or `scene_path`",
                                fields=["archive", "scene_path"])
    state.jobs.ensure_idle(map_id)  # before storing; submit() checks again, atomically
    settings = state.settings
    cleanup: Path | None = None
    unpack: Unpack | None = None
    source: JobSource
    if upload is not None:
        if upload.size is not None and upload.size > settings.max_upload_bytes:
            raise PayloadTooLargeError(f"archive is larger than {settings.max_upload_bytes} bytes",
                                       max_bytes=settings.max_upload_bytes)
        cleanup = settings.models_dir / ".uploads" / uuid.uuid4().hex
        unpack = await anyio.to_thread.run_sync(_store_upload, upload, cleanup, settings)
        scene = unpack.dest
        source = "upload"
    else:
        assert req.scene_path is not None
        scene = _scene_under_root(settings, req.scene_path)
        await anyio.to_thread.run_sync(_check_scene, scene)
        source = "scene_path"
    job = state.jobs.submit(BuildRequest(map_id, req.preset, req.config, scene, source, cleanup,
                                         unpack))
    return job_info(job, state.jobs.store)


# the map exists once its job has succeeded; what POST /maps creates at once is the job
Responses = dict[int | str, dict[str, Any]]
_JOB_LINK: Responses = {202: {
    "description": "the build job (also in the Location header)",
    "links": {"GetJob": {"operationId": "get_job",
                         "parameters": {"job_id": "$response.body#/id"},
                         "description": "poll the job: the map is served once it has succeeded"},
              "CancelJob": {"operationId": "cancel_job",
                            "parameters": {"job_id": "$response.body#/id"},
                            "description": "cancel the build (the map served before stays)"}}}}
_DEFAULT_MAP_LINKS: Responses = {200: {"links": {
    f"{name}DefaultMap": {"operationId": op,
                          "parameters": {"map_id": "$response.body#/default_map"}}
    for name, op in (("Get", "get_map"),
                     ("Delete", "delete_map"))}}}


@router.post("/maps", status_code=202, response_model=JobInfo, openapi_extra=_CREATE_BODY,
             responses=_JOB_LINK | error_responses(400, 401, 403, 408, 409, 413, 415,
                                                   422))
async def create_map(request: Request, response: Response, state: State) -> JobInfo:
    """Start building map ``map_id`` from a scene (SCENE_FORMAT: cloud.ply, cameras.json,
    images/) in the background: 202 with the job (poll GET /jobs/{id}). The scene comes as an
    uploaded ``archive`` (multipart) or as ``scene_path`` under the server's scene root (JSON
    or multipart). When the job succeeds the map is served at once (an existing map of that
    id is replaced atomically); when it fails, the map served before stays. A read-only
    replica (SCANLOC_ROLE=replica) answers 403 (code 'read_only')."""
    _require_builder(state)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json":
        try:
            raw = json.loads(await _small_body(request))
        except ValueError as e:
            raise InvalidInputError(f"request body is not valid JSON: {e}") from e
        except RecursionError as e:
            raise InvalidInputError("request body is nested too deeply to be a map request "
                                    "(a JSON object with map_id, preset, config, ...)") from e
        if not isinstance(raw, dict):
            raise InvalidInputError("request body must be a JSON object")
        info = await _submit(state, raw, None)
    elif ctype in ("multipart/form-data", "application/x-www-form-urlencoded"):
        async with request.form(max_files=1, max_fields=16) as form:
            fields: dict[str, Any] = {}
            upload = None
            for k, v in form.multi_items():
                if isinstance(v, UploadFile) and k == "archive":
                    upload = v
                elif isinstance(v, UploadFile):
                    raise InvalidInputError(f"unexpected file field {k!r}", field=k)
                else:
                    fields[k] = v
            if "archive" in fields:
                raise InvalidInputError("archive must be a file upload (curl -F archive=@FILE)",
                                        field="archive")
            if fields.get("config"):
                try:
                    fields["config"] = json.loads(fields["config"])
                except ValueError as e:
                    raise InvalidInputError(f"config is not valid JSON: {e}",
                                            field="config") from e
                except RecursionError as e:
                    raise InvalidInputError("config is nested too deeply to be a config (an "
                                            "object of stages and their options)",
                                            field="config") from e
            else:
                fields.pop("config", None)
            info = await _submit(state, fields, upload)
    else:
        raise UnsupportedMediaTypeError(
            "POST /maps takes application/json or multipart/form-data (or a urlencoded form)")
    response.headers["Location"] = f"/jobs/{info.id}"
    return info


MAX_JSON_BODY_BYTES = 1024 * 1024  # a map request is map_id, preset, config, scene_path


async def _small_body(request: Request) -> bytes:
    """The request body, refused (413) past MAX_JSON_BODY_BYTES while it streams in (a JSON
    map request is a few KB; archives come as multipart, streamed to disk)."""
    chunks, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > MAX_JSON_BODY_BYTES:
            raise PayloadTooLargeError(f"a JSON map request is at most {MAX_JSON_BODY_BYTES} "
                                       "bytes (send a scene archive as multipart/form-data)",
                                       max_bytes=MAX_JSON_BODY_BYTES)
        chunks.append(chunk)
    return b"".join(chunks)


@public.get("/maps", response_model=MapList, openapi_extra=OPTIONAL_ADMIN,
            responses=_DEFAULT_MAP_LINKS | error_responses(403))
async def list_maps(state: State, admin: Annotated[bool, Depends(is_admin)]) -> MapList:
    """Every loaded map, open to every client (id, version, extent, keypoints, creation time,
    confidence model); with the admin key also their build statistics and the map
    directories that failed to load (with the reason; server paths stay in the log)."""
    default = state.settings.default_map
    maps = [map_info(m, default, admin) for _, m in sorted(state.registry.snapshot().items())]
    failed = ([FailedMap(id=k, reason=v) for k, v in sorted(state.registry.failed.items())]
              if admin else None)
    return MapList(default_map=default, maps=maps, failed=failed)


@public.get("/maps/{map_id}", response_model=MapInfo, openapi_extra=OPTIONAL_ADMIN,
            responses=error_responses(400, 403, 404, 422))
async def get_map(map_id: MapIdPath, state: State,
                  admin: Annotated[bool, Depends(is_admin)]) -> MapInfo:
    """One map, as in GET /maps (build statistics with the admin key)."""
    return map_info(state.registry.get(checked_map_id(map_id)), state.settings.default_map,
                    admin)


@router.delete("/maps/{map_id}", status_code=204, response_class=Response,
               responses=error_responses(400, 401, 403, 404, 409, 422))
async def delete_map(map_id: MapIdPath, state: State, force: bool = False) -> Response:
    """Stop serving a map and delete its files. The default map is only deleted with
    ``force=true`` (readiness then fails until a map of that id is built again); a map with a
    job in progress cannot be deleted (409); a read-only replica answers 403 (code
    'read_only')."""
    _require_builder(state)
    map_id = checked_map_id(map_id)
    if map_id == state.settings.default_map and not force:
        raise ConflictError(f"{map_id!r} is the default map: pass force=true to delete it",
                            code="default_map", map_id=map_id)
    state.jobs.ensure_idle(map_id)
    await anyio.to_thread.run_sync(state.registry.delete, map_id)
    return Response(status_code=204)
