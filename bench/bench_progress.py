"""Benchmark: is a map build's progress truthful? One build from an empty work directory,
every progress report recorded with its time.

    .venv/bin/python bench/bench_progress.py SCENE [--preset fast] --out bench/results/progress.json

Reports: whether the share done ever decreased (and by how much at most), each stage's share
of the build's time against its share of the bar (core.build.mapbuild.STAGE_SECONDS), and at
the first report at or past 25, 50 and 75 % the time left that the service and the CLI show
(core.progress.eta_seconds) against the time that was really left (relative error).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def measure(scene: str, preset: str) -> dict[str, Any]:
    from core.build.mapbuild import STAGE_SECONDS, build_map
    from core.progress import eta_seconds

    rows: list[tuple[float, str, float]] = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="scanloc-progress-") as tmp:
        rep = build_map(scene, Path(tmp) / "map", preset=preset, work_dir=Path(tmp) / "work",
                        progress=lambda s, f: rows.append((time.monotonic() - t0, s, f)))
    total = rows[-1][0]
    drops = [a[2] - b[2] for a, b in itertools.pairwise(rows)]
    eta = {}
    for q in (0.25, 0.5, 0.75):
        t, stage, f = next(r for r in rows if r[2] >= q)
        shown = eta_seconds(t, f)
        left = total - t
        eta[f"{round(q * 100)}%"] = {
            "at_s": round(t, 1), "fraction": round(f, 4), "stage": stage,
            "eta_s": None if shown is None else round(shown, 1), "left_s": round(left, 1),
            "relative_error": None if shown is None or left <= 0 else round(shown / left - 1, 3)}
    weight = sum(STAGE_SECONDS.values())
    secs = dict(rep.stage_seconds)
    return {
        "scene": scene, "preset": preset, "build_seconds": round(rep.seconds, 1),
        "reports": len(rows), "monotone": all(d <= 1e-12 for d in drops),
        "largest_decrease": round(max([0.0, *drops]), 4),
        "stage_share_of_time": {k: round(v / rep.seconds, 3) for k, v in secs.items()},
        "stage_share_of_bar": {k: round(v / weight, 3) for k, v in STAGE_SECONDS.items()},
        "eta": eta,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="+")
    p.add_argument("--preset", nargs="+", default=["fast"],
                   help="one preset per scene (or one for all)")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    presets = a.preset * len(a.scene) if len(a.preset) == 1 else a.preset
    if len(presets) != len(a.scene):
        p.error("give one --preset, or one per scene")
    runs = [measure(s, pr) for s, pr in zip(a.scene, presets, strict=True)]
    doc = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
           "runs": runs}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=1))
    for r in runs:
        print(json.dumps({k: r[k] for k in ("scene", "build_seconds", "monotone", "eta")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
