"""Benchmark: fast-preset latency and memory as the map grows (20k -> 100k -> 1M keypoints).

    .venv/bin/python bench/bench_scaling.py MAP_DIR --scene SCENE \
        [--sizes 20000 100000 1000000] [--out bench/results/scaling.json]

A real map is grown to each size with distractor 3D keypoints: positions far outside the
scene, RIFT descriptors drawn from the map's own (shuffled across keypoints), and one
candidate-index entry each, a SIFT descriptor from a *different* scene (``--distractor-scene``,
default the synthetic demo scene rendered on the fly) so that the shortlist has to search
through realistic confusers. The scene's queries are localized at each size; latency p50/p95,
accuracy, and memory of the map's arrays and index are reported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from core.eval.evaluate import evaluate
from core.features.features2d import extract_2d
from core.io.scenes import load_image, read_scene
from core.map.mapio import Map, load_map
from core.matching.candidates import CandidateIndex, _make_index


def distractor_descriptors(scene_dir: Path | None, n: int, rng: np.random.Generator) -> np.ndarray:
    if scene_dir is None:
        from core.datasets.synthetic import make_demo_scene

        scene_dir = Path(tempfile.mkdtemp()) / "distractors"
        make_demo_scene(scene_dir, seed=11)
    descs = [extract_2d(load_image(im.path)).descriptors for im in read_scene(scene_dir).images]
    pool = np.concatenate(descs)
    pick = rng.integers(0, len(pool), n)
    noisy = pool[pick] + rng.normal(0, 0.02, (n, pool.shape[1])).astype(np.float32)
    return (noisy / np.linalg.norm(noisy, axis=1, keepdims=True)).astype(np.float32)


def grow(m: Map, size: int, pool2d: np.ndarray, rng: np.random.Generator) -> Map:
    extra = max(0, size - m.n_keypoints)
    if extra == 0 or m.candidates is None:
        return m
    xyz = np.vstack([m.xyz, rng.uniform(100, 200, (extra, 3))])
    desc3d = np.vstack([m.descriptors, m.descriptors[rng.integers(0, m.n_keypoints, extra)]])
    c = m.candidates
    cdesc = np.vstack([c.desc, pool2d[:extra]])
    ckp = np.r_[c.kp3d, np.arange(m.n_keypoints, size)]
    t0 = time.perf_counter()
    index = _make_index(cdesc, c.config)
    print(f"  index over {len(cdesc)} descriptors built in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    cand = CandidateIndex(cdesc, ckp, c.config, index)
    return dataclasses.replace(m, xyz=xyz, descriptors=desc3d, candidates=cand)


def memory_mb(m: Map) -> float:
    import faiss

    n = m.xyz.nbytes + m.descriptors.nbytes
    n += sum(a.nbytes for a in m.matcher.arrays().values())
    if m.candidates is not None:
        n += m.candidates.desc.nbytes + m.candidates.kp3d.nbytes
        n += faiss.serialize_index(m.candidates.index).nbytes
    return n / 2**20


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("map_dir")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[20_000, 100_000, 1_000_000])
    ap.add_argument("--distractor-scene", type=Path, default=None)
    ap.add_argument("--out", default="bench/results/scaling.json")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    base = load_map(a.map_dir)
    pool = distractor_descriptors(a.distractor_scene, max(a.sizes), rng)
    rows = []
    for size in sorted(a.sizes):
        m = grow(base, size, pool, rng)
        ev = evaluate(m, a.scene)
        s = ev["summary"]
        cand = [q["timings_ms"].get("candidates", 0.0) for q in ev["queries"]]
        rows.append({"n_keypoints3d": m.n_keypoints,
                     "n_index": 0 if m.candidates is None else len(m.candidates.desc),
                     "memory_mb": memory_mb(m), "latency_ms_p50": s["latency_ms_p50"],
                     "latency_ms_p95": s["latency_ms_p95"],
                     "candidates_ms_p50": float(np.percentile(cand, 50)),
                     "localized_fraction": s["localized_fraction"],
                     "median_position_m": s["median_position_m"],
                     "median_rotation_deg": s["median_rotation_deg"]})
        print(json.dumps(rows[-1]), file=sys.stderr)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"map": a.map_dir, "scene": a.scene, "rows": rows},
                                      indent=1))
    print(f"{'keypoints':>10} {'index':>9} {'MB':>7} {'p50 ms':>7} {'p95 ms':>7} {'cand ms':>7} "
          f"{'loc%':>5} {'med cm':>6} {'med deg':>7}")
    for r in rows:
        print(f"{r['n_keypoints3d']:>10} {r['n_index']:>9} {r['memory_mb']:7.0f} "
              f"{r['latency_ms_p50']:7.0f} {r['latency_ms_p95']:7.0f} "
              f"{r['candidates_ms_p50']:7.1f} "
              f"{r['localized_fraction'] * 100:5.1f} {r['median_position_m'] * 100:6.2f} "
              f"{r['median_rotation_deg']:7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
