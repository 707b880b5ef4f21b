"""CORS (issue 30): off by default; with SCANLOC_CORS_ORIGINS a browser preflight from an
allowed origin is answered and a request from it carries Access-Control-Allow-Origin, one
from another origin is refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.settings import Settings, cors_origins
from tests.app.conftest import serve

PREFLIGHT = {"Access-Control-Request-Method": "POST",
             "Access-Control-Request-Headers": "content-type,x-api-key"}

pytestmark = pytest.mark.anyio


def test_origins_are_read_comma_separated() -> None:
    s = Settings(cors_origins=" https://a.example/, https://b.example ,,")
    assert cors_origins(s) == ["https://a.example", "https://b.example"]
    assert cors_origins(Settings()) == []


async def test_no_cross_origin_calls_by_default(tmp_path: Path) -> None:
    (tmp_path / "models").mkdir()
    async with serve(tmp_path / "models") as (_, client):
        r = await client.options("/localize", headers={"Origin": "https://a.example",
                                                       **PREFLIGHT})
        assert r.status_code == 405
        assert "access-control-allow-origin" not in r.headers
        r = await client.get("/healthz", headers={"Origin": "https://a.example"})
        assert "access-control-allow-origin" not in r.headers


async def test_preflight_from_an_allowed_origin_and_not_from_another(tmp_path: Path) -> None:
    (tmp_path / "models").mkdir()
    async with serve(tmp_path / "models",
                     cors_origins="https://a.example,https://b.example") as (_, client):
        r = await client.options("/localize", headers={"Origin": "https://b.example",
                                                       **PREFLIGHT})
        assert r.status_code == 200
        assert r.headers["access-control-allow-origin"] == "https://b.example"
        assert "POST" in r.headers["access-control-allow-methods"]
        assert "x-api-key" in r.headers["access-control-allow-headers"].lower()
        r = await client.options("/localize", headers={"Origin": "https://evil.example",
                                                       **PREFLIGHT})
        assert r.status_code == 400
        assert "access-control-allow-origin" not in r.headers
        # the answer itself carries the header for an allowed origin (an error too), and the
        # request id is readable by the page
        r = await client.get("/healthz", headers={"Origin": "https://a.example"})
        assert r.headers["access-control-allow-origin"] == "https://a.example"
        assert "x-request-id" in r.headers["access-control-expose-headers"].lower()
        r = await client.get("/maps/nope", headers={"Origin": "https://a.example"})
        assert r.status_code == 404
        assert r.headers["access-control-allow-origin"] == "https://a.example"
        r = await client.get("/healthz", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers
