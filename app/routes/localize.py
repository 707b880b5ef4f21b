"""POST /localize: one photo + intrinsics (or its EXIF focal length) -> 6-DOF camera pose."""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Callable, Coroutine
from typing import TYPE_CHECKING, Annotated, Any, Literal

from fastapi import APIRouter, Depends, File, Form, Query, Request, Response, UploadFile
from fastapi.routing import APIRoute

from app.auth import OPTIONAL_CLIENT, require_client
from app.errors import ConflictError, InvalidFieldError, PayloadTooLargeError
from app.imaging import inspect
from app.limiter import Admission
from app.routes.common import MAP_ID_PATTERN, checked_map_id, error_responses, not_null
from app.schemas import LocalizeResponse, Timings
from app.state import AppState, get_state
from core.errors import InvalidInputError
from core.io.exif import read_exif
from core.io.scenes import decode_image
from core.map.mapio import Map
from core.pose.prior import PosePrior
from core.query.intrinsics import (
    Intrinsics,
    Mode,
    check_pairs,
    parse_distortion,
    resolve_query_camera,
)
from core.query.multimap import MultiMapResult, localize_in_maps

if TYPE_CHECKING:
    from core.query.localize import LocalizationResult

# the request's limiter place, taken by AdmittedRoute before the body is read
ADMISSION_SCOPE_KEY = "scanloc.admission"


class AdmittedRoute(APIRoute):
    """A route whose request takes its limiter place (``ConcurrencyLimiter.admit``) before
    FastAPI reads and parses the body (which it does before any dependency runs): when the
    limiter is full the 503 goes out after the headers alone, without the upload being parsed
    on the event loop in competition with the admitted requests. The place is given back when
    the request ends without localizing (4xx, 408), else by the localization."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def admitted(request: Request) -> Response:
            admission = get_state(request).limiter.admit()  # 503 here when full
            request.scope[ADMISSION_SCOPE_KEY] = admission
            try:
                return await handler(request)
            finally:
                admission.close()  # a no-op once the localization took it over

        return admitted


router = APIRouter(tags=["localize"], route_class=AdmittedRoute)
# the form fields of POST /localize that take one value (map_id may repeat: several maps)
FORM_FIELDS = ("fx", "fy", "cx", "cy", "dist", "intrinsics", "width", "height",
               "min_confidence", "prior", "render")

Focal = Annotated[float | None, Form(
    gt=0, allow_inf_nan=False, json_schema_extra=not_null,
    description="focal length, pixels of the image as sent, within 0.05 to 50 times its "
                "longer side and fx / fy within a factor 2 (422 otherwise); fx and fy together, "
                "or neither for the JPEG's EXIF focal length (FocalLengthIn35mmFilm, or "
                "FocalLength with FocalPlaneXResolution; 422 when it has none)")]
Size = Annotated[int | None, Form(gt=0, description="if given, must equal the decoded image's",
                                  json_schema_extra=not_null)]
# -0.5 <= c <= size - 0.5 (the image's edges; pixel centres at integers), checked after decoding
def _principal_schema(schema: dict[str, Any]) -> None:
    not_null(schema)
    schema["minimum"] = -0.5


Principal = Annotated[float | None, Form(
    allow_inf_nan=False, json_schema_extra=_principal_schema,
    description="principal point, pixels: within [-0.5, size - 0.5] of the decoded image "
                "(422 otherwise); cx and cy together, or neither for the image centre "
                "((size - 1) / 2)")]
_NUM = r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]{1,2})?"
# 4 or 5 numbers, separated by commas and / or spaces (or empty: omitted)
DIST_PATTERN = rf"^\s*$|^\s*{_NUM}(?:\s*[,\s]\s*{_NUM}){{3,4}}\s*$"
DistForm = Annotated[str | None, Form(
    max_length=200, pattern=DIST_PATTERN, json_schema_extra=not_null,
    description="OpenCV lens distortion coefficients 'k1,k2,p1,p2[,k3]' (4 or 5 numbers, "
                "normalised image coordinates): the keypoints are undistorted before matching "
                "(omitted: an undistorted pinhole photo)")]
# the empty string is the default map, as an omitted field
_OPTIONAL_MAP_ID = f"^$|{MAP_ID_PATTERN}"
# most map_id fields one request may give: each map is localized in turn, within the one
# request deadline
MAX_MAPS = 8


def _map_ids_schema(schema: dict[str, Any]) -> None:
    """Form field map_id, repeatable: one id each, or an empty string (the default map)."""
    schema.pop("anyOf", None)
    schema.update({"type": "array", "maxItems": MAX_MAPS,
                   "items": {"type": "string", "pattern": _OPTIONAL_MAP_ID}})


def _intrinsics_schema(schema: dict[str, Any]) -> None:
    """Form field intrinsics: one of the modes, or an empty string (the default), as a form
    sends an unset field (FastAPI reads an empty part as absent)."""
    not_null(schema)
    schema["enum"] = [*schema["enum"], ""]


IntrinsicsForm = Annotated[Literal["exact", "approximate", "unknown"] | None, Form(
    json_schema_extra=_intrinsics_schema,
    description="how far to trust the intrinsics: 'exact' (used as sent; a focal length the "
                "matches contradict gives success false and a warning), 'approximate' (the "
                "focal length and radial k1 are estimated with the pose, regularised towards "
                "the sent or EXIF focal), 'unknown' (estimated from the matches alone; fx, fy "
                "are not needed). Default: exact when fx, fy are sent, approximate when they "
                "come from the EXIF, unknown otherwise (also for an empty value). The "
                "response's intrinsics give the estimate (source 'estimated') and its "
                "focal_sigma_px")]
MinConfidence = Annotated[float | None, Form(
    ge=0.0, le=1.0, allow_inf_nan=False, json_schema_extra=not_null,
    description="confidence a pose needs to be a success (default: the map's "
                "success_threshold)")]
PriorForm = Annotated[str | None, Form(
    max_length=2000, json_schema_extra=not_null,
    description='pose prior, a JSON object: {"position": [x, y, z], "radius_m": r} (metres, '
                'map frame) and/or {"rotation_wxyz": [w, x, y, z], "rotation_tolerance_deg": '
                'd} (cam_from_world) and/or {"gravity_cam": [..], "gravity_world": [..], '
                '"gravity_tolerance_deg": d}; or the pose as an answer gives it: '
                '{"world_from_cam": {"position": [..], "quaternion_xyzw": [..]}, "radius_m": '
                'r, "rotation_tolerance_deg": d}; matches and poses outside it are dropped, and '
                'an image that contradicts it gets success false (422 for an invalid prior)')]


def parse_prior(text: str | None) -> PosePrior | None:
    """The ``prior`` form field as a PosePrior (None when absent or empty); 422 otherwise."""
    if text is None or not text.strip():
        return None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InvalidFieldError(f"prior is not valid JSON: {e.msg} at character {e.pos}",
                                field="prior") from e
    except RecursionError as e:
        raise InvalidFieldError("prior is nested too deeply to be a prior (a flat JSON object "
                                "of numbers and lists of numbers)", field="prior") from e
    if not isinstance(doc, dict):
        raise InvalidFieldError("prior must be a JSON object", field="prior")
    try:
        return PosePrior.from_mapping(doc)
    except InvalidInputError as e:
        raise InvalidFieldError(e.message, field=e.details.get("field", "prior")) from e


RENDER_JPEG_QUALITY = 85
RenderQuery = Annotated[bool, Query(
    description="also draw the localization (the photo, the map's cloud rendered from the "
                "estimated pose, the inliers joined to their reprojections; as `scanloc "
                "visualize`) and return it as a base64 PNG in render_png. For looking, not "
                "for the hot path: it adds ~0.3-0.5 s. 409 (code no_preview) for a map built "
                "without a preview cloud")]
RenderFormatQuery = Annotated[Literal["png", "jpeg"], Query(
    description="the picture's encoding with render=true: 'png' (render_png, lossless, about "
                "1-2 MB of base64 for a VGA photo) or 'jpeg' (render_jpeg, quality "
                f"{RENDER_JPEG_QUALITY}, about a tenth of that)")]
RenderForm = Annotated[bool | None, Form(
    alias="render", json_schema_extra=not_null,
    description="the render query parameter as a form field (either asks for the picture)")]
MapIdForm = Annotated[list[str] | None, Form(
    description="map to localize in (the default map if omitted or empty); "
                "[a-z0-9][a-z0-9_-]{0,63}. Several maps (repeat the field, at most 8): the "
                "photo is localized in each and the response is the best-supported answer (a "
                "success before a failure, then the higher confidence, then more inliers), "
                "with the map it came from in map_id and every map's answer in attempts",
    json_schema_extra=_map_ids_schema)]
# multipart encoding: the image part must be a JPEG or PNG file (415 otherwise)
_IMAGE_ENCODING = {"requestBody": {"content": {"multipart/form-data": {
    "encoding": {"image": {"contentType": "image/jpeg, image/png"}}}}}}

_STAGES = ("features2d", "candidates", "matcher", "pose", "refine", "confidence")


def resolve_maps(state: AppState, fields: list[str] | None) -> list[Map]:
    """The maps the (repeatable) ``map_id`` form field names, each once, in order; the
    default map for none or an empty field. 400 for a malformed id, 404 for an unknown map,
    422 for more than MAX_MAPS fields."""
    fields = fields or [""]
    if len(fields) > MAX_MAPS:
        raise InvalidFieldError(f"{len(fields)} map_id fields; at most {MAX_MAPS} per request",
                                field="map_id", given=len(fields), limit=MAX_MAPS)
    ids: list[str] = []
    for field in fields:
        mid = checked_map_id(field or state.settings.default_map)
        if mid not in ids:
            ids.append(mid)
    return [state.registry.get(i) for i in ids]


def _check_previews(maps: list[Map]) -> None:
    """409 unless every map holds a preview cloud (core.map.preview) to render from."""
    for m in maps:
        if "preview.npz" not in (m.meta.get("files") or {}):
            raise ConflictError(f"map {m.map_id!r} was built without a preview cloud, so "
                                "render=true has nothing to draw: rebuild the map",
                                code="no_preview", map_id=m.map_id)


def _render(state: AppState, m: Map, img: Any, intr: Intrinsics, res: LocalizationResult,
            distortion: Any, fmt: str = "png") -> str:
    """The base64 PNG (``fmt`` "png") or JPEG ("jpeg") of ``res`` on map ``m``
    (core.eval.visualize), from the map's preview."""
    from core.eval.visualize import render_localization
    from core.map.mapio import load_preview

    cloud = load_preview(state.registry.models_dir / m.map_id)
    if cloud is None:  # replaced by a map without one since the request started
        raise ConflictError(f"map {m.map_id!r} holds no preview cloud", code="no_preview",
                            map_id=m.map_id)
    view = render_localization(cloud, img, intr.camera, res, distortion=distortion)
    data = view.jpeg(RENDER_JPEG_QUALITY) if fmt == "jpeg" else view.png
    return base64.b64encode(data).decode("ascii")


def _response(m: Map, res: LocalizationResult, timings: dict[str, float],
              intrinsics: Intrinsics | None = None,
              attempts: list[dict[str, Any]] | None = None,
              render_png: str | None = None, mode: Mode | None = None,
              render_jpeg: str | None = None) -> LocalizeResponse:
    """The result's one JSON shape (core.query.localize.LocalizationResult.to_dict), with the map,
    the intrinsics used (estimated ones where the pose estimated them), the service's own
    stage timings (queue and decode included) and every map's answer."""
    doc = res.to_dict()
    used = doc.pop("estimated_intrinsics", None)
    if intrinsics is not None:
        used = (intrinsics.to_dict() if used is None else used | {"given": intrinsics.to_dict()}
                ) | {"mode": mode}
    doc |= {"map_id": m.map_id, "map_version": m.version, "timings_ms": Timings(**timings),
            "intrinsics": used, "attempts": attempts, "render_png": render_png,
            "render_jpeg": render_jpeg}
    if not doc["success"]:
        doc["reason"] = doc["reason"] or "no valid pose"
    return LocalizeResponse(**doc)


@router.post("/localize", response_model=LocalizeResponse,
             openapi_extra=_IMAGE_ENCODING | OPTIONAL_CLIENT,
             dependencies=[Depends(require_client)],
             responses=error_responses(400, 401, 403, 404, 408, 409, 413, 415, 422, 429, 503,
                                       504))
async def localize(
    request: Request,
    state: Annotated[AppState, Depends(get_state)],
    image: Annotated[UploadFile, File(description="the query photo, JPEG or PNG")],
    fx: Focal = None, fy: Focal = None, cx: Principal = None, cy: Principal = None,
    dist: DistForm = None,
    intrinsics: IntrinsicsForm = None,
    map_id: MapIdForm = None,
    width: Size = None, height: Size = None,
    min_confidence: MinConfidence = None, prior: PriorForm = None,
    render: RenderQuery = False,
    render_format: RenderFormatQuery = "png",
    render_field: RenderForm = None,
) -> LocalizeResponse:
    """Localize one photo with pinhole intrinsics (pixel centres at integer coordinates,
    OpenCV) and optionally OpenCV distortion coefficients ``dist``. Without fx, fy the
    focal length comes from the JPEG's EXIF (a 422 that says what to send when it has none);
    the response's ``intrinsics`` gives the ones used and their source. A photo that cannot be
    localized gets 200 with ``success: false`` and a ``reason``. The pose is
    ``cam_from_world`` (x_cam = R x_world + t) with OpenCV camera axes;
    ``arkit_world_from_camera`` gives the same pose in the ARKit/ARCore convention.
    The photo is decoded as displayed (a JPEG's EXIF orientation is applied), and the
    intrinsics, width and height refer to that image. The upload must arrive within
    ``SCANLOC_BODY_TIMEOUT_S`` (408) and the localization, queue wait included, finish within
    ``SCANLOC_REQUEST_TIMEOUT_S`` (504)."""
    form = await request.form()  # parsed already (cached): count the parts FastAPI chose from
    for name in ("image", *FORM_FIELDS):
        if len(form.getlist(name)) > 1:
            raise InvalidFieldError(f"the form holds {len(form.getlist(name))} {name!r} parts: "
                                    "send each field once", field=name)
    limit = state.settings.max_image_bytes
    data = await image.read(limit + 1)
    if len(data) > limit:
        raise PayloadTooLargeError(f"image is larger than the limit of {limit} bytes",
                                   max_bytes=limit)
    info = inspect(data, state.settings.max_image_pixels)
    try:
        check_pairs(fx, fy, cx, cy)
        distortion = parse_distortion(dist)
    except InvalidInputError as e:
        raise InvalidFieldError(e.message, field=e.details.get("field")) from e
    exif = read_exif(data) if fx is None else None
    pose_prior = parse_prior(prior)
    overrides = None if min_confidence is None else {
        "localize": {"min_confidence": min_confidence}}
    maps = resolve_maps(state, map_id)
    render = render or bool(render_field)
    if render:
        _check_previews(maps)
    t_submit = time.perf_counter()
    timings: dict[str, float] = {}
    used: list[tuple[Intrinsics, Mode]] = []
    drawn: list[str] = []

    def work() -> MultiMapResult:
        t0 = time.perf_counter()
        timings["queue"] = (t0 - t_submit) * 1e3
        img = decode_image(data)
        h, w = img.shape[:2]
        # EXIF orientation turned the stored pixels: say so, it is the likely cause of a mismatch
        turned = ("" if (w, h) == (info.width, info.height) else
                  f" (the JPEG's EXIF orientation turns its stored {info.width}x{info.height} "
                  f"pixels into the displayed {w}x{h}; give the displayed image's intrinsics)")
        for name, given, actual in (("width", width, w), ("height", height, h)):
            if given is not None and given != actual:
                raise InvalidFieldError(
                    f"{name} {given} differs from the decoded image's {name} {actual}{turned}",
                    field=name, given=given, actual=actual)
        for name, c, size in (("cx", cx, w), ("cy", cy, h)):
            if c is not None and not -0.5 <= c <= size - 0.5:
                raise InvalidFieldError(
                    f"{name} {c} lies outside the decoded {w}x{h} image{turned}",
                    field=name, given=c, actual=size)
        try:
            intr, mode = resolve_query_camera(w, h, fx, fy, cx, cy, exif, distortion,
                                              intrinsics)
        except InvalidInputError as e:
            raise InvalidFieldError(e.message, field=e.details.get("field")) from e
        used.append((intr, mode))
        timings["decode"] = (time.perf_counter() - t0) * 1e3
        extra: dict[str, Any] = {} if distortion is None else {"distortion": distortion}
        if mode != "exact":  # a stand-in localizer (tests) need not know the option
            extra["intrinsics"] = mode
        got = localize_in_maps(maps, img, intr.camera, state.localize, overrides=overrides,
                               prior=pose_prior, **extra)
        # summed over the maps: the time this request spent in each stage
        timings.update({k: sum(float(r.timings_ms.get(k, 0.0)) for r in got.results)
                        for k in _STAGES})
        timings["total"] = (time.perf_counter() - t0) * 1e3
        if render:
            t1 = time.perf_counter()
            drawn.append(_render(state, maps[got.chosen], img, intr, got.result, distortion,
                                 render_format))
            timings["render"] = (time.perf_counter() - t1) * 1e3
        return got

    admission = request.scope.get(ADMISSION_SCOPE_KEY)
    got = await state.limiter.run(work, timeout=state.settings.request_timeout_s,
                                  admission=admission if isinstance(admission, Admission)
                                  else None)
    picture = drawn[0] if drawn else None
    jpeg = render_format == "jpeg"
    out = _response(maps[got.chosen], got.result, timings, used[0][0] if used else None,
                    [a.to_dict() for a in got.attempts()], None if jpeg else picture,
                    used[0][1] if used else None, picture if jpeg else None)
    state.metrics.localizations.labels("success" if out.success else "failure").inc()
    state.metrics.observe_stages(timings)
    return out
