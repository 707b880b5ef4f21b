"""Client keys and a rate per key for POST /localize (issue 30 item 4: /localize could not
require a key)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import SecretStr

from app.clients import ClientGate, RateLimitedError, parse_client_keys
from app.errors import ForbiddenError, UnauthorizedError
from app.settings import Settings
from tests.app.conftest import ADMIN, API_KEY, Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio

AR, ROBOT = "ar-0123456789abcdef", "robot-0123456789abcdef"
KEYS = f"arapp:{AR},robot:{ROBOT}"


async def test_localize_needs_a_client_key_when_keys_are_set(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models, client_keys=KEYS) as (_, c):
        assert_error(await c.post("/localize", files=image_file(q.data), data=q.form()), 401,
                     "unauthorized")
        assert_error(await c.post("/localize", files=image_file(q.data), data=q.form(),
                                  headers={"X-API-Key": "x" * 20}), 403, "forbidden")
        for key in (AR, API_KEY):  # a client's key, and the admin's
            r = await c.post("/localize", files=image_file(q.data), data=q.form(),
                             headers={"X-API-Key": key})
            assert r.status_code == 200, r.text
            assert r.json()["success"]
        assert (await c.get("/healthz")).status_code == 200  # only /localize is gated
        assert (await c.get("/maps", headers=ADMIN)).status_code == 200


async def test_each_client_key_has_its_rate(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    async with serve(models, client_keys=KEYS, client_rate_per_min=6, client_burst=2) as (_, c):
        async def post(key: str) -> int:
            r = await c.post("/localize", files=image_file(q.data), data=q.form(),
                             headers={"X-API-Key": key})
            if r.status_code == 429:
                err = assert_error(r, 429, "too_many_requests")
                assert err["details"] == {"client": "arapp", "rate_per_min": 6.0}
                assert 1 <= int(r.headers["retry-after"]) <= 10
            return r.status_code

        assert [await post(AR) for _ in range(3)] == [200, 200, 429]
        assert await post(ROBOT) == 200  # another client's rate is its own


def test_the_gate_and_its_clock() -> None:
    now = [0.0]
    gate = ClientGate(parse_client_keys(KEYS), rate_per_min=60, burst=1, admin_key=API_KEY,
                      clock=lambda: now[0])
    assert gate.client(AR) == "arapp"
    assert gate.client(API_KEY) == "admin"
    with pytest.raises(UnauthorizedError):
        gate.client(None)
    with pytest.raises(ForbiddenError):
        gate.client(AR + "x")
    gate.spend("arapp")
    with pytest.raises(RateLimitedError) as e:
        gate.spend("arapp")
    assert e.value.headers == {"Retry-After": "1"}
    now[0] = 1.0  # a token a second
    gate.spend("arapp")
    open_gate = ClientGate({})
    assert open_gate.client(None) is None
    open_gate.spend(None)


@pytest.mark.parametrize(("keys", "says"), [
    ("arapp", "name:key pairs"), ("arapp:short", "shorter than 16"),
    (f"a:{AR},a:{ROBOT}", "named twice"), (f"a:{AR},b:{AR}", "share a key"),
    (f"bad name:{AR}", "name:key pairs"),
])
def test_malformed_client_keys_are_refused_at_start(keys: str, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        Settings(client_keys=SecretStr(keys))
    assert Settings(client_keys=SecretStr(" ")).client_keys is None
