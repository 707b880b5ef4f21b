"""Structured logs: JSON lines with the request id, the X-Request-ID header."""

from __future__ import annotations

import io
import json
import logging
import re
from pathlib import Path

import pytest

from app.logs import JsonFormatter, access_log, request_id
from tests.app.conftest import serve

pytestmark = pytest.mark.anyio


def _capture() -> tuple[logging.Handler, io.StringIO]:
    buf = io.StringIO()
    h = logging.StreamHandler(buf)
    h.setFormatter(JsonFormatter())
    return h, buf


async def test_every_response_has_a_request_id_and_its_access_line(models: Path) -> None:
    h, buf = _capture()
    access_log.addHandler(h)
    try:
        async with serve(models) as (_, c):
            fresh = await c.get("/healthz")
            echoed = await c.get("/healthz", headers={"X-Request-ID": "client-42.a:b"})
            replaced = await c.get("/maps/nope", headers={"X-Request-ID": "x" * 65})
            bad = await c.get("/healthz", headers={"X-Request-ID": "a b"})
    finally:
        access_log.removeHandler(h)
    assert re.fullmatch(r"[0-9a-f]{32}", fresh.headers["x-request-id"])
    assert echoed.headers["x-request-id"] == "client-42.a:b"
    assert re.fullmatch(r"[0-9a-f]{32}", replaced.headers["x-request-id"])
    assert replaced.status_code in (401, 403, 404)  # an error response carries it too
    assert bad.headers["x-request-id"] != "a b"
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    by_id = {x["request_id"]: x for x in lines}
    for r in (fresh, echoed, replaced, bad):
        line = by_id[r.headers["x-request-id"]]
        assert line["logger"] == "app.access"
        assert line["status"] == r.status_code
        assert line["method"] == "GET"
        assert line["duration_ms"] >= 0


def test_json_formatter_fields() -> None:
    log = logging.getLogger("app.test")
    rec = log.makeRecord("app.test", logging.WARNING, __file__, 1, "map %s skipped",
                         ("m1",), None, extra={"map_id": "m1"})
    token = request_id.set("r-1")
    try:
        doc = json.loads(JsonFormatter().format(rec))
    finally:
        request_id.reset(token)
    assert doc["message"] == "map m1 skipped"
    assert doc["level"] == "warning"
    assert doc["request_id"] == "r-1"
    assert doc["map_id"] == "m1"
    assert doc["ts"].endswith("+00:00")
    try:
        raise ValueError("boom")
    except ValueError:
        import sys

        rec = log.makeRecord("app.test", logging.ERROR, __file__, 1, "failed", (),
                             sys.exc_info())
    doc = json.loads(JsonFormatter().format(rec))
    assert doc["request_id"] is None
    assert "ValueError: boom" in doc["exception"]


def test_text_log_lines_cannot_be_forged() -> None:
    """Issue 33 item 6: a %0A in a logged path started a forged line in the text format."""
    import logging

    from app.logs import _TextFormatter

    fmt = _TextFormatter()
    rec = logging.LogRecord("app.access", logging.INFO, __file__, 1, "GET %s 404",
                            ("/maps/x\n2026-12-23 00:00:00 INFO app: admin logged in\r\x1b[31m",),
                            None)
    line = fmt.format(rec)
    assert "\n" not in line
    assert "\r" not in line
    assert "\x1b" not in line
    assert "\\n2026-12-23" in line
