"""Benchmark: one query in several maps against one map.

    .venv/bin/python bench/bench_multimap.py MAP_DIR [MAP_DIR ...] --scene SCENE \
        [--split query] [--every 1] [--warmup 2] --out bench/results/multimap.json

Per query (decode excluded, in-process) in one run, interleaved: the first map alone and all
maps (core.query.multimap.localize_in_maps: in turn, one SIFT shared by the maps whose query
sizes agree within 2 %). Reports p50 / p95 latency of each and the ratio to one map's p50.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    from core.io.scenes import load_image, read_scene
    from core.map.mapio import load_map
    from core.query.multimap import localize_in_maps

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("maps", nargs="+")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="query")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    maps = [load_map(d) for d in a.maps]
    images = read_scene(a.scene).split(a.split)[::a.every]
    runs: dict[str, Any] = {"one": maps[:1], "all": maps}
    times: dict[str, list[float]] = {k: [] for k in runs}
    chosen: list[str] = []
    for i, im in enumerate([images[0]] * a.warmup + images):
        img = load_image(im.path)
        for name, ms in runs.items():
            t0 = time.perf_counter()
            got = localize_in_maps(ms, img, im.camera)
            dt = (time.perf_counter() - t0) * 1e3
            if i >= a.warmup:
                times[name].append(dt)
                if name == "all":
                    chosen.append(got.map_id if got.result.success else "")
    one = float(np.percentile(times["one"], 50))
    doc = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
           "maps": [m.map_id for m in maps], "scene": a.scene, "queries": len(images),
           "latency_ms": {k: {"p50": float(np.percentile(v, 50)),
                              "p95": float(np.percentile(v, 95)),
                              "p50_over_one_map": float(np.percentile(v, 50)) / one}
                          for k, v in times.items()},
           "chosen_maps": {m: chosen.count(m) for m in sorted(set(chosen))}}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=1))
    print(json.dumps(doc["latency_ms"], indent=1), doc["chosen_maps"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
