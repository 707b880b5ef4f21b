"""HTTP-only errors and the single JSON error shape.

Every error response has the body ``{"error": {"code", "message", "details"}}``: core's
``ScanlocError`` family (with its ``code`` and ``status``), the app's ``AppError`` subclasses,
FastAPI's request validation errors, Starlette's HTTP exceptions and, as a last resort, any
unexpected exception (500, code ``internal``, logged with its traceback).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from core.errors import ScanlocError

log = logging.getLogger(__name__)


class AppError(ScanlocError):
    """An error that only exists at the HTTP layer; ``headers`` go on the response."""

    code = "bad_request"
    status = 400

    def __init__(self, message: str, headers: dict[str, str] | None = None,
                 code: str | None = None, **details: object) -> None:
        super().__init__(message, **details)
        self.headers = headers or {}
        if code is not None:
            self.code = code


class UnauthorizedError(AppError):
    code = "unauthorized"
    status = 401


class ForbiddenError(AppError):
    code = "forbidden"
    status = 403


class JobNotFoundError(AppError):
    code = "job_not_found"
    status = 404


class ConflictError(AppError):
    code = "conflict"
    status = 409


class PayloadTooLargeError(AppError):
    code = "payload_too_large"
    status = 413


class UnsupportedMediaTypeError(AppError):
    code = "unsupported_media_type"
    status = 415


class InvalidFieldError(AppError):
    """A well-formed request whose field value is unusable (e.g. width differs from the image)."""

    code = "invalid_field"
    status = 422


class RequestTimeoutError(AppError):
    """The request body did not arrive within its deadline, or arrived below the minimum
    rate (app/bodyguard.py)."""

    code = "request_timeout"
    status = 408


class OverloadedError(AppError):
    code = "overloaded"
    status = 503


class DeadlineExceededError(AppError):
    """The localization did not finish within ``request_timeout_s`` (queue wait included)."""

    code = "timeout"
    status = 504


class NotReadyError(AppError):
    code = "not_ready"
    status = 503


# every error ``code`` the service answers, with its meaning (the OpenAPI enum; a test checks
# that each code the sources can emit is listed)
ERROR_CODES: dict[str, str] = {
    "bad_request": "malformed request (400)",
    "invalid_input": "a value that cannot be used, e.g. a malformed map id or config (400)",
    "invalid_image": "the upload is not a decodable JPEG or PNG (400)",
    "invalid_scene": "the scene directory or archive does not follow the scene format (400)",
    "build_failed": "a map build's process ended without a map: a job limit, a crash (a failed "
                    "job's error, never a response)",
    "invalid_map": "a stored map is corrupt or of an unsupported version",
    "scanloc_error": "another refused operation (400)",
    "unauthorized": "the admin key (X-API-Key) is missing (401)",
    "forbidden": "the admin key is wrong, or admin endpoints are disabled (403)",
    "not_found": "no such path (404)",
    "map_not_found": "no map of that id is served (404)",
    "job_not_found": "no job of that id (404)",
    "method_not_allowed": "the path does not take this method (405; Allow lists those it takes)",
    "not_acceptable": "the requested media type cannot be produced (406)",
    "request_timeout": "the request body did not arrive in time (408)",
    "conflict": "the request conflicts with the current state (409)",
    "default_map": "the default map is only deleted with force=true (409)",
    "job_in_progress": "the map has a build in progress (409)",
    "cancelled": "a build stopped because its job was cancelled (a job's end, never a "
                 "response)",
    "no_preview": "render=true on a map built without a preview cloud (409)",
    "read_only": "a read-only replica (SCANLOC_ROLE=replica) builds and deletes no maps (403)",
    "payload_too_large": "the upload exceeds its size limit (413)",
    "unsupported_media_type": "the upload's media type is not accepted (415)",
    "invalid_field": "a well-formed field whose value is unusable, e.g. a bad prior (422)",
    "validation_error": "fields missing or of the wrong type (422; details list them)",
    "too_many_requests": "rate limited (429)",
    "scene_path_disabled": "scene_path builds are off (SCANLOC_SCENE_ROOT unset)",
    "internal": "an unexpected server error, logged with the request id (500)",
    "http_error": "another HTTP error",
    "overloaded": "every worker and queue place is taken: retry after Retry-After (503)",
    "not_ready": "the service is not ready, e.g. the default map is not loaded (503)",
    "timeout": "the localization did not finish within the request deadline (504)",
}


class ErrorInfo(BaseModel):
    code: str = Field(json_schema_extra={"enum": list(sorted(ERROR_CODES))}, description=(
        "stable machine-readable code: " + "; ".join(f"{k}: {v}" for k, v in
                                                      sorted(ERROR_CODES.items()))))
    message: str = Field(description="what is wrong, for people")
    details: dict[str, Any] = Field(default={}, description="e.g. the offending field")


class ErrorBody(BaseModel):
    """The body of every 4xx/5xx response."""

    error: ErrorInfo


def error_response(status: int, code: str, message: str, details: dict[str, Any] | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    body = {"error": {"code": code, "message": message, "details": details or {}}}
    return JSONResponse(body, status_code=status, headers=headers)


def _jsonable(v: object) -> object:
    if v is None or isinstance(v, bool | int | float | str):
        return v
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return str(v)


_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 406: "not_acceptable", 408: "request_timeout",
               413: "payload_too_large", 415: "unsupported_media_type", 422: "validation_error",
               429: "too_many_requests"}


def scanloc_error_response(exc: ScanlocError) -> JSONResponse:
    headers = exc.headers if isinstance(exc, AppError) else None
    return error_response(exc.status, exc.code, exc.message,
                          _jsonable(exc.details), headers)  # type: ignore[arg-type]


# what a field whose value does not match its pattern must look like, in words (pydantic's
# message quotes the regular expression)
PATTERN_WORDS = {
    "dist": "must be 4 or 5 numbers separated by commas or spaces: OpenCV's k1, k2, p1, p2 "
            "and optionally k3, e.g. '-0.12,0.03,0,0'",
}


def validation_error_response(exc: RequestValidationError) -> JSONResponse:
    errors: list[dict[str, Any]] = []
    for e in exc.errors():
        loc = [str(p) for p in e.get("loc", ())]
        # ("body", "fx") -> "fx": the field a client sent; never echo the input itself
        field = ".".join(p for p in loc if p not in ("body", "query", "path", "header", "form"))
        msg = str(e.get("msg", ""))
        if e.get("type") == "string_pattern_mismatch" and field in PATTERN_WORDS:
            msg = PATTERN_WORDS[field]
        errors.append({"field": field, "loc": loc, "message": msg,
                       "type": str(e.get("type", ""))})
    first = errors[0] if errors else {"field": "", "message": "invalid request"}
    message = f"{first['field']}: {first['message']}" if first["field"] else str(first["message"])
    fields = sorted({e["field"] for e in errors if e["field"]})
    return error_response(422, "validation_error", message, {"fields": fields, "errors": errors})


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE", "CONNECT")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app serves at the request's path. Starlette's 405
    names only the first route whose path matches (``OPTIONS /maps`` said ``Allow: POST``
    while GET /maps exists too; issue 12). Each method is tried on the app's routes (the
    routers FastAPI nests are matched as they are when serving). OPTIONS is not served: it
    gets this 405 too, unless it is a CORS preflight from an origin of SCANLOC_CORS_ORIGINS
    (answered before it gets here)."""
    allowed = []
    for method in _METHODS:
        scope = dict(request.scope) | {"method": method}
        if any(r.matches(scope)[0] == Match.FULL for r in request.app.router.routes):
            allowed.append(method)
    return allowed


def install_error_handlers(app: FastAPI) -> None:
    async def on_scanloc(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ScanlocError)
        return scanloc_error_response(exc)

    async def on_validation(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        return validation_error_response(exc)

    async def on_http(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
        headers = dict(exc.headers) if exc.headers else None
        if exc.status_code == 405:
            methods = allowed_methods(request)
            headers = (headers or {}) | {"Allow": ", ".join(methods)}
            message = f"{request.method} is not allowed here; allowed: {', '.join(methods)}"
        return error_response(exc.status_code, code, message, headers=headers)

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return internal_error_response()

    app.add_exception_handler(ScanlocError, on_scanloc)
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(Exception, on_unexpected)


def internal_error_response() -> JSONResponse:
    return error_response(500, "internal", "internal server error (logged)")
