"""Deployment files: the Dockerfile's inputs, the entrypoint, and `make serve`'s script run for
real (the launcher, app/server.py, on a loopback port, queried with the exact curl line it
prints)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from app import devserver
from tests.app.conftest import Demo, stop_server

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def _pins(path: Path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        m = re.fullmatch(r"([A-Za-z0-9._-]+)==([^\s\\]+)(?:\s*\\)?", line.strip())
        if m:
            pins[re.sub(r"[-_.]+", "-", m.group(1)).lower()] = m.group(2)
    return pins


def _requirement_names(reqs: list[str]) -> set[str]:
    return {re.sub(r"[-_.]+", "-", re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0]).lower()
            for r in reqs}


def test_lockfiles_pin_every_dependency_consistently() -> None:
    """requirements.lock (Docker) pins every runtime dependency of pyproject.toml, and
    requirements-dev.lock (make setup) pins the same versions plus the dev tools."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    runtime, dev = _pins(ROOT / "requirements.lock"), _pins(ROOT / "requirements-dev.lock")
    assert _requirement_names(project["dependencies"]) <= set(runtime)
    assert _requirement_names(project["optional-dependencies"]["dev"]) <= set(dev)
    runtime.pop("setuptools", None)  # pinned only for the image's hash-checked install
    assert {k: dev.get(k) for k in runtime} == runtime
    text = (ROOT / "Dockerfile").read_text()
    assert "pip install --require-hashes -r requirements.lock" in text
    # issue 30 item 7: every pin of the image's lock carries its sha256
    lock = (ROOT / "requirements.lock").read_text()
    blocks = re.split(r"\n(?=[A-Za-z0-9._-]+==)", lock.split("\n", 1)[1])
    pinned = [b for b in blocks if re.match(r"[A-Za-z0-9._-]+==", b)]
    assert len(pinned) == len(_pins(ROOT / "requirements.lock"))
    assert all("--hash=sha256:" in b for b in pinned)
    assert "requirements-dev.lock" in (ROOT / "scripts" / "setup.sh").read_text()


def test_dockerfile_copies_existing_files_and_runs_as_non_root() -> None:
    text = (ROOT / "Dockerfile").read_text()
    copies = re.findall(r"^COPY\s+(.+)$", text, re.M)
    assert copies
    for line in copies:
        *srcs, _dst = line.split()
        for src in srcs:
            assert (ROOT / src).exists(), f"Dockerfile copies missing {src}"
    ignored = (ROOT / ".dockerignore").read_text().split()
    for line in copies:
        for src in line.split()[:-1]:
            assert src.split("/")[0] not in ignored, f".dockerignore drops {src}"
    assert re.search(r"^FROM python:3\.11-slim", text, re.M)
    assert re.search(r"^USER (?!root)\S+", text, re.M)
    assert "VOLUME" in text
    assert "HEALTHCHECK" in text
    assert "/readyz" in text.split("HEALTHCHECK", 1)[1]
    assert "curl" not in text.split("HEALTHCHECK", 1)[1]
    assert "/opt/scanloc/seed-models/demo" in text  # the demo map is in the image


def test_compose_gates_the_proxy_on_healthy_services_with_memory_limits() -> None:
    """Issue 30 item 7: two healthchecks (/healthz in the image, /readyz in compose), a
    proxy started before the services were ready, no memory limits."""
    import yaml

    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    assert all("healthcheck" not in s for s in services.values())  # the image's one
    proxy = services["proxy"]
    assert proxy["depends_on"] == {name: {"condition": "service_healthy"}
                                   for name in ("replica1", "replica2", "builder")}
    assert all("mem_limit" in s for s in services.values())


@pytest.mark.parametrize("script", ["scripts/docker-entrypoint.sh", "scripts/serve.sh"])
def test_scripts_are_executable_and_parse(script: str) -> None:
    path = ROOT / script
    assert os.access(path, os.X_OK), f"{script} is not executable"
    subprocess.run(["bash", "-n", str(path)], check=True)


def test_entrypoint_builds_no_map_when_one_exists(tmp_path: Path, models: Path) -> None:
    """With a map present it goes straight to the launcher (a `python` stub here that prints
    its args; the launcher reads SCANLOC_KEEP_ALIVE_TIMEOUT_S itself: test_stalled_uploads)."""
    stub = tmp_path / "bin"
    stub.mkdir()
    for name in ("python", "scanloc"):
        (stub / name).write_text(f"#!/bin/sh\necho {name} \"$@\"\n")
        (stub / name).chmod(0o755)
    env = os.environ | {"PATH": f"{stub}:{os.environ['PATH']}", "SCANLOC_MODELS_DIR": str(models),
                        "PORT": "8123"}
    out = subprocess.run(["bash", str(ROOT / "scripts/docker-entrypoint.sh"), "--log-level",
                          "debug"], env=env, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "python -m app.server --host 0.0.0.0 --port 8123 --log-level debug"
    empty = tmp_path / "empty"
    env["SCANLOC_MODELS_DIR"] = str(empty)
    lines = subprocess.run(["bash", str(ROOT / "scripts/docker-entrypoint.sh")], env=env,
                           capture_output=True, text=True, check=True).stdout.splitlines()
    assert lines[0] == f"scanloc demo-scene {empty}/.demo-scene --seed 0"
    assert lines[1] == f"scanloc build-map {empty}/.demo-scene --out {empty}/demo --preset demo"
    assert lines[2].startswith("python -m app.server --host 0.0.0.0")
    # the image's demo map (issue 30 item 7: it was built at the first container start)
    seed = tmp_path / "seed"
    shutil.copytree(models / "demo", seed / "demo")
    fresh = tmp_path / "fresh"
    env |= {"SCANLOC_MODELS_DIR": str(fresh), "SCANLOC_SEED_MODELS": str(seed)}
    run = subprocess.run(["bash", str(ROOT / "scripts/docker-entrypoint.sh")], env=env,
                         capture_output=True, text=True, check=True)
    assert run.stdout.splitlines()[0].startswith("python -m app.server")  # nothing built
    assert "copying the image's demo map" in run.stderr
    assert (fresh / "demo" / "map.json").read_bytes() == (seed / "demo" / "map.json").read_bytes()


def test_serve_script_end_to_end(models: Path, demo: Demo, tmp_path: Path) -> None:
    port = devserver.free_port()
    env = os.environ | {"SCANLOC_MODELS_DIR": str(models), "SCANLOC_DEFAULT_MAP": "demo"}
    log = open(tmp_path / "serve.log", "w+")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen(["bash", str(ROOT / "scripts/serve.sh"), str(BIN), str(demo.scene),
                             str(port)], env=env, stdout=subprocess.PIPE, stderr=log, text=True,
                            start_new_session=True)
    try:
        assert proc.stdout is not None
        line = ""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not line.strip().startswith("curl"):
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "serve.sh exited early"
        args = shlex.split(line)
        assert args[0] == "curl"
        assert args[-1] == f"http://localhost:{port}/localize"
        base = f"http://127.0.0.1:{port}"
        devserver.wait_ready(base, proc, 60, tmp_path / "serve.log")
        with httpx.Client(timeout=60) as c:
            fields = dict(a.split("=", 1) for a in args[1:-1] if "=" in a)
            image = Path(fields.pop("image").lstrip("@"))
            assert image.is_file()
            if shutil.which("curl"):  # the printed line itself, as a user pastes it
                out = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
                body = httpx.Response(200, content=out.stdout).json()
            else:
                body = c.post(f"{base}/localize", data=fields,
                              files={"image": (image.name, image.read_bytes())}).json()
            assert body["success"] is True, body
            q = next(q for q in demo.queries if q.path.resolve() == image.resolve())
            assert np.linalg.norm(np.array(body["camera_center"]) - q.center) < 0.05
            assert "scanloc_http_requests_total" in c.get(f"{base}/metrics").text
    finally:
        stop_server(proc, log)
