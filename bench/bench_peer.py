"""Benchmark: scanloc (with and without the guided refinement) against the classical peer, on
the same scene directory, in one run.

    .venv/bin/python bench/bench_peer.py MAP_DIR --scene SCENE [--every 1] [--seeds 3] \
        [--peer ../shared/tools/peer_sift_lift.py] [--no-peer] \
        --out bench/results/peer.json

scanloc variants (query-time overrides of the map's config): ``refine`` (the map's preset,
guided refinement on) and ``norefine`` (``{"refine": {"enabled": false}}``), each over
``--seeds`` pose seeds (median errors averaged over seeds; per-seed figures kept). The peer
(``peer_sift_lift.py``, deterministic) runs once on the same scene dir and its per-query
errors are scored by the same summary. ``--variants`` replaces the two variants.

Prints a table (median position / rotation, P25 / P75 / P90 position, within 2 / 5 / 10 cm
at 5 deg, localized) and writes JSON with per-query errors.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import add_scene_args, scene_images

from core.io.mapio import load_map
from core.io.scenes import load_image
from core.localize import localize_image
from core.metrics import pose_errors

DEFAULT_VARIANTS = {"refine": {}, "norefine": {"refine": {"enabled": False}}}


def summary(pos: np.ndarray, rot: np.ndarray) -> dict[str, float]:
    """Percentiles are observed values ('inverted_cdf'; inf for an unlocalized query)."""
    def pct(v: np.ndarray, q: float) -> float:
        return float(np.percentile(v, q, method="inverted_cdf"))

    out = {"queries": int(len(pos)), "localized": float(np.mean(np.isfinite(pos))),
           "median_position_cm": pct(pos, 50) * 100, "median_rotation_deg": pct(rot, 50)}
    for q in (25, 75, 90):
        out[f"p{q}_position_cm"] = pct(pos, q) * 100
    for cm in (2, 5, 10):
        out[f"within_{cm}cm_5deg"] = float(np.mean((pos <= cm / 100) & (rot <= 5.0)))
    return out


def run_peer(peer: Path, scene: str, every: int) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "peer.json"
        cmd = [sys.executable, str(peer), scene, "--json", str(out), "--query-step", str(every)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())["queries"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("map")
    add_scene_args(ap)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--variants", default=None, help="JSON {name: overrides}")
    ap.add_argument("--peer", default=str(Path(__file__).resolve().parents[2] / "shared" /
                                          "tools" / "peer_sift_lift.py"))
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--out", default="bench/results/peer.json")
    a = ap.parse_args()
    if a.seeds < 1 or a.every < 1:
        sys.exit("--seeds and --every must be at least 1")
    variants = json.loads(a.variants) if a.variants else DEFAULT_VARIANTS
    scene, images = scene_images(a)
    if a.split != "query" and not a.no_peer:
        sys.exit("the peer localizes the query split only: use --split query or --no-peer")
    m = load_map(a.map)
    imgs = [load_image(im.path) for im in images]
    localize_image(m, imgs[0], images[0].camera)  # warm-up (JIT, caches)
    res: dict = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
                 "map": a.map, "scene": a.scene, "every": a.every, "seeds": a.seeds,
                 "methods": {}}
    rows = []
    for name, ov in variants.items():
        per_seed, queries = [], []
        for s in range(a.seeds):
            over = {**ov, "pose": {**ov.get("pose", {}), "seed": s}}
            pos, rot, lat = [], [], []
            for im, img in zip(images, imgs, strict=True):
                t0 = time.perf_counter()
                r = localize_image(m, img, im.camera, over)
                lat.append((time.perf_counter() - t0) * 1e3)
                dp, dr = pose_errors(im.cam_from_world, r.cam_from_world if r.success else None)
                pos.append(dp)
                rot.append(dr)
                if s == 0:
                    queries.append({"file": im.file, "position_m": dp, "rotation_deg": dr,
                                    "refined": r.refined, "inliers": r.num_inliers,
                                    "latency_ms": lat[-1], "timings_ms": r.timings_ms})
            sm = summary(np.array(pos), np.array(rot))
            sm["latency_p50_ms"] = float(np.percentile(lat, 50))
            sm["latency_p95_ms"] = float(np.percentile(lat, 95))
            per_seed.append(sm)
        mean = {k: float(np.mean([p[k] for p in per_seed])) for k in per_seed[0]}
        res["methods"][f"scanloc-{name}"] = {"overrides": ov, "summary": mean,
                                             "per_seed": per_seed, "queries": queries}
        rows.append((f"scanloc-{name}", mean))
        print(f"  {name}: done", file=sys.stderr)
    if not a.no_peer:
        t0 = time.perf_counter()
        pq = run_peer(Path(a.peer), a.scene, a.every)
        files = [im.file for im in images]
        by_file = {q["file"]: q for q in pq}
        pos = np.array([by_file[f]["pos_m"] if by_file[f]["ok"] else math.inf for f in files])
        rot = np.array([by_file[f]["rot_deg"] if by_file[f]["ok"] else math.inf for f in files])
        sm = summary(pos, rot)
        sm["latency_p50_ms"] = float(np.median([by_file[f]["s"] for f in files]) * 1e3)
        res["methods"]["peer"] = {"summary": sm, "queries": pq,
                                  "seconds": time.perf_counter() - t0}
        rows.append(("peer", sm))
    print(f"{'method':20s} {'med cm':>7s} {'med deg':>8s} {'P25':>6s} {'P75':>6s} {'P90':>7s} "
          f"{'<2cm':>5s} {'<5cm':>5s} {'<10cm':>5s} {'loc':>5s} {'p50 ms':>7s}")
    for name, s in rows:
        print(f"{name:20s} {s['median_position_cm']:7.2f} {s['median_rotation_deg']:8.3f} "
              f"{s['p25_position_cm']:6.2f} {s['p75_position_cm']:6.2f} "
              f"{s['p90_position_cm']:7.2f} {s['within_2cm_5deg']:5.2f} "
              f"{s['within_5cm_5deg']:5.2f} {s['within_10cm_5deg']:5.2f} {s['localized']:5.2f} "
              f"{s.get('latency_p50_ms', float('nan')):7.1f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
