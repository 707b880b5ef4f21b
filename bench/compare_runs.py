"""Paired comparison of two localization runs on the same queries (bench_localize JSON).

    .venv/bin/python bench/compare_runs.py RUN_A.json:MAP_KEY RUN_B.json:MAP_KEY \
        --out bench/results/compare.json

MAP_KEY is the key under "maps" (the map directory name, or "name/variant"). Queries are paired
by file. Prints both runs' medians and (5 cm, 5 deg) fractions, and the 95 % paired-bootstrap
interval of each difference B - A: with a few dozen queries, a difference of medians whose
interval contains 0 is not a measured difference.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from common import metrics


def load(spec: str) -> tuple[str, dict[str, dict]]:
    path, _, key = spec.rpartition(":")
    if not path:
        sys.exit(f"expected RUN.json:MAP_KEY, got {spec!r}")
    try:
        maps = json.loads(Path(path).read_text())["maps"]
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"cannot read {path}: {e}")
    if key not in maps:
        sys.exit(f"{path} has no map {key!r}; it has {sorted(maps)}")
    return key, {q["file"]: q for q in maps[key]["queries"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--bootstrap", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    args = ap.parse_args()
    name_a, qa = load(args.a)
    name_b, qb = load(args.b)
    files = sorted(set(qa) & set(qb))
    if not files:
        sys.exit("the two runs share no queries")

    def errors(q: dict[str, dict]) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array([q[f]["position_error_m"] if q[f]["success"] else np.inf for f in files])
        rot = np.array([q[f]["rotation_error_deg"] if q[f]["success"] else np.inf for f in files])
        return pos, rot

    pa, ra = errors(qa)
    pb, rb = errors(qb)
    ma, mb = metrics(pa, ra), metrics(pb, rb)
    rng = np.random.default_rng(args.seed)
    idx = rng.integers(0, len(files), (args.bootstrap, len(files)))
    diff = metrics(pb[idx], rb[idx]) - metrics(pa[idx], ra[idx])
    lo, hi = np.percentile(diff, [2.5, 97.5], axis=0)
    names = ("median position m", "median rotation deg", "within 5 cm 5 deg")
    print(f"{len(files)} paired queries; A = {name_a}, B = {name_b}")
    print(f"{'metric':22s} {'A':>9s} {'B':>9s} {'B - A':>9s}   95 % interval of B - A")
    out = {"a": args.a, "b": args.b, "queries": len(files), "metrics": {}}
    for k, n in enumerate(names):
        d = mb[k] - ma[k]
        print(f"{n:22s} {ma[k]:9.4f} {mb[k]:9.4f} {d:+9.4f}   [{lo[k]:+.4f}, {hi[k]:+.4f}]")
        out["metrics"][n] = {"a": float(ma[k]), "b": float(mb[k]), "b_minus_a": float(d),
                             "ci95": [float(lo[k]), float(hi[k])]}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
