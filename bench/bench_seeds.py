"""Benchmark: accuracy averaged over the pose stage's random seeds, paired between maps.

    .venv/bin/python bench/bench_seeds.py MAP_DIR [MAP_DIR ...] --scene SCENE \
        [--split query] [--every 1] [--seeds 10] [--cache bench/results/matches] \
        [--pose '{"threshold_px": 12}'] [--out bench/results/seeds.json]

A run of ``bench_localize.py`` is one draw of the robust pose search (MLESAC samples from a
seeded RNG): with a few dozen queries its median error moves with the seed by about as much
as presets differ. Here the matches of every query are computed once per map
(``core.query.localize.match_image``, cached on disk under ``--cache`` so that an interrupted run of
the slow paper preset resumes), then the map's pose stage (``core.pose.estimate.estimate_pose``, its
stored config, or that config with the ``--pose`` overrides for every map) runs with seeds
0..N-1. Reported per map: median position / rotation and the
fraction within (5 cm, 5 deg) per seed (the definitions of ``core.metrics.summarize``), their
mean and spread over seeds; with two or more maps, each map minus the first, averaged over
seeds, with a 95 % paired bootstrap interval over queries.

It measures the pose stage only: the guided refinement (core.pose.refine) is not run; for
seed-averaged accuracy with it, use ``bench_peer.py --seeds N`` (which localizes in full).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
from common import add_scene_args, metrics, scene_images

from core.config import merge_config
from core.errors import InvalidInputError
from core.geometry import Camera
from core.io.scenes import SceneImage, load_image
from core.map.mapio import Map, load_map
from core.metrics import pose_errors
from core.pose.estimate import estimate_pose
from core.query.config import map_config
from core.query.localize import match_image

METRICS = ("median_position_m", "median_rotation_deg", "within_5cm_5deg")


def cached_matches(m: Map, map_dir: Path, images: list[SceneImage], cache: Path
                   ) -> list[dict]:
    """Matches per image of map ``m`` (loaded from ``map_dir``): arrays + camera, computed
    once and kept in ``cache``."""
    key = hashlib.sha256((map_dir / "map.json").read_bytes()).hexdigest()[:12]
    folder = cache / f"{map_dir.name}-{key}"
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, im in enumerate(images):
        path = folder / (re.sub(r"[^A-Za-z0-9._-]", "_", im.file) + ".npz")
        if not path.exists():
            t0 = time.perf_counter()
            mt = match_image(m, load_image(im.path), im.camera)
            c = mt.camera
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, points2d=mt.points2d, points3d=mt.points3d, probability=mt.probability,
                     camera=np.array([c.fx, c.fy, c.cx, c.cy, c.width, c.height], float),
                     seconds=time.perf_counter() - t0)
            tmp.replace(path)
            print(f"  {map_dir.name}: matched {i + 1}/{len(images)} {im.file} "
                  f"({len(mt.points2d)} matches, {time.perf_counter() - t0:.1f} s)", flush=True)
        with np.load(path) as z:
            out.append({k: z[k] for k in z.files})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("maps", nargs="+")
    add_scene_args(ap)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--bootstrap", type=int, default=2000)
    ap.add_argument("--cache", default="bench/results/matches")
    ap.add_argument("--pose", default="{}", help="pose-stage options over each map's (JSON)")
    ap.add_argument("--out", default="bench/results/seeds.json")
    a = ap.parse_args()
    try:
        pose_overrides = json.loads(a.pose)
    except json.JSONDecodeError as e:
        sys.exit(f"--pose is not valid JSON: {e}")
    if not isinstance(pose_overrides, dict):
        sys.exit("--pose must be a JSON object of pose options")
    _, images = scene_images(a)
    if a.seeds < 1:
        sys.exit("--seeds must be at least 1")
    names, errs, report = [], [], {}
    for md in map(Path, a.maps):
        if not (md / "map.json").is_file():
            sys.exit(f"{md} is not a map directory (no map.json)")
        m = load_map(md)
        matches = cached_matches(m, md, images, Path(a.cache))
        try:
            pose_cfg = merge_config(map_config(m.meta["config"])["pose"], pose_overrides, "--pose")
        except InvalidInputError as e:
            sys.exit(str(e))
        pos = np.full((a.seeds, len(images)), np.inf)
        rot = np.full((a.seeds, len(images)), np.inf)
        for s in range(a.seeds):
            for q, (im, mt) in enumerate(zip(images, matches, strict=True)):
                if len(mt["points2d"]) < 4:
                    continue
                cam = Camera(*mt["camera"][:4], int(mt["camera"][4]), int(mt["camera"][5]))
                est = estimate_pose(mt["points2d"], mt["points3d"], cam, {**pose_cfg, "seed": s},
                                    prior=mt["probability"])
                pos[s, q], rot[s, q] = pose_errors(im.cam_from_world,
                                                   est.cam_from_world if est else None)
        per_seed = metrics(pos, rot)
        names.append(md.name)
        errs.append((pos, rot))
        report[md.name] = {"per_seed": [dict(zip(METRICS, r.tolist(), strict=True))
                                        for r in per_seed],
                           "mean": dict(zip(METRICS, per_seed.mean(0).tolist(), strict=True)),
                           "std": dict(zip(METRICS, per_seed.std(0).tolist(), strict=True)),
                           "position_error_m": pos.tolist(), "rotation_error_deg": rot.tolist()}
    print(f"{len(images)} queries, seeds 0..{a.seeds - 1}: mean over seeds (min-max)")
    print(f"{'map':<24} {'median position':>24} {'median rotation':>24} {'5cm5deg':>20}")
    for n in names:
        ps = np.array([[r[k] for k in METRICS] for r in report[n]["per_seed"]])
        ps[:, [0, 2]] *= 100.0  # cm, %
        cells = [f"{ps[:, j].mean():.{d}f} ({ps[:, j].min():.{d}f}-{ps[:, j].max():.{d}f}) {u}"
                 for j, d, u in ((0, 2, "cm"), (1, 3, "deg"), (2, 1, "%"))]
        print(f"{n:<24} " + " ".join(f"{c:>24}" for c in cells))
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(images), (a.bootstrap, len(images)))
    diffs = {}
    for n, (pos, rot) in zip(names[1:], errs[1:], strict=True):
        p0, r0 = errs[0]
        d = (metrics(pos, rot) - metrics(p0, r0)).mean(0)
        boot = (metrics(pos[:, idx], rot[:, idx]) - metrics(p0[:, idx], r0[:, idx])).mean(0)
        # unlocalized queries are infinite errors: a resample where both medians are infinite
        # has no difference (inf - inf), and percentiles are observed values, never interpolated
        boot = np.where(np.isnan(boot), 0.0, boot)
        lo, hi = np.percentile(boot, [2.5, 97.5], axis=0, method="inverted_cdf")
        diffs[f"{n} - {names[0]}"] = {k: {"mean": float(d[j]), "ci95": [float(lo[j]), float(hi[j])]}
                                      for j, k in enumerate(METRICS)}
        print(f"{n} - {names[0]} (seed-averaged, 95 % paired bootstrap over queries): "
              f"position {d[0] * 100:+.2f} cm [{lo[0] * 100:+.2f}, {hi[0] * 100:+.2f}], "
              f"rotation {d[1]:+.3f} deg [{lo[1]:+.3f}, {hi[1]:+.3f}], "
              f"5cm5deg {d[2] * 100:+.1f} % [{lo[2] * 100:+.1f}, {hi[2] * 100:+.1f}]")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"scene": a.scene, "split": a.split, "every": a.every,
                               "pose_overrides": pose_overrides,
                               "files": [im.file for im in images], "seeds": a.seeds,
                               "maps": report, "differences": diffs}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
