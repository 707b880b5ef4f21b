"""Tiled vs untiled 3D features on a cloud: time, keypoints, agreement and peak memory.

Each run (untiled, then each tile size) is a separate process, so its peak resident memory
(ru_maxrss, which includes reading the cloud) is its own. Writes bench/results/tiles.json.

    .venv/bin/python bench/bench_tiles.py --cloud scenes/rk3/cloud.ply --tiles 1.5 3
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run_one(cloud: str, preset: str, tile_m: float | None, out: str) -> None:
    """Child: extract features (tiled if tile_m), save them and print a JSON record."""
    sys.path.insert(0, str(ROOT))
    from core.build.presets import build_config
    from core.features import features3d, tiles
    from core.io import clouds

    cfg = dict(build_config(preset)["features3d"])
    cfg["tile_m"] = tile_m
    pc = clouds.read_cloud(Path(cloud))
    rss_cloud = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    kp = features3d.extract_3d(pc.xyz, pc.rgb, cfg)
    sec = time.perf_counter() - t0
    np.savez(out, xyz=kp.xyz, desc=kp.descriptors, scale=kp.scale, response=kp.response)
    print(json.dumps({"tile_m": tile_m, "seconds": round(sec, 2), "n_points": len(pc.xyz),
                      "n_keypoints": len(kp), "margin_m": round(tiles.margin_m(cfg), 4),
                      "peak_rss_mb_after_reading_cloud": round(rss_cloud, 1),
                      "peak_rss_mb": round(resource.getrusage(
                          resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}))


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, object]:
    """Agreement of run b with the untiled run a."""
    same = all(np.array_equal(a[k], b[k]) for k in ("xyz", "desc", "scale", "response"))
    out: dict[str, object] = {"identical": bool(same)}
    if not same:
        from scipy.spatial import cKDTree

        d, j = cKDTree(b["xyz"]).query(a["xyz"], distance_upper_bound=1e-3)
        hit = np.isfinite(d)
        out.update({"matched_within_1mm": int(hit.sum()), "only_untiled": int((~hit).sum()),
                    "only_tiled": int(len(b["xyz"]) - len(set(j[hit].tolist()))),
                    "descriptor_max_abs_diff": float(np.abs(
                        a["desc"][hit] - b["desc"][j[hit]]).max()) if hit.any() else None})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cloud", required=True,
                    help="a scene's cloud file, e.g. scenes/rk3/cloud.ply")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--tiles", type=float, nargs="+", default=[1.5, 3.0])
    ap.add_argument("--out", default=str(ROOT / "bench/results/tiles.json"))
    ap.add_argument("--child", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-untiled", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--npz", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_untiled or args.child is not None:
        run_one(args.cloud, args.preset, args.child, args.npz)
        return
    runs, feats = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for tile in [None, *args.tiles]:
            npz = f"{tmp}/{tile}.npz"
            cmd = [sys.executable, __file__, "--cloud", args.cloud, "--preset", args.preset,
                   "--npz", npz] + (["--child-untiled"] if tile is None else
                                    ["--child", str(tile)])
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode:
                runs.append({"tile_m": tile, "error": res.stderr.strip().splitlines()[-1]})
                print(runs[-1], flush=True)
                continue
            rec = json.loads(res.stdout.strip().splitlines()[-1])
            feats[tile] = dict(np.load(npz))
            if tile is not None and None in feats:
                rec["agreement"] = compare(feats[None], feats[tile])
            runs.append(rec)
            print(rec, flush=True)
    result = {"cloud": args.cloud, "preset": args.preset, "runs": runs,
              "machine": "2 cores shared with other engineers' long-running jobs: timings are "
                         "noisy upper bounds"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
