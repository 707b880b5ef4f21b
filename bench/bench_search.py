"""Benchmark: the Descriptor-Matcher's hyper-parameter searches on a scene's cached training set.

    .venv/bin/python bench/bench_search.py --scene SCENE --work-dir WORK \
        [--preset fast] [--searches grid,halving,halving:exact:binned] \
        [--config '{"matcher": {...}}'] [--rows-cache rows.npz] \
        --out bench/results/search.json

A search is ``grid`` or ``halving``, optionally with the coarse tree's builder after a colon
and the forest's after a second one (``halving:exact``, ``halving:binned:exact``,
``grid:binned:binned``; default: the preset's), so that builders compare in one run.

The training pairs come from the build's work directory (core.build.mapbuild's cached 3D features
and per-image pairs; only the negatives are drawn again, as a build does), so the scene must
have been built with that work dir and preset once. ``--rows-cache`` keeps the rows (X, y)
in an .npz outside the repository for the next run. Each search then trains the whole matcher
(search and final fit, core.matching.matcher.train_matcher), one after the other in this
process, and the script reports per search: the search's and the whole training's seconds,
the chosen grid points with their validation scores, and the final matcher's scores on
held-out rows (rows the final fit did not use, when the training set has more than
``fit_max_samples``): coarse tree F2, forest F0.5 and the two stages together.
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

from core.build.mapbuild import (
    STAGE_SECONDS,
    BuildContext,
    features3d_stage,
    trainingset_stage,
)
from core.build.presets import build_config
from core.config import merge_config
from core.errors import InvalidInputError
from core.io.scenes import read_scene
from core.matching.matcher import (
    DEFAULT_CONFIG,
    DescriptorMatcher,
    _fbeta,
    _subsample,
    train_matcher,
)
from core.parallel import Parallel
from core.progress import StagedProgress

HOLDOUT_ROWS = 100_000


def training_rows(scene_dir: str, work: str, cfg: dict[str, Any]
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """(X (M, D) float32, y (M,) int8, dim2d) of the scene's training set, read from the work
    directory's caches as a build does (a missing cache entry is computed and stored there)."""
    scene = read_scene(scene_dir)
    train = scene.split("train")
    st = scene.cloud_path.stat()
    shifted = tuple(scene.origin.tolist()) if np.any(scene.origin) else ()
    thin = (cfg["cloud"]["voxel_size"],) if cfg["cloud"]["voxel_size"] is not None else ()
    ctx = BuildContext(cfg, Path(work), train, (str(scene.cloud_path.resolve()), st.st_size,
                                                 st.st_mtime_ns, *shifted, *thin),
                       StagedProgress(None, STAGE_SECONDS), Parallel())
    cloud = scene.load_cloud(voxel_size=cfg["cloud"]["voxel_size"],
                             max_points=int(cfg["cloud"]["max_points"]))
    kp_xyz, desc3d, k3 = features3d_stage(ctx, cloud)
    ts = trainingset_stage(ctx, cloud.xyz, kp_xyz, desc3d, k3).ts
    X, y = ts.pairs(desc3d)
    return X, y.astype(np.int8), int(ts.pos_desc2d.shape[1])


def holdout(y: np.ndarray, mcfg: dict[str, Any]) -> np.ndarray:
    """Up to HOLDOUT_ROWS rows the final fit does not use: train_matcher's draws replayed
    (grid subsample, its permutation, then the fit subsample, from the same seed)."""
    rng = np.random.default_rng(int(mcfg["seed"]))
    g = _subsample(len(y), int(mcfg["grid_max_samples"]), y, rng)
    rng.permutation(g)
    fit = _subsample(len(y), int(mcfg["fit_max_samples"]), y, rng)
    rest = np.setdiff1d(np.arange(len(y)), fit)
    pick = np.random.default_rng(12345)
    return np.sort(pick.choice(rest, min(len(rest), HOLDOUT_ROWS), replace=False))


def scores(m: DescriptorMatcher, X: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """The final matcher on rows X (M, D), labels y (M,): each stage > 0.5 and both."""
    if len(y) == 0:
        return {}
    c = m.coarse.predict_proba(X) > 0.5
    f = m.fine.predict_proba(X) > 0.5
    out: dict[str, float] = {"rows": float(len(y))}
    for name, pred, beta in (("coarse_f2", c, 2.0), ("fine_f05", f, 0.5),
                             ("cascade_f05", c & f, 0.5)):
        fb, pr, rc = _fbeta(y, pred, beta)
        out |= {name: fb, name.split("_")[0] + "_precision": pr,
                name.split("_")[0] + "_recall": rc}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--work-dir", required=True, help="the build's work dir (stage caches)")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--config", default="{}", help="JSON overrides of the build config")
    ap.add_argument("--searches", default="grid,halving", help="comma-separated, in order")
    ap.add_argument("--rows-cache", help=".npz of the training rows (outside the repo)")
    ap.add_argument("--out", default="bench/results/search.json")
    a = ap.parse_args()
    cfg = build_config(a.preset, json.loads(a.config))
    t0 = time.perf_counter()
    if a.rows_cache and Path(a.rows_cache).is_file():
        with np.load(a.rows_cache) as z:
            X, y, dim2d = z["X"], z["y"], int(z["dim2d"])
    else:
        X, y, dim2d = training_rows(a.scene, a.work_dir, cfg)
        if a.rows_cache:
            np.savez(a.rows_cache, X=X, y=y, dim2d=np.array(dim2d))
    load_s = time.perf_counter() - t0
    print(f"{len(y)} rows ({int(y.sum())} positive) in {load_s:.0f} s", flush=True)
    out: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
        "scene": a.scene, "preset": a.preset, "config": json.loads(a.config),
        "n_rows": len(y), "load_seconds": load_s, "searches": {}}
    for s in a.searches.split(","):
        search, _, builders = s.partition(":")
        coarse_builder, _, fine_builder = builders.partition(":")
        mcfg = merge_config(DEFAULT_CONFIG, cfg["matcher"] | {"search": search}, "matcher")
        if coarse_builder:
            mcfg["coarse"] = mcfg["coarse"] | {"builder": coarse_builder}
        if fine_builder:
            mcfg["fine"] = mcfg["fine"] | {"builder": fine_builder}
        t = time.perf_counter()
        try:
            m = train_matcher(X, y, dim2d, mcfg)
        except InvalidInputError as e:
            sys.exit(f"--searches {s}: {e.message}")
        wall = time.perf_counter() - t
        hold = holdout(y, mcfg)
        rep = m.report
        res = {"seconds": wall, "search_seconds": rep["search_seconds"],
               "builder": mcfg["coarse"].get("builder", "exact"),
               "fine_builder": mcfg["fine"].get("builder", "exact"),
               "final_fit_seconds": rep["train_seconds"] - rep["search_seconds"],
               "coarse": rep["coarse"], "fine": rep["fine"],
               "coarse_grid": rep["coarse_grid"], "fine_grid": rep["fine_grid"],
               "holdout": scores(m, X[hold], y[hold])}
        out["searches"][s] = res
        c, f, f05 = rep["coarse"], rep["fine"], res["holdout"].get("fine_f05", float("nan"))
        print(f"{s:15s} {wall:7.1f} s (search {rep['search_seconds']:.1f} s)  coarse "
              f"{c['max_splits']}/{c['positive_weight']} val F2 {c.get('f2', float('nan')):.4f}"
              f"  fine {f['n_trees']}/{f['max_splits']}/{f['positive_weight']} val F0.5 "
              f"{f.get('f05', float('nan')):.4f}  holdout F0.5 {f05:.4f}", flush=True)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
