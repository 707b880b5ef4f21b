"""Client keys for POST /localize and a rate limit per key (issue 30 item 4).

``SCANLOC_CLIENT_KEYS`` = ``name:key,name:key`` (unset: /localize is open to everyone, as
before). When set, a localization needs ``X-API-Key`` with one of those keys (or the admin
key): none is a 401, another a 403; keys are compared in constant time. With
``SCANLOC_CLIENT_RATE_PER_MIN`` > 0 each key may start that many localizations a minute
(a token bucket of ``SCANLOC_CLIENT_BURST`` tokens, refilled continuously): past it a 429
with Retry-After.
"""

from __future__ import annotations

import hmac
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from app.errors import AppError, ForbiddenError, UnauthorizedError

NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


class RateLimitedError(AppError):
    code = "too_many_requests"
    status = 429


def parse_client_keys(text: str) -> dict[str, str]:
    """``name:key,name:key`` -> {name: key}; ValueError in words for a malformed list."""
    out: dict[str, str] = {}
    for item in (p.strip() for p in text.split(",")):
        if not item:
            continue
        name, sep, key = item.partition(":")
        if not sep or not name or not set(name) <= NAME_CHARS:
            raise ValueError("client_keys must be comma-separated name:key pairs (names of "
                             "letters, digits, '_', '-', '.')")
        if len(key) < 16:
            raise ValueError(f"client key of {name!r} is shorter than 16 characters")
        if name in out:
            raise ValueError(f"client {name!r} is named twice in client_keys")
        out[name] = key
    if len(set(out.values())) != len(out):
        raise ValueError("two clients in client_keys share a key")
    return out


@dataclass
class _Bucket:
    tokens: float
    at: float


@dataclass
class ClientGate:
    """Which clients may localize (``keys``: name -> key; empty = everyone) and how often
    (``rate_per_min`` localizations a minute per client, 0 = no limit, ``burst`` at once)."""

    keys: dict[str, str]
    rate_per_min: float = 0.0
    burst: int = 10
    admin_key: str | None = None
    clock: Callable[[], float] = time.monotonic
    _buckets: dict[str, _Bucket] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def enabled(self) -> bool:
        return bool(self.keys)

    def client(self, key: str | None) -> str | None:
        """The name of the client ``key`` belongs to ("admin" for the admin key); None when
        keys are off. UnauthorizedError / ForbiddenError otherwise."""
        if not self.keys:
            return None
        if not key:
            raise UnauthorizedError("POST /localize needs a client key (X-API-Key header) on "
                                    "this server", headers={"WWW-Authenticate": "ApiKey"})
        found = None
        for name, k in self.keys.items():  # every key compared: constant time in which
            if hmac.compare_digest(key.encode(), k.encode()):
                found = name
        if self.admin_key is not None and hmac.compare_digest(key.encode(),
                                                              self.admin_key.encode()):
            found = found or "admin"
        if found is None:
            raise ForbiddenError("wrong client key")
        return found

    def spend(self, client: str | None) -> None:
        """Take one localization of ``client``'s rate; RateLimitedError past it."""
        if client is None or self.rate_per_min <= 0:
            return
        per_s = self.rate_per_min / 60.0
        now = self.clock()
        with self._lock:
            b = self._buckets.setdefault(client, _Bucket(float(self.burst), now))
            b.tokens = min(float(self.burst), b.tokens + (now - b.at) * per_s)
            b.at = now
            if b.tokens < 1.0:
                wait = math.ceil((1.0 - b.tokens) / per_s)
                raise RateLimitedError(
                    f"client {client!r} is over its rate of {self.rate_per_min:g} "
                    f"localizations a minute; retry after {wait} s",
                    headers={"Retry-After": str(wait)}, client=client,
                    rate_per_min=self.rate_per_min)
            b.tokens -= 1.0
