"""Structured logs: one JSON object per line, with the request id on every line of a request.

``RequestIdMiddleware`` gives each HTTP request an id (the client's ``X-Request-ID`` when it is
a plain token of at most 64 characters, else a fresh one), answers it in the ``X-Request-ID``
response header, keeps it in a context variable while the request runs (anyio copies it into
the worker threads that localize and build), and logs one access line per request. The
``JsonFormatter`` writes ``ts`` (ISO 8601 UTC), ``level``, ``logger``, ``message``,
``request_id`` (null outside a request), any ``extra={...}`` fields, and ``exception``.
``SCANLOC_LOG_FORMAT=text`` keeps the older one-line text format.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from contextvars import ContextVar
from datetime import UTC, datetime
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

REQUEST_ID_HEADER = "x-request-id"
_CLIENT_ID = re.compile(r"[A-Za-z0-9._:-]{1,64}")
request_id: ContextVar[str | None] = ContextVar("scanloc_request_id", default=None)
access_log = logging.getLogger("app.access")

# attributes every LogRecord has: anything else on a record came from ``extra=``
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(), "logger": record.name,
            "message": record.getMessage(), "request_id": request_id.get()}
        doc |= {k: v for k, v in vars(record).items() if k not in _STANDARD}
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


# control characters a client could put in a logged value (a path's %0A): escaped, so that
# one record stays one line and no line can be forged
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def _escape(text: str) -> str:
    return _CONTROL.sub(lambda m: m.group(0).encode("unicode_escape").decode("ascii"), text)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        rid = request_id.get()
        message = _escape(record.getMessage())
        out = self.formatTime(record, self.datefmt) + f" {record.levelname} {record.name}: "
        out += message + (f" [request {rid}]" if rid else "")
        if record.exc_info:
            out += "\n" + self.formatException(record.exc_info)  # a traceback is ours: kept
        return out


def configure_logging(level: str, fmt: str = "json") -> None:
    """The 'app' loggers at ``level``, to stderr, as JSON lines (or text); idempotent."""
    log = logging.getLogger("app")
    log.setLevel(level.upper())
    formatter = (JsonFormatter() if fmt == "json" else
                 _TextFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    for h in log.handlers:
        if getattr(h, "_scanloc", False):
            h.setFormatter(formatter)
            return
    h = logging.StreamHandler()
    h.setFormatter(formatter)
    h._scanloc = True  # type: ignore[attr-defined]
    log.addHandler(h)


def _client_id(scope: Scope) -> str | None:
    for name, value in scope.get("headers") or []:
        if name == REQUEST_ID_HEADER.encode():
            text = value.decode("latin-1")
            return text if _CLIENT_ID.fullmatch(text) else None
    return None


class RequestIdMiddleware:
    """Request id in a context variable and the response header; one access line each."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = _client_id(scope) or uuid.uuid4().hex
        token = request_id.set(rid)
        t0, status = time.perf_counter(), 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                message["headers"] = [*message.get("headers", []),
                                      (REQUEST_ID_HEADER.encode(), rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            access_log.info("%s %s %d", scope.get("method"), scope.get("path"), status, extra={
                "method": scope.get("method"), "path": scope.get("path"), "status": status,
                "duration_ms": round((time.perf_counter() - t0) * 1e3, 2)})
            request_id.reset(token)
