"""Helpers shared by the routes: map id checks, the OpenAPI error documentation, and the
schema fragments that declare what the routes enforce (so the contract is no looser than the
server: schemathesis' positive/negative data checks, issue 12)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path

from app.errors import ErrorBody
from app.schemas import JOB_ID_PATTERN, MAP_ID_PATTERN, MAP_ID_TEXT
from core.errors import InvalidInputError
from core.map.mapio import check_map_id

__all__ = ["JOB_ID_PATTERN", "MAP_ID_PATTERN", "MapIdPath", "checked_map_id", "error_responses",
           "not_null"]

MapIdPath = Annotated[str, Path(description=MAP_ID_TEXT,
                                json_schema_extra={"pattern": MAP_ID_PATTERN})]


def not_null(schema: dict[str, Any]) -> None:
    """``json_schema_extra`` of an optional form field: drop the ``null`` alternative (a form
    part is always a string; an omitted or empty field is the default)."""
    alternatives = [s for s in schema.pop("anyOf", []) if s.get("type") != "null"]
    if len(alternatives) == 1:
        schema.update(alternatives[0])
    elif alternatives:
        schema["anyOf"] = alternatives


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
    404: "unknown map or job",
    409: "conflicting state (job in progress, default map, render=true on a map without a "
         "preview)",
    413: "upload too large (bytes or pixels)", 415: "unsupported image or archive format",
    422: "missing or invalid field (details.fields names it)",
    408: "the request body did not arrive in time (SCANLOC_BODY_TIMEOUT_S; POST /maps: "
         "SCANLOC_MAPS_BODY_TIMEOUT_S) or too slowly (SCANLOC_BODY_MIN_RATE_BYTES_S)",
    503: "overloaded (Retry-After) or not ready",
    504: "the localization did not finish in time (SCANLOC_REQUEST_TIMEOUT_S)",
}
