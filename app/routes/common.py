"""Helpers shared by the routes: map id checks and the OpenAPI error documentation."""

from __future__ import annotations

from typing import Any

from app.errors import ErrorBody
from core.errors import InvalidInputError
from core.io.mapio import check_map_id


def checked_map_id(map_id: str) -> str:
    """``map_id`` if it is a valid map id (no path tricks), else 400 naming the field."""
    try:
        return check_map_id(map_id)
    except InvalidInputError as e:
        raise InvalidInputError(e.message, field="map_id") from e


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"model": ErrorBody, "description": _TEXT.get(s, "error")} for s in statuses}


_TEXT = {
    400: "bad input (e.g. not a decodable image, malformed map id, invalid config)",
    401: "missing X-API-Key", 403: "wrong X-API-Key or admin endpoints disabled",
    404: "unknown map or job", 409: "conflicting state (job in progress, default map)",
    413: "upload too large (bytes or pixels)", 415: "unsupported image or archive format",
    422: "missing or invalid field (details.fields names it)",
    503: "overloaded (Retry-After) or not ready",
}
