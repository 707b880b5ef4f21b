"""Benchmark: accuracy and per-stage latency of localization on a scene's query split.

    .venv/bin/python bench/bench_localize.py MAP_DIR [MAP_DIR ...] --scene SCENE \
        [--split query] [--every 1] [--warmup 1] --out bench/results/localize.json

Each map is evaluated on the same queries (in-process; image decode included in the total).
``--variants`` adds query-time option sets, e.g. pose solvers:

    --variants '{"mlesac": {}, "poselib": {"pose": {"method": "poselib"}},
                 "magsac": {"pose": {"method": "magsac"}}}'

A variant may carry ``"prior": [radius_m, offset_m]`` (not a config section): each query then
gets a position prior of that radius centred that far from its true camera centre
(core.eval.evaluate), e.g. ``'{"": {}, "prior1m": {"prior": [1.0, 0.5]}}'``; and ``"intrinsics":
"approximate" | "unknown"``: the queries' intrinsics sent in that mode (core.query.localize), e.g.
``'{"exact": {}, "approx": {"intrinsics": "approximate"}}'``.

Prints one table row per map (and variant) and writes JSON with the summaries and per-stage
p50/p95.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
from common import add_scene_args

from core.eval.evaluate import evaluate
from core.map.mapio import load_map

STAGES = ("features2d", "candidates", "matcher", "pose", "refine", "confidence")


def stage_stats(records: list[dict]) -> dict[str, dict[str, float]]:
    out = {}
    for s in (*STAGES, "latency_ms"):
        vals = [r["timings_ms"].get(s) if s != "latency_ms" else r["latency_ms"] for r in records]
        vals = [v for v in vals if v is not None]
        if vals:
            out[s] = {"p50": float(np.percentile(vals, 50)), "p95": float(np.percentile(vals, 95))}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("maps", nargs="+")
    add_scene_args(ap)
    ap.add_argument("--out", default="bench/results/localize.json")
    ap.add_argument("--variants", default='{"": {}}', help="JSON {name: overrides}")
    ap.add_argument("--warmup", type=int, default=1, help="untimed queries first (JIT, caches)")
    a = ap.parse_args()
    variants = json.loads(a.variants)
    if a.every < 1:
        sys.exit("--every must be at least 1")
    results = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
               "scene": a.scene, "split": a.split, "every": a.every, "maps": {}}
    for md in a.maps:
        t0 = time.perf_counter()
        m = load_map(md)
        load_s = time.perf_counter() - t0
        for name, variant in variants.items():
            ov = {k: v for k, v in variant.items() if k not in ("prior", "intrinsics")}
            ball = tuple(variant["prior"]) if "prior" in variant else None
            mode = variant.get("intrinsics", "exact")
            if a.warmup:
                from core.io.scenes import load_image, read_scene
                from core.query.localize import localize_image

                im = read_scene(a.scene).split(a.split)[0]
                for _ in range(a.warmup):
                    localize_image(m, load_image(im.path), im.camera, ov)
            ev = evaluate(m, a.scene, a.split, overrides=ov, every=a.every, prior_ball=ball,
                          intrinsics=mode)
            results["maps"][m.map_id + (f"/{name}" if name else "")] = {
                "preset": m.meta.get("preset"), "n_keypoints3d": m.n_keypoints,
                "load_seconds": load_s, "overrides": ov, "prior_ball": ball,
                "summary": ev["summary"],
                "stages_ms": stage_stats(ev["queries"]), "queries": ev["queries"],
            }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(results, indent=1, default=lambda o: None))
    hdr = (f"{'map':<20} {'preset':<7} {'loc%':>5} {'med cm':>7} {'med deg':>7} {'5cm5d':>6} "
           + " ".join(f"{s[:8] + ' p50/p95':>17}" for s in (*STAGES, "latency_ms")))
    print(hdr)
    for mid, r in results["maps"].items():
        s, st = r["summary"], r["stages_ms"]
        cells = " ".join(
            f"{st[k]['p50']:8.1f}/{st[k]['p95']:<8.1f}" if k in st else f"{'-':>17}"
            for k in (*STAGES, "latency_ms"))
        print(f"{mid:<20} {r['preset']!s:<7} {s['localized_fraction'] * 100:5.1f} "
              f"{s['median_position_m'] * 100:7.2f} {s['median_rotation_deg']:7.3f} "
              f"{s['within_5cm_5deg'] * 100:6.1f} {cells}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
