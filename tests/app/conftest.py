"""Fixtures of the service tests: ONE small demo map per session, fresh models dirs per test,
and a client that runs the app's lifespan around httpx's ASGI transport."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
import pytest
from fastapi import FastAPI

from app import devserver
from app.main import create_app
from app.settings import Settings
from tests.tiers import builds_map

# a small demo scene (16 train, 3 query images, 1.5 cm cloud), at most 3000 3D keypoints and a
# small matcher grid: the session's one map builds in ~20-40 s on 2 cores and localizes the
# queries within ~1-2 cm
SCENE_CONFIG: dict[str, Any] = {"n_train": 16, "n_query": 3, "point_spacing": 0.015}
BUILD_OVERRIDES: dict[str, Any] = {
    "features3d": {"voxel_size": 0.015, "max_keypoints": 3000},
    "matcher": {"grid_max_samples": 20000,
                "coarse": {"max_splits": [255], "positive_weight": [4.0]},
                "fine": {"n_trees": [10], "max_splits": [1023], "positive_weight": [1.0]}},
}
# for jobs that only need to produce *a* map quickly (hot swap), not a good one
QUICK_OVERRIDES: dict[str, Any] = {
    "features3d": {"voxel_size": 0.015, "max_keypoints": 1000},
    "matcher": {"grid_max_samples": 5000,
                "coarse": {"max_splits": [63], "positive_weight": [4.0]},
                "fine": {"n_trees": [4], "max_splits": [255], "positive_weight": [1.0]}},
}
API_KEY = "test-admin-key"


@dataclass(frozen=True)
class Query:
    path: Path
    data: bytes
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    center: np.ndarray  # ground-truth camera centre, map frame

    def form(self, **extra: object) -> dict[str, str]:
        f = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy} | extra
        return {k: str(v) for k, v in f.items()}


@dataclass(frozen=True)
class Demo:
    scene: Path
    map_dir: Path
    queries: list[Query]


@pytest.fixture(scope="session")
@builds_map
def demo(tmp_path_factory: pytest.TempPathFactory) -> Demo:
    from core.build.mapbuild import build_map
    from core.datasets.synthetic import make_demo_scene

    root = tmp_path_factory.mktemp("demo")
    scene = root / "scene"
    make_demo_scene(scene, seed=0, config=SCENE_CONFIG)
    build_map(scene, root / "models" / "demo", preset="fast", overrides=BUILD_OVERRIDES,
              work_dir=root / "work")
    queries = []
    for rec in json.loads((scene / "cameras.json").read_text())["images"]:
        if rec["split"] != "query":
            continue
        K, R, t = np.array(rec["K"]), np.array(rec["R"]), np.array(rec["t"])
        path = scene / rec["file"]
        queries.append(Query(path, path.read_bytes(), K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                             rec["width"], rec["height"], -R.T @ t))
    return Demo(scene, root / "models" / "demo", queries)


@pytest.fixture
def models(tmp_path: Path, demo: Demo) -> Path:
    """A fresh models dir holding a copy of the demo map as 'demo'."""
    d = tmp_path / "models"
    shutil.copytree(demo.map_dir, d / "demo")
    return d


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


def make_settings(models: Path, **kw: Any) -> Settings:
    base: dict[str, Any] = {"models_dir": models, "api_key": API_KEY}
    return Settings(**(base | kw))


@asynccontextmanager
async def client_for(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """httpx's ASGITransport runs no lifespan: run it around the client ourselves."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test",
                                     timeout=60) as c:
            yield c


@asynccontextmanager
async def serve(models: Path, **kw: Any) -> AsyncIterator[tuple[FastAPI, httpx.AsyncClient]]:
    app = create_app(make_settings(models, **kw))
    async with client_for(app) as c:
        yield app, c


ADMIN = {"X-API-Key": API_KEY}


def image_file(data: bytes, name: str = "q.png", ctype: str = "image/png"
               ) -> dict[str, tuple[str, bytes, str]]:
    return {"image": (name, data, ctype)}


def assert_error(r: httpx.Response, status: int, code: str | None = None) -> dict[str, Any]:
    """The stable error body; returns its "error" object."""
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"}, body
    err = body["error"]
    assert set(err) == {"code", "message", "details"}, err
    assert isinstance(err["message"], str)
    assert err["message"]
    assert isinstance(err["details"], dict)
    if code is not None:
        assert err["code"] == code, err
    return err


def stop_server(proc: subprocess.Popen[Any], log: IO[Any]) -> None:
    """Stop a server process started by a test (SIGTERM, kill after 15 s) and close its
    log."""
    devserver.stop(proc, sig=signal.SIGTERM)
    log.close()
