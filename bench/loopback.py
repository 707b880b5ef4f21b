"""Shared pieces of the loopback benches (bench_burst.py, bench_soak.py): a small map built on
the spot, the real app served by uvicorn on a free loopback port, query payloads, percentiles.

The scripts run as ``python bench/NAME.py``, so this module is imported as ``loopback``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app import devserver

ROOT = Path(__file__).resolve().parents[1]
MAP_ID = "bench"
# a small synthetic room at the service's usual 640x480 query size: builds in ~15-30 s on
# 2 cores, localizes a query in ~0.1-0.2 s
SCENE_CONFIG: dict[str, Any] = {"n_train": 12, "n_query": 4, "point_spacing": 0.02}
BUILD_OVERRIDES: dict[str, Any] = {
    "features3d": {"voxel_size": 0.02, "max_keypoints": 2000},
    "matcher": {"grid_max_samples": 10000,
                "coarse": {"max_splits": [127], "positive_weight": [4.0]},
                "fine": {"n_trees": [6], "max_splits": [511], "positive_weight": [1.0]}},
}


@dataclass(frozen=True)
class Payload:
    name: str
    data: bytes
    form: dict[str, str]


def add_server_args(ap: argparse.ArgumentParser, out: str) -> None:
    """The arguments of ``service``, ``--clients`` (per burst) and ``--out`` (default ``out``)."""
    ap.add_argument("--clients", type=int, default=40, help="simultaneous requests per burst")
    ap.add_argument("--out", default=out)
    ap.add_argument("--map", type=Path,
                    help="serve this map dir (with --scene for the queries); default: build a "
                         "small synthetic map on the spot")
    ap.add_argument("--scene", type=Path, help="scene of the query images (with --map)")
    ap.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                    help="extra environment of the server, e.g. SCANLOC_MAX_QUEUE=2 or "
                         "MALLOC_ARENA_MAX=2 (repeatable)")
    ap.add_argument("--keep", type=Path, help="work dir to keep (map, server log)")


def prepare(a: argparse.Namespace, work: Path) -> tuple[Path, Path]:
    """(models dir holding MAP_ID, scene dir): a symlink to ``--map`` or a map built now."""
    models = work / "models"
    models.mkdir(parents=True, exist_ok=True)
    if a.map is not None:
        if a.scene is None:
            sys.exit("--map needs --scene (the query images)")
        (models / MAP_ID).symlink_to(a.map.resolve(), target_is_directory=True)
        return models, a.scene
    from core.build.mapbuild import build_map
    from core.datasets.synthetic import make_demo_scene

    t0 = time.perf_counter()
    scene = work / "scene"
    make_demo_scene(scene, seed=0, config=SCENE_CONFIG)
    build_map(scene, models / MAP_ID, preset="fast", overrides=BUILD_OVERRIDES,
              work_dir=work / "build")
    print(f"map built in {time.perf_counter() - t0:.1f} s", flush=True)
    return models, scene


def payloads(scene: Path, split: str = "query") -> list[Payload]:
    from core.io.scenes import read_scene

    out = []
    for im in read_scene(scene).split(split):
        c = im.camera
        form = {"fx": str(c.fx), "fy": str(c.fy), "cx": str(c.cx), "cy": str(c.cy),
                "map_id": MAP_ID}
        out.append(Payload(im.path.name, im.path.read_bytes(), form))
    if not out:
        sys.exit(f"the scene has no {split!r} images")
    return out


def parse_env(pairs: list[str]) -> dict[str, str]:
    env = {}
    for p in pairs:
        name, sep, value = p.partition("=")
        if not sep or not name:
            sys.exit(f"--env {p!r}: expected NAME=VALUE")
        env[name] = value
    return env


@contextlib.contextmanager
def work_dir(keep: Path | None) -> Iterator[Path]:
    work = keep.resolve() if keep else Path(tempfile.mkdtemp(prefix="scanloc-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        yield work
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)


@contextlib.contextmanager
def serve(models: Path, work: Path, env: dict[str, str], ready_s: float = 120
          ) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """(base url, server process) of the app under uvicorn on a free loopback port
    (app/devserver.py), logging JSON lines at info to WORK/server.log; stopped on exit."""
    full_env = os.environ | {"SCANLOC_MODELS_DIR": str(models), "SCANLOC_DEFAULT_MAP": MAP_ID,
                             "SCANLOC_LOG_LEVEL": "info", "SCANLOC_LOG_FORMAT": "json"} | env
    full_env.pop("SCANLOC_API_KEY", None)
    args = ["--timeout-keep-alive", full_env.get("SCANLOC_KEEP_ALIVE_TIMEOUT_S", "5")]
    try:
        with devserver.serve(full_env, work / "server.log", args=args,
                             ready_timeout=ready_s) as srv:
            yield srv.url, srv.proc
    except devserver.ServerNotReady as e:
        sys.exit(str(e))


def server_log_size(work: Path) -> int:
    """Where server.log ends now: pass it to ``server_durations`` as ``since``."""
    log = work / "server.log"
    return log.stat().st_size if log.exists() else 0


def server_durations(work: Path, since: int = 0, path: str = "/localize"
                     ) -> dict[str, list[float]]:
    """Server-side duration (ms) of the requests to ``path`` logged after byte ``since`` of
    server.log, by status: the access lines of app/logs.py (JSON), timed from the app's call,
    once the headers are in, to the end of the response. Empty for a server without them."""
    out: dict[str, list[float]] = {}
    with (work / "server.log").open("rb") as f:
        f.seek(since)
        for line in f:
            try:
                doc = json.loads(line)
            except ValueError:
                continue
            if (isinstance(doc, dict) and doc.get("logger") == "app.access"
                    and doc.get("path") == path and "duration_ms" in doc):
                out.setdefault(str(doc.get("status")), []).append(float(doc["duration_ms"]))
    return out


@dataclass(frozen=True)
class Service:
    work: Path
    url: str
    proc: subprocess.Popen[bytes]
    payloads: list[Payload]
    env: dict[str, str]


@contextlib.contextmanager
def service(a: argparse.Namespace) -> Iterator[Service]:
    """For the arguments of ``add_server_args``: the work dir, the map, the query payloads and
    the running server (``serve``); everything stopped and removed (unless ``--keep``) on exit."""
    env = parse_env(a.env)
    with work_dir(a.keep) as work:
        models, scene = prepare(a, work)
        ps = payloads(scene)
        with serve(models, work, env) as (url, proc):
            yield Service(work, url, proc, ps, env)


def percentiles(values: list[float]) -> dict[str, float | None]:
    """p50 / p95 / p99 / max of ``values`` (ms), None when there are none."""
    if not values:
        return {"p50": None, "p95": None, "p99": None, "max": None}
    v = np.asarray(values, float)
    return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]
