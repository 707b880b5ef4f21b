"""Admin authentication: the ``X-API-Key`` header against ``SCANLOC_API_KEY``.

No key configured -> admin endpoints disabled (403). Missing header -> 401. Wrong key -> 403.
Keys are compared in constant time (hmac.compare_digest).
"""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import Depends
from fastapi.security import APIKeyHeader

from app.errors import ForbiddenError, UnauthorizedError
from app.state import AppState, get_state

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False,
                              description="admin key (SCANLOC_API_KEY)")


def is_admin(state: Annotated[AppState, Depends(get_state)],
             key: Annotated[str | None, Depends(api_key_header)]) -> bool:
    """For endpoints open to everyone that show admins more: False without a key, True with
    the right one; a wrong key (or a key while admin is disabled) is refused as on admin
    endpoints, never silently served as public."""
    if not key:
        return False
    require_admin(state, key)
    return True


# OpenAPI security of such endpoints: anonymous ({}) or the admin key
OPTIONAL_ADMIN: dict[str, Any] = {"security": [{}, {"APIKeyHeader": []}]}


def require_admin(state: Annotated[AppState, Depends(get_state)],
                  key: Annotated[str | None, Depends(api_key_header)]) -> None:
    expected = state.settings.api_key
    if expected is None:
        raise ForbiddenError("admin endpoints are disabled (SCANLOC_API_KEY is not set)")
    if not key:
        raise UnauthorizedError("missing X-API-Key header", headers={"WWW-Authenticate": "ApiKey"})
    if not hmac.compare_digest(key.encode(), expected.get_secret_value().encode()):
        raise ForbiddenError("wrong API key")


def require_client(state: Annotated[AppState, Depends(get_state)],
                   key: Annotated[str | None, Depends(api_key_header)]) -> str | None:
    """POST /localize's gate: the client's name (None when client keys are off), its rate
    spent; 401 / 403 / 429 otherwise (app.clients)."""
    client = state.clients.client(key)
    state.clients.spend(client)
    return client


# OpenAPI security of /localize: open, or a client key where SCANLOC_CLIENT_KEYS is set
OPTIONAL_CLIENT: dict[str, Any] = {"security": [{}, {"APIKeyHeader": []}]}
