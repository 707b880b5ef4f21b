"""Serving replicas (docker-compose.yml): the compose file and the nginx config it mounts, the
entrypoint of a read-only replica, the map poller (MapRegistry.refresh) and two app instances
on one models dir: a builder writes maps, a replica picks up every new version without a
restart, serves meanwhile, skips half-written maps, drops deleted ones and writes nothing."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import threading
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio
import anyio.to_thread
import httpx
import pytest
import yaml

from app import registry
from app.registry import MapRegistry, Refresh
from app.settings import MiB, Settings
from core.errors import MapFormatError
from core.map.mapio import Map, load_map, replace_dir
from tests.app.conftest import ADMIN, Demo, assert_error, image_file, serve

pytestmark = pytest.mark.anyio

ROOT = Path(__file__).resolve().parents[2]
POLL_S = 0.1  # the map poll period of the app instances below
MODELS_IN_IMAGE = "/data/models"  # the Dockerfile's SCANLOC_MODELS_DIR


# --- docker-compose.yml and deploy/nginx.conf ------------------------------------------------
def _compose() -> dict[str, Any]:
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert isinstance(doc, dict)
    return doc


def _env(svc: dict[str, Any]) -> dict[str, str]:
    env = svc.get("environment") or {}
    if isinstance(env, list):  # the list form: ["KEY=value", ...]
        env = dict(item.split("=", 1) for item in env)
    return {str(k): str(v) for k, v in env.items()}


def _mounts(svc: dict[str, Any]) -> list[tuple[str, str, bool]]:
    """(source, target, read_only) of each of the service's volumes (short or long syntax)."""
    out = []
    for v in svc.get("volumes") or []:
        if isinstance(v, str):
            src, dst, *mode = v.split(":")
            out.append((src, dst, "ro" in (mode[0].split(",") if mode else [])))
        else:
            out.append((v["source"], v["target"], bool(v.get("read_only", False))))
    return out


def _interpolated(value: str) -> str:
    """``value`` with compose's ${VAR:-default} / ${VAR:?error} replaced (a stand-in for
    required ones)."""
    return re.sub(r"\$\{\w+(?::?-([^}]*))?(?::?\?[^}]*)?\}",
                  lambda m: m.group(1) if m.group(1) is not None else "stand-in", value)


def _scanloc_services(services: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {k: v for k, v in services.items() if "build" in v}


def _replicas(services: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {k: v for k, v in _scanloc_services(services).items()
            if _env(v).get("SCANLOC_ROLE") == "replica"}


def test_compose_services_volume_modes_and_healthchecks() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "/readyz" in dockerfile.split("HEALTHCHECK", 1)[1]
    doc = _compose()
    services = doc["services"]
    assert {"proxy", "builder"} <= set(services)
    assert "models" in (doc.get("volumes") or {})
    replicas = _replicas(services)
    assert sum(int((s.get("deploy") or {}).get("replicas", 1)) for s in replicas.values()) >= 2
    scanloc = _scanloc_services(services)
    assert set(scanloc) == {"builder", *replicas}, "every service that builds the image is " \
        "the builder or a replica"
    for name, svc in scanloc.items():
        build = svc["build"]
        assert (build if isinstance(build, str) else build.get("context", ".")) == ".", name
        assert "healthcheck" not in svc, f"{name}: the image's healthcheck (/readyz) only"
        models = [m for m in _mounts(svc) if m[0] == "models"]
        assert [m[1] for m in models] == [MODELS_IN_IMAGE], (name, models)
        read_only = models[0][2]
        assert read_only == (name in replicas), f"{name}: models mounted read_only={read_only}"
        env = {k: _interpolated(v) for k, v in _env(svc).items() if k.startswith("SCANLOC_")}
        # every SCANLOC_* variable is a real setting with a valid value
        fields = {k.removeprefix("SCANLOC_").lower(): v for k, v in env.items()}
        assert set(fields) <= set(Settings.model_fields), (name, set(fields))
        settings = Settings(**fields)  # type: ignore[arg-type]
        if name in replicas:
            assert settings.role == "replica", name
            assert settings.map_poll_s > 0, name
            assert "ports" not in svc, f"{name}: reached through the proxy only"
    builder = services["builder"]
    assert _env(builder).get("SCANLOC_ROLE", "all") == "all"
    assert re.fullmatch(r"\$\{SCANLOC_API_KEY(:?\?[^}]*)?\}", _env(builder)["SCANLOC_API_KEY"])
    assert "ports" not in builder, "the builder has no public port: admin calls go via the proxy"
    assert MODELS_IN_IMAGE in (ROOT / "Dockerfile").read_text()


def _nginx() -> tuple[dict[str, list[tuple[str, int]]], dict[str, str], str]:
    """deploy/nginx.conf: its upstreams ({name: [(host, port)]}), its locations ({path:
    body}) and the whole text, comments removed."""
    text = re.sub(r"#[^\n]*", "", (ROOT / "deploy" / "nginx.conf").read_text())
    assert text.count("{") == text.count("}")
    upstreams = {m[1]: [(h, int(p)) for h, p in re.findall(r"server\s+([\w.-]+):(\d+)", m[2])]
                 for m in re.finditer(r"upstream\s+(\w+)\s*\{([^}]*)\}", text)}
    locations = {m[1]: m[2] for m in re.finditer(r"location\s+(?:=\s*)?(\S+)\s*\{([^}]*)\}",
                                                 text)}
    return upstreams, locations, text


def _body_limit(location: str) -> int:
    m = re.search(r"client_max_body_size\s+(\d+)m;", location)
    assert m, location
    return int(m[1]) * MiB


def test_proxy_config_balances_the_replicas_and_routes_writes_to_the_builder() -> None:
    services = _compose()["services"]
    proxy = services["proxy"]
    assert str(proxy["image"]).startswith("nginx:")
    conf = [m for m in _mounts(proxy) if m[1] == "/etc/nginx/nginx.conf"]
    assert conf
    assert conf[0][2], "nginx.conf mounted read-only"
    assert (ROOT / conf[0][0]).resolve() == ROOT / "deploy" / "nginx.conf"
    assert set(_replicas(services)) | {"builder"} <= set(proxy.get("depends_on") or [])
    upstreams, locations, text = _nginx()

    def upstream_of(location: str) -> str:
        m = re.search(r"proxy_pass\s+http://(\w+);", locations[location])
        assert m, location
        return m[1]

    port = int(os.environ.get("PORT", "8000"))  # the image's PORT
    assert sorted(upstreams[upstream_of("/localize")]) == sorted(
        (name, port) for name in _replicas(services))
    assert upstream_of("/") == upstream_of("/localize")
    assert upstreams[upstream_of("/jobs")] == [("builder", port)]
    # /maps: GET and HEAD to the replicas, every other method (POST, DELETE) to the builder
    m = re.search(r"proxy_pass\s+http://\$(\w+);", locations["/maps"])
    assert m
    methods = re.search(r"map\s+\$request_method\s+\$" + m[1] + r"\s*\{([^}]*)\}", text)
    assert methods
    routes = dict(re.findall(r"(\w+)\s+(\w+);", methods[1]))
    assert routes == {"default": "builder", "GET": upstream_of("/localize"),
                      "HEAD": upstream_of("/localize")}
    # the body limits the service's BodySizeLimitMiddleware applies (app/main.py)
    s = Settings()
    assert _body_limit(locations["/localize"]) == s.max_image_bytes + MiB
    assert _body_limit(locations["/maps"]) == s.max_upload_bytes + MiB
    assert re.search(r"proxy_set_header\s+X-Request-ID\s+\$\w+;", text)
    listen = re.search(r"listen\s+(\d+);", text)
    assert listen
    assert [p.split(":")[-1] for p in proxy["ports"]] == [listen[1]]


def _fake_bin(tmp_path: Path) -> tuple[Path, Path]:
    """A bin dir whose `python` (the launcher's) and `scanloc` only log their arguments to
    the returned file (scanloc then fails, as a build on a read-only volume would)."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "calls.log"
    bin_dir.mkdir()
    for name, rc in (("python", 0), ("scanloc", 1)):
        path = bin_dir / name
        path.write_text(f'#!/bin/sh\necho "{name} $*" >> "{calls}"\nexit {rc}\n')
        path.chmod(0o755)
    return bin_dir, calls


def test_entrypoint_of_a_replica_builds_and_writes_nothing(tmp_path: Path) -> None:
    bin_dir, calls = _fake_bin(tmp_path)
    models = tmp_path / "models"  # an empty volume: the builder would build the demo map
    models.mkdir()
    env = os.environ | {"PATH": f"{bin_dir}:{os.environ['PATH']}",
                        "SCANLOC_MODELS_DIR": str(models), "SCANLOC_ROLE": "replica"}
    script = str(ROOT / "scripts" / "docker-entrypoint.sh")
    run = subprocess.run(["bash", script], env=env, capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stderr
    lines = calls.read_text().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("python -m app.server")
    assert list(models.iterdir()) == []
    # the builder's start on the same empty volume does build (here: fails to)
    calls.unlink()
    run = subprocess.run(["bash", script], env=env | {"SCANLOC_ROLE": "all"},
                         capture_output=True, text=True, timeout=30)
    assert run.returncode != 0
    assert calls.read_text().startswith("scanloc demo-scene")


# --- the map poller ---------------------------------------------------------------------------
def publish(models: Path, name: str, src: Path, version: str,
            corrupt: str | None = None) -> None:
    """Put a copy of map dir ``src`` at ``models/name`` with map.json ``version`` as save_map
    does: assembled under a hidden name, then exchanged (or renamed) into place. ``corrupt``:
    an array file to damage (its checksum fails)."""
    stage = models / f".{name}.staging-{uuid.uuid4().hex[:6]}"
    shutil.copytree(src, stage)
    doc = json.loads((stage / "map.json").read_text())
    doc |= {"version": version, "map_id": name}
    (stage / "map.json").write_text(json.dumps(doc))
    if corrupt is not None:
        data = bytearray((stage / corrupt).read_bytes())
        data[len(data) // 2] ^= 0xFF
        (stage / corrupt).write_bytes(bytes(data))
    replace_dir(stage, models / name)


def test_refresh_loads_only_what_changed_and_drops_after_two_misses(
        models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    version_reads: list[str] = []
    meta_version = registry._meta_version

    def loader(d: Path) -> Map:
        calls.append(d.name)
        return load_map(d)

    def counted(d: Path) -> str | None:
        version_reads.append(d.name)
        return meta_version(d)

    monkeypatch.setattr(registry, "_meta_version", counted)
    reg = MapRegistry(models, loader)
    reg.load_all()
    v0 = reg.get("demo").version
    assert calls == ["demo"]
    assert reg.refresh() == Refresh()  # nothing changed: not even map.json is read
    assert version_reads == []
    publish(models, "demo", models / "demo", v0)  # the same version copied in again
    assert reg.refresh() == Refresh()
    assert calls == ["demo"]
    assert version_reads == ["demo"]  # only its map.json was read
    publish(models, "demo", models / "demo", "v1")
    assert reg.refresh() == Refresh(reloaded=("demo",))
    assert reg.get("demo").version == "v1"
    publish(models, "other", models / "demo", "o1")
    assert reg.load("other").version == "o1"  # a job's load: the poller need not repeat it
    assert reg.refresh() == Refresh()
    assert calls == ["demo", "demo", "other"]
    shutil.rmtree(models / "other")
    assert reg.refresh() == Refresh()  # missing once: maybe a map exchanged by two renames
    assert "other" in reg
    assert reg.refresh() == Refresh(dropped=("other",))
    assert "other" not in reg
    assert reg.get("demo").version == "v1"


def test_refresh_retries_a_map_that_changed_while_it_loaded(models: Path) -> None:
    """A load that failed because the directory changed under it (a torn read) is not
    recorded as failed, and the next refresh loads the complete version."""
    torn = {"left": 1}

    def loader(d: Path) -> Map:
        if d.name == "late" and torn["left"]:
            torn["left"] -= 1
            publish(models, "late", d, "late-2")  # the writer finishes meanwhile
            raise MapFormatError("map file keypoints3d.npz fails its checksum")
        return load_map(d)

    publish(models, "late", models / "demo", "late-1")
    reg = MapRegistry(models, loader)
    reg.load_all()
    assert "late" not in reg
    assert "late" not in reg.failed
    assert reg.refresh() == Refresh(added=("late",))
    assert reg.get("late").version == "late-2"


# --- two app instances on one models dir ------------------------------------------------------
async def eventually(check: Callable[[], Awaitable[bool]], what: str,
                     timeout: float = 10.0) -> float:
    """Seconds until ``check()`` holds (polled every 20 ms); fails after ``timeout``."""
    t0 = time.monotonic()
    while not await check():
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"not within {timeout} s: {what}")
        await anyio.sleep(0.02)
    return time.monotonic() - t0


async def _version(c: httpx.AsyncClient, map_id: str) -> str | None:
    r = await c.get(f"/maps/{map_id}")
    return str(r.json()["version"]) if r.status_code == 200 else None


async def _failed(c: httpx.AsyncClient) -> dict[str, str]:
    listing = (await c.get("/maps", headers=ADMIN)).json()
    return {f["id"]: f["reason"] for f in listing["failed"]}


async def _localize(c: httpx.AsyncClient, demo: Demo, map_id: str = "demo") -> dict[str, Any]:
    q = demo.queries[0]
    r = await c.post("/localize", files=image_file(q.data), data=q.form(map_id=map_id))
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    assert body["success"] is True
    assert body["map_id"] == map_id
    return body


@asynccontextmanager
async def _pair(models: Path) -> AsyncIterator[tuple[Any, httpx.AsyncClient, httpx.AsyncClient]]:
    """A builder and a read-only replica on one models dir, both polling it."""
    async with serve(models, map_poll_s=POLL_S) as (_, builder), \
            serve(models, role="replica", map_poll_s=POLL_S) as (rapp, replica):
        yield rapp, builder, replica


async def test_replica_serves_a_new_map_id_without_a_restart(models: Path, demo: Demo) -> None:
    async with _pair(models) as (_, builder, replica):
        v0 = await _version(replica, "demo")
        assert v0 is not None
        assert v0 == await _version(builder, "demo")
        publish(models, "second", models / "demo", "second-1")
        await eventually(lambda: _is(replica, "second", "second-1"), "new map served")
        await _localize(replica, demo, "second")


async def test_replica_swaps_a_new_version_after_the_query_in_flight(models: Path,
                                                                     demo: Demo) -> None:
    async with _pair(models) as (rapp, builder, replica):
        v0 = await _version(replica, "demo")
        state = rapp.state.scanloc
        real, entered, release = state.localize, threading.Event(), threading.Event()
        used: list[str] = []

        def held(m: Map, *args: Any, **kw: Any) -> Any:
            used.append(m.version)
            entered.set()
            release.wait(20)
            return real(m, *args, **kw)

        state.localize = held
        async with anyio.create_task_group() as tg:
            answers: list[dict[str, Any]] = []

            async def in_flight() -> None:
                answers.append(await _localize(replica, demo))

            tg.start_soon(in_flight)
            assert await anyio.to_thread.run_sync(entered.wait, 20)
            publish(models, "demo", models / "demo", "demo-2")
            await eventually(lambda: _is(replica, "demo", "demo-2"), "new version served")
            release.set()
        assert answers[0]["map_version"] == v0
        assert (await _localize(replica, demo))["map_version"] == "demo-2"
        assert used == [v0, "demo-2"]
        state.localize = real
        await eventually(lambda: _is(builder, "demo", "demo-2"), "builder follows too")


async def test_replica_skips_a_half_written_map_until_it_is_complete(models: Path,
                                                                     demo: Demo) -> None:
    async with _pair(models) as (_, _builder, replica):
        part = models / "partial"
        part.mkdir()
        shutil.copy2(models / "demo" / "keypoints3d.npz", part)
        await eventually(lambda: _has_failed(replica, "partial", "map.json missing"),
                         "half-written map listed as failed")
        assert (await replica.get("/readyz")).status_code == 200
        assert await _version(replica, "partial") is None
        for f in sorted((models / "demo").iterdir(), key=lambda p: p.name == "map.json"):
            shutil.copy2(f, part)  # map.json last
        version = json.loads((models / "demo" / "map.json").read_text())["version"]
        await eventually(lambda: _is(replica, "partial", version), "completed map served")
        assert "partial" not in await _failed(replica)


async def test_replica_keeps_serving_the_old_version_of_a_broken_one(models: Path,
                                                                    demo: Demo) -> None:
    async with _pair(models) as (_, _builder, replica):
        publish(models, "second", models / "demo", "second-1")
        await eventually(lambda: _is(replica, "second", "second-1"), "new map served")
        publish(models, "second", models / "demo", "second-2", corrupt="keypoints3d.npz")
        await eventually(lambda: _has_failed(replica, "second", "still serving version "
                                             "second-1"), "broken version listed")
        assert await _version(replica, "second") == "second-1"
        assert (await _localize(replica, demo, "second"))["map_version"] == "second-1"


async def test_replica_drops_a_map_the_builder_deleted(models: Path, demo: Demo) -> None:
    async with _pair(models) as (_, builder, replica):
        publish(models, "second", models / "demo", "second-1")
        await eventually(lambda: _is(replica, "second", "second-1"), "new map served")
        r = await builder.delete("/maps/second", headers=ADMIN)
        assert r.status_code == 204, r.text
        await eventually(lambda: _is(replica, "second", None), "deleted map dropped")
        assert "second" not in await _failed(replica)


async def test_replica_is_not_ready_while_its_default_map_is_gone(models: Path,
                                                                 demo: Demo) -> None:
    async with _pair(models) as (_, builder, replica):
        publish(models, "spare", models / "demo", "spare-1")  # a copy to bring demo back from
        r = await builder.delete("/maps/demo", headers=ADMIN, params={"force": "true"})
        assert r.status_code == 204, r.text
        await eventually(lambda: _status(replica, "/readyz", 503), "not ready without demo")
        publish(models, "demo", models / "spare", "demo-3")
        await eventually(lambda: _status(replica, "/readyz", 200), "ready again")
        assert (await _localize(replica, demo))["map_version"] == "demo-3"
        assert (await _localize(builder, demo))["map_version"] == "demo-3"


async def _is(c: httpx.AsyncClient, map_id: str, version: str | None) -> bool:
    return await _version(c, map_id) == version


async def _has_failed(c: httpx.AsyncClient, map_id: str, text: str) -> bool:
    return text in (await _failed(c)).get(map_id, "")


async def _status(c: httpx.AsyncClient, path: str, status: int) -> bool:
    return (await c.get(path)).status_code == status


def _listing(root: Path) -> dict[str, tuple[bool, int, int]]:
    """Every path under ``root`` (root included): (is a dir, size, mtime ns)."""
    out = {}
    for p in [root, *root.rglob("*")]:
        st = p.stat()
        out[str(p.relative_to(root))] = (p.is_dir(), st.st_size, st.st_mtime_ns)
    return out


async def test_read_only_replica_serves_and_writes_nothing(models: Path, demo: Demo) -> None:
    """A replica on a models dir it may not write to (as a non-root user: read-only modes;
    as root, which ignores them, the listing still shows any write)."""
    q = demo.queries[0]
    before = _listing(models)
    dirs = [p for p in [models, *models.rglob("*")] if p.is_dir()]
    for d in dirs:
        d.chmod(0o555)
    try:
        async with serve(models, role="replica", map_poll_s=0.05) as (_, c):
            assert (await c.get("/readyz")).status_code == 200
            r = await c.post("/localize", files=image_file(q.data), data=q.form())
            assert r.status_code == 200, r.text
            assert r.json()["success"] is True
            err = assert_error(await c.post("/maps", headers=ADMIN, json={
                "map_id": "new", "scene_path": "scene"}), 403, "read_only")
            assert "replica" in err["message"]
            assert_error(await c.delete("/maps/demo", headers=ADMIN), 403, "read_only")
            assert_error(await c.get("/jobs/" + "0" * 32, headers=ADMIN), 404)
            assert (await c.get("/metrics")).status_code == 200
            await anyio.sleep(0.3)  # a few polls
            assert (await c.get("/maps/demo")).status_code == 200
    finally:
        for d in dirs:
            d.chmod(0o755)
    assert _listing(models) == before
    async with serve(models, map_poll_s=0):  # the builder role does write: the check can fail
        pass
    assert (models / ".jobs.sqlite3").is_file()


async def test_the_builder_removes_leftover_build_dirs_and_a_replica_never(models: Path) -> None:
    """Issue 33 item 6: failed or interrupted builds left .<id>.work and .<id>.staging-* dirs
    forever; a replica must not touch them (the builder may be writing)."""
    for name in (".x.work", ".y.staging-1a2b3c"):
        (models / name).mkdir()
    async with serve(models, role="replica"):
        pass
    assert (models / ".x.work").is_dir()
    assert (models / ".y.staging-1a2b3c").is_dir()
    async with serve(models):
        pass
    assert not (models / ".x.work").exists()
    assert not (models / ".y.staging-1a2b3c").exists()
    assert (models / "demo" / "map.json").is_file()
