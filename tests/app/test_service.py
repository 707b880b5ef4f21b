"""Settings, health, metrics, request.state, and the OpenAPI contract."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from pydantic import ValidationError

from app.main import create_app
from app.openapi_export import main as export_main
from app.openapi_export import openapi_text
from app.settings import Settings
from app.state import get_state
from core import __version__
from core.query.localize import LocalizationResult
from tests.app.conftest import Demo, client_for, image_file, make_settings, serve

ROOT = Path(__file__).resolve().parents[2]
OPENAPI = ROOT / "openapi" / "openapi.json"


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("SCANLOC_MODELS_DIR", str(tmp_path))
    monkeypatch.setenv("SCANLOC_MAX_QUEUE", "7")
    monkeypatch.setenv("SCANLOC_API_KEY", "")
    monkeypatch.setenv("SCANLOC_LOG_LEVEL", "debug")
    s = Settings()
    assert s.models_dir == tmp_path
    assert s.max_queue == 7
    assert s.api_key is None
    assert s.log_level == "DEBUG"
    assert s.default_map == "demo"
    assert s.scene_root is None
    assert s.max_image_bytes == 10 * 1024 * 1024
    assert s.max_image_pixels == 4096 * 4096
    assert (s.max_concurrency, s.job_workers) == (2, 1)
    monkeypatch.setenv("SCANLOC_API_KEY", "s3cr3t-value")
    key = Settings().api_key
    assert key is not None
    assert key.get_secret_value() == "s3cr3t-value"
    assert "s3cr3t" not in repr(Settings())
    for name, bad in (("DEFAULT_MAP", "../x"), ("DEFAULT_MAP", "demo\n"),  # issue 12: fullmatch
                      ("MAX_CONCURRENCY", "0"), ("LOG_LEVEL", "loud")):
        monkeypatch.setenv(f"SCANLOC_{name}", bad)
        with pytest.raises(ValidationError):
            Settings()
        monkeypatch.delenv(f"SCANLOC_{name}")


def test_create_app_reads_env_once(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("SCANLOC_MODELS_DIR", str(tmp_path / "m"))
    app = create_app()
    monkeypatch.setenv("SCANLOC_MODELS_DIR", str(tmp_path / "other"))
    assert app.openapi()["info"]["title"] == "scanloc"
    assert not (tmp_path / "m").exists()  # nothing touched before the lifespan runs


@pytest.mark.anyio
async def test_health_and_state(models: Path) -> None:
    async with serve(models) as (app, c):
        assert (await c.get("/healthz")).json() == {"status": "ok", "version": __version__}
        assert (await c.get("/readyz")).json() == {"status": "ready", "default_map": "demo",
                                                   "maps_loaded": 1}
        st = app.state.scanloc
        assert st.registry.models_dir == models
        assert st.limiter.max_concurrency == 2


@pytest.mark.anyio
async def test_metrics_are_per_app(models: Path, demo: Demo) -> None:
    q = demo.queries[0]
    a, b = create_app(Settings(models_dir=models)), create_app(Settings(models_dir=models))
    async with client_for(a) as ca, client_for(b) as cb:
        r = await ca.post("/localize", files=image_file(q.data), data=q.form())
        assert r.status_code == 200
        await ca.get("/nope")
        text = (await ca.get("/metrics")).text
        other = (await cb.get("/metrics")).text
    assert 'scanloc_http_requests_total{method="POST",route="/localize",status="200"} 1.0' in text
    assert 'route="unmatched",status="404"' in text  # raw paths never become labels
    for stage in ("decode", "features2d", "matcher", "pose", "total"):
        assert f'scanloc_localize_stage_seconds_count{{stage="{stage}"}} 1.0' in text
    assert "scanloc_maps_loaded 1.0" in text
    assert 'scanloc_localizations_total{outcome="success"} 1.0' in text
    assert 'scanloc_jobs{state="failed"} 0.0' in text
    assert 'route="/localize"' not in other


def test_openapi_file_matches_the_app() -> None:
    assert OPENAPI.is_file(), "run `make openapi`"
    # (the document lists the config options of core.build.presets.STAGE_DEFAULTS: a new option
    # changes it too)
    assert OPENAPI.read_text() == openapi_text(), "openapi/openapi.json drifted: `make openapi`"
    doc = json.loads(OPENAPI.read_text())
    assert {"/localize", "/maps", "/maps/{map_id}", "/jobs/{job_id}", "/healthz", "/readyz",
            "/metrics"} <= set(doc["paths"])
    err = doc["paths"]["/localize"]["post"]["responses"]["422"]
    assert err["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")


def test_openapi_export_check(tmp_path: Path) -> None:
    out = tmp_path / "o.json"
    assert export_main([str(out)]) == 0
    assert out.read_text().endswith("}\n")
    assert export_main([str(out), "--check"]) == 0
    out.write_text("{}\n")
    assert export_main([str(out), "--check"]) == 1


@pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
def test_state_reaches_requests_through_lifespan_state(models: Path) -> None:
    """Under a server that supports lifespan state (TestClient here, uvicorn in
    test_deploy), routes get the state from request.state, not only from app.state."""
    from fastapi.testclient import TestClient

    app = create_app(make_settings(models))
    with TestClient(app) as c:
        del app.state.scanloc
        assert c.get("/readyz").status_code == 200


@pytest.mark.anyio
async def test_get_state_dependency_can_be_overridden(models: Path, demo: Demo) -> None:
    def fake(m, image, camera, **kw):
        return LocalizationResult(False, None, 7, 0, 0, 0, 0.0, "fake localizer", {})

    q = demo.queries[0]
    app = create_app(make_settings(models))
    async with client_for(app) as c:
        custom = dataclasses.replace(app.state.scanloc, localize=fake)
        app.dependency_overrides[get_state] = lambda: custom
        r = await c.post("/localize", files=image_file(q.data), data=q.form())
    assert r.status_code == 200
    assert r.json()["reason"] == "fake localizer"
    assert r.json()["num_keypoints"] == 7
