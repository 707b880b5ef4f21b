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
from pydantic import BaseModel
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


class ErrorInfo(BaseModel):
    code: str
    message: str
    details: dict[str, Any] = {}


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


def validation_error_response(exc: RequestValidationError) -> JSONResponse:
    errors: list[dict[str, Any]] = []
    for e in exc.errors():
        loc = [str(p) for p in e.get("loc", ())]
        # ("body", "fx") -> "fx": the field a client sent; never echo the input itself
        field = ".".join(p for p in loc if p not in ("body", "query", "path", "header", "form"))
        errors.append({"field": field, "loc": loc, "message": str(e.get("msg", "")),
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
    routers FastAPI nests are matched as they are when serving). OPTIONS is not served (no
    CORS): it gets this 405 too."""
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
