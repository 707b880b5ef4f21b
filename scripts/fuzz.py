"""`make fuzz`: schemathesis against the real service, every check on, in bounded time.

Builds a tiny synthetic map (seconds), serves the app with uvicorn on a free loopback port
(admin endpoints on, with a throw-away key), runs ``schemathesis run`` on the app's own
/openapi.json with ``--checks all`` and the hooks of scripts/fuzz_hooks.py (real JPEG/PNG
photos and scene archives for the upload fields, whose content a schema cannot describe),
then stops the server. Exit status 0 only when schemathesis found nothing and the server
logged no unexpected exception; the last line says "fuzz: N passed, M failed" (test cases:
one per operation, one for the stateful phase). A failed run keeps its work dir (server log,
schemathesis' whole output, JUnit report) and names it.

    .venv/bin/python scripts/fuzz.py [--max-examples N] [--seed S] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from app import devserver

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CONFIG = ROOT / "scripts" / "schemathesis.toml"
MAP_ID = "demo"
# 8 small train views of the synthetic room, 3 cm cloud: builds in ~5 s on one core
SCENE_CONFIG: dict[str, Any] = {"n_train": 8, "n_query": 2, "point_spacing": 0.03,
                                "image_size": [320, 240], "focal": 262.5}
# also the config of every map POST /maps builds during the run (fuzz_hooks.py)
BUILD_OVERRIDES: dict[str, Any] = {
    "features3d": {"voxel_size": 0.03, "max_keypoints": 500},
    "matcher": {"grid_max_samples": 3000,
                "coarse": {"max_splits": [63], "positive_weight": [4.0]},
                "fine": {"n_trees": [4], "max_splits": [255], "positive_weight": [1.0]}},
}
# the server logs a traceback for every unhandled exception (a 500: app.errors,
# app.middleware) and for a build job that crashed (app.jobs); ScanlocErrors are one line
TRACEBACK = "Traceback (most recent call last)"
MARKER = ".scanloc-fuzz"  # in a work dir: --keep may empty it
MAX_LINE = 2000  # characters of a schemathesis output line echoed


def log(msg: str) -> None:
    print(f"fuzz: {msg}", flush=True)


def build_fixture(work: Path) -> tuple[Path, Path]:
    """(models dir holding map MAP_ID, scene dir)."""
    from core.build.mapbuild import build_map
    from core.datasets.synthetic import make_demo_scene

    scene, models = work / "scene", work / "models"
    make_demo_scene(scene, seed=0, config=SCENE_CONFIG)
    build_map(scene, models / MAP_ID, preset="fast", overrides=BUILD_OVERRIDES,
              work_dir=work / "build")
    with tarfile.open(work / "scene.tar", "w") as tf:  # the upload fuzz_hooks.py repacks
        tf.add(scene, arcname="scene")
    return models, scene


def run_schemathesis(cmd: list[str], work: Path, env: dict[str, str], timeout: float) -> int:
    """Run it, echo its output with over-long lines cut (reproductions of an upload spell out
    megabytes; the whole output stays in WORK/schemathesis.txt), stop it after ``timeout``."""
    proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, errors="replace")
    timer = threading.Timer(timeout, proc.kill)
    timer.start()
    try:
        assert proc.stdout is not None
        with (work / "schemathesis.txt").open("w") as full:
            for line in proc.stdout:
                full.write(line)
                if len(line) > MAX_LINE:
                    line = f"{line[:MAX_LINE]} [... {len(line) - MAX_LINE} characters cut]\n"
                print(line, end="", flush=True)
        rc = proc.wait()
    finally:
        timer.cancel()
    if rc < 0:
        log(f"schemathesis did not finish within {timeout:.0f} s: stopped")
        return 1
    return rc


def junit_counts(report_dir: Path) -> tuple[int, int]:
    """(passed, failed) test cases (one per operation, one for the stateful phase)."""
    passed = failed = 0
    for f in report_dir.glob("junit*.xml"):
        try:
            root = ET.parse(f).getroot()
        except ET.ParseError:  # schemathesis stopped (timeout) before writing its report
            continue
        for suite in root.iter("testsuite"):
            bad = int(suite.get("failures", 0)) + int(suite.get("errors", 0))
            failed += bad
            passed += int(suite.get("tests", 0)) - bad - int(suite.get("skipped", 0))
    return passed, failed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/fuzz.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--max-examples", type=int, default=50,
                   help="test cases per operation and phase (default 50)")
    p.add_argument("--seed", type=int, default=0, help="schemathesis seed (default 0)")
    p.add_argument("--timeout", type=float, default=170,
                   help="stop schemathesis (and fail) after this many seconds (default 170: "
                        "~70 s on an idle 2-core VM, twice that when the cores are shared)")
    p.add_argument("--keep", type=Path,
                   help="work dir to keep (map, logs, report); a failed run keeps its own")
    a = p.parse_args(argv)

    t0 = time.monotonic()
    keep = True  # until the run has passed
    work = a.keep.resolve() if a.keep else Path(tempfile.mkdtemp(prefix="scanloc-fuzz-"))
    if work.is_dir() and any(work.iterdir()) and not (work / MARKER).exists():
        p.error(f"--keep {work}: not empty and not a work dir of an earlier run")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    (work / MARKER).touch()
    try:
        models, scene = build_fixture(work)
        log(f"map {MAP_ID!r} built in {time.monotonic() - t0:.1f} s")
        key = secrets.token_hex(16)
        env = os.environ | {
            "SCANLOC_MODELS_DIR": str(models), "SCANLOC_API_KEY": key,
            "SCANLOC_DEFAULT_MAP": MAP_ID, "SCANLOC_LOG_LEVEL": "info",
            "SCANLOC_FUZZ_SCENE": str(scene), "SCANLOC_FUZZ_ARCHIVE": str(work / "scene.tar"),
            "SCANLOC_FUZZ_CONFIG": json.dumps(BUILD_OVERRIDES),
            "SCHEMATHESIS_HOOKS": str(ROOT / "scripts" / "fuzz_hooks.py"),
        }
        env.pop("SCANLOC_SCENE_ROOT", None)  # scene_path off: uploads only
        server_log = work / "server.log"
        try:
            with devserver.serve(env, server_log, python=str(BIN / "python"),
                                 ready_timeout=30) as srv:
                log(f"server ready on {srv.url} ({time.monotonic() - t0:.1f} s)")
                cmd = [str(BIN / "schemathesis"), "--config-file", str(CONFIG), "--no-color",
                       "run", f"{srv.url}/openapi.json", "--checks", "all",
                       # not "examples": the document's examples are documentation (their
                       # uploads are placeholder strings, not images), checked against their
                       # schemas by tests/app/test_contract.py
                       "--phases", "coverage,fuzzing,stateful",
                       "--header", f"X-API-Key: {key}", "--max-examples", str(a.max_examples),
                       "--seed", str(a.seed), "--workers", "1", "--generation-database", "none",
                       "--request-timeout", "60", "--report", "junit",
                       "--report-dir", str(work / "report")]
                rc = run_schemathesis(cmd, work, env | {"SCANLOC_FUZZ_URL": srv.url},
                                      a.timeout)
        except devserver.ServerNotReady as e:
            raise SystemExit(f"fuzz: {e}") from None
        text = server_log.read_text(errors="replace")
        errors = text.count(TRACEBACK)
        if errors:
            print(text[-20000:], file=sys.stderr)
            log(f"the server logged {errors} unexpected exception(s) (its log is above)")
            rc = rc or 1
        keep = a.keep is not None or rc != 0
        log(f"{'passed' if rc == 0 else 'FAILED'} in {time.monotonic() - t0:.1f} s"
            + (f"; work dir kept: {work}" if keep else ""))
        passed, failed = junit_counts(work / "report")
        failed += errors
        if rc and not failed:
            failed = 1  # schemathesis or the driver failed before reporting
        print(f"fuzz: {passed} passed, {failed} failed", flush=True)  # plain closing line
        return rc
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
