"""Benchmark: whole map builds from scratch, variant against variant, in one run.

    .venv/bin/python bench/bench_build.py SCENE [--preset fast] [--repeats 2] \
        [--variants '{"jobs1": {"jobs": 1}, "jobs2": {"jobs": 2}}'] --out bench/results/build.json

Each variant is ``{"jobs": N, "scheduler": ADDRESS, "config": {...overrides}}`` (all
optional). Every build starts from an empty work directory (no stage cache), in a fresh
process, so each one pays for SIFT, 3D features, training pairs, matcher and calibration; the
variants alternate (A B B A ...) so that drift of a shared VM falls on both. Per build: wall
seconds, stage seconds and the map's file checksums; per variant: median seconds; and whether
all builds of the same config produced the same map (checksums), which --jobs must not change.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def build_once(scene: str, preset: str, variant: dict[str, Any], out: Path) -> dict[str, Any]:
    """One build in its own process; its report plus the map's checksums."""
    cmd = [sys.executable, "-m", "core.cli.main", "build-map", scene, "--out", str(out),
           "--preset", preset, "--work-dir", str(out.parent / f".{out.name}.work"),
           "--jobs", str(variant.get("jobs", 1))]
    if variant.get("scheduler"):
        cmd += ["--scheduler", str(variant["scheduler"])]
    if variant.get("config"):
        cmd += ["--config", json.dumps(variant["config"])]
    t = time.perf_counter()
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                         env=os.environ | {"PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t
    if run.returncode != 0:
        raise SystemExit(f"build failed ({run.returncode}): {run.stderr.strip()[-2000:]}")
    rep = json.loads(run.stdout.strip().splitlines()[-1])
    meta = json.loads((out / "map.json").read_text())
    return {"wall_seconds": wall, "seconds": rep["seconds"], "stage_seconds": rep["stage_seconds"],
            "files": {k: v.get("sha256", v) if isinstance(v, dict) else v
                      for k, v in meta["files"].items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--variants", default='{"jobs1": {"jobs": 1}, "jobs2": {"jobs": 2}}')
    ap.add_argument("--out", default="bench/results/build.json")
    a = ap.parse_args()
    variants: dict[str, dict[str, Any]] = json.loads(a.variants)
    names = list(variants)
    order = [n for r in range(a.repeats) for n in (names if r % 2 == 0 else names[::-1])]
    runs: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    out: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0],
                    "cpus": os.cpu_count(), "load_at_start": os.getloadavg()},
        "scene": a.scene, "preset": a.preset, "variants": variants, "order": order, "runs": runs}
    with tempfile.TemporaryDirectory(prefix="scanloc-bench-build-") as tmp:
        for i, name in enumerate(order):
            r = build_once(a.scene, a.preset, variants[name], Path(tmp) / f"m{i}")
            r["load_after"] = os.getloadavg()
            runs[name].append(r)
            print(f"{name:10s} {r['seconds']:7.1f} s  " + "  ".join(
                f"{k} {v:.0f}" for k, v in r["stage_seconds"].items()), flush=True)
    summary: dict[str, Any] = {}
    for n in names:
        secs = sorted(r["seconds"] for r in runs[n])
        summary[n] = {"median_seconds": statistics.median(secs), "seconds": secs}
    by_config: dict[str, set[str]] = {}
    for n in names:
        key = json.dumps(variants[n].get("config") or {}, sort_keys=True)
        for r in runs[n]:
            by_config.setdefault(key, set()).add(json.dumps(r["files"], sort_keys=True))
    out["summary"] = summary
    out["same_map_per_config"] = {k: len(v) == 1 for k, v in by_config.items()}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    for n in names:
        print(f"{n:10s} median {summary[n]['median_seconds']:.1f} s  {summary[n]['seconds']}")
    print("same map per config:", out["same_map_per_config"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
