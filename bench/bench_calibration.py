"""Benchmark: confidence calibrations of one map against each other, on the same evidence.

    .venv/bin/python bench/bench_calibration.py MAP_DIR [MAP_DIR ...] --scene SCENE \
        [--split query] [--every 1] [--crops 2] [--per-source 0] [--sources A,B] \
        [--exclude 7scenes] [--seed 0] \
        --out bench/results/calibration.json

The maps must share their matcher, shortlist and lifted views (the same matcher.npz,
candidates.npz and lifted.npz checksums in map.json): they differ only in the calibration,
e.g. rebuilt from one work dir with other ``calibrate`` options or seeds
(``scanloc build-map SCENE --out OUT --work-dir WORK --config '{"calibrate": {"seed": 1}}'``
recomputes only that stage). A pose does not depend on the calibration, so every image is
localized once (with the first map, the confidence gate open) and each map's model and
success threshold are applied to the same evidence (core.pose.confidence.PoseQuality).

Images: the split's queries, ``--crops`` random crops of each (30-60 % of the side: the regime
where poses go wrong) and, with ``--per-source N``, N images of each out-of-map source of
bench/outofmap_sources.py that is not the scene's (7-Scenes frames are left out for a scene
whose images are 7-Scenes frames: pass ``--exclude``). Correct = within 10 cm and 5 deg of the
scene's pose. Reported per map: its success threshold and the features its model kept; for
queries and crops, successes, correct among successes, ECE (10 bins) and the 1-sigma coverage
of the position and rotation sigmas against the dataset's poses and every other reference the
images carry (e.g. ``map_icp``), with the factor the sigmas would need for 68 % coverage and
their rank correlation with the errors (a factor far from 1 at a correlation near 0: errors
dominated by a bias no per-query evidence shows); the out-of-map false successes.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_outofmap import choose_sources, localize_ungated
from common import add_scene_args, scene_images
from outofmap_sources import SOURCES
from scipy.stats import spearmanr

from core.build.calibrate import crop_view
from core.eval.evaluate import truth_pose
from core.io.scenes import load_image
from core.map.mapio import load_map
from core.metrics import expected_calibration_error, pose_errors
from core.pose.confidence import COVERAGE_QUANTILE, Calibration, PoseQuality

SHARED = ("matcher.npz", "candidates.npz", "lifted.npz")


def _evidence(m: Any, img: np.ndarray, cam: Any, gt: Any,
              others: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ungated result's evidence and errors against ``gt`` (the dataset's pose) and
    against each of ``others`` (further reference poses by name, e.g. ``map_icp``)."""
    res, _ = localize_ungated(m, img, cam, None)  # the pose even where the gate refuses it
    q = res.quality if res.success else None
    pose = res.cam_from_world if res.success else None
    pe, re_ = pose_errors(gt, pose) if gt is not None else (math.inf, math.inf)
    by_ref = {name: pose_errors(ref, pose) for name, ref in (others or {}).items()}
    return {"quality": q, "position_error_m": pe, "rotation_error_deg": re_,
            "correct": bool(pe <= 0.10 and re_ <= 5.0), "by_reference": by_ref}


def collect(map_dir: str, a: argparse.Namespace) -> dict[str, list[dict[str, Any]]]:
    """Evidence of every image, by kind: ``query``, ``crop``, ``out``."""
    m = load_map(map_dir)
    scene, images = scene_images(a)
    rng = np.random.default_rng(a.seed)
    out: dict[str, list[dict[str, Any]]] = {"query": [], "crop": [], "out": []}
    for im in images:
        img = load_image(im.path)
        gt = truth_pose(im, "dataset", scene.origin)
        others = {name: truth_pose(im, name, scene.origin) for name in sorted(im.references)
                  if name != "dataset"}
        out["query"].append({"name": im.file} | _evidence(m, img, im.camera, gt, others))
        for _ in range(a.crops):
            c_img, c_cam = crop_view(img, im.camera, rng, (0.3, 0.6))
            out["crop"].append({"name": im.file} | _evidence(m, c_img, c_cam, gt))
    for name in choose_sources(a)[0]:
        for img_name, img, cam in SOURCES[name].generate(a.per_source, a.seed):
            out["out"].append({"name": f"{name}/{img_name}"} | _evidence(m, img, cam, None))
    return out


def score(cal: Calibration, recs: list[dict[str, Any]], in_map: bool) -> dict[str, Any]:
    """Successes, correct among them, ECE and sigma coverage of ``cal`` on ``recs``."""
    qs: list[PoseQuality | None] = [r["quality"] for r in recs]
    conf = np.array([cal.probability(q) if q is not None else 0.0 for q in qs])
    succ = conf >= cal.success_threshold
    res: dict[str, Any] = {"images": len(recs), "successes": int(succ.sum())}
    if not in_map:
        res["max_confidence"] = float(conf.max()) if len(conf) else None
        return res
    if not recs:  # e.g. --crops 0
        return res
    corr = np.array([r["correct"] for r in recs])
    sig = np.array([cal.sigmas(q) if q is not None else (math.nan, math.nan) for q in qs]
                   ).reshape(-1, 2)
    # (position, rotation) errors (N, 2) against the dataset's poses and every other reference
    errs = {"dataset": np.array([(r["position_error_m"], r["rotation_error_deg"]) for r in recs])}
    for name in sorted({k for r in recs for k in r.get("by_reference", {})}):
        errs[name] = np.array([r["by_reference"].get(name, (math.inf, math.inf)) for r in recs])
    # 1-sigma coverage among the successes, per reference
    coverage = {name: {kind: float(np.mean(e[succ, j] <= sig[succ, j])) if succ.any() else None
                       for j, kind in enumerate(("position", "rotation"))}
                for name, e in errs.items()}
    # what would fix a miss: the factor the sigmas need for 68 % coverage, and whether they
    # rank the errors at all (Spearman; ~0 when the errors are a bias the sigma cannot see)
    diagnosis = {name: {kind: _sigma_diagnosis(e[succ, j], sig[succ, j])
                        for j, kind in enumerate(("position", "rotation"))}
                 for name, e in errs.items()}
    res |= {"correct_among_successes": int((succ & corr).sum()),
            "ece": _num(float(expected_calibration_error(conf, corr))),
            "position_sigma_coverage": coverage["dataset"]["position"],
            "sigma_coverage_by_reference": coverage,
            "sigma_diagnosis_by_reference": diagnosis,
            "median_position_sigma_m": float(np.median(sig[succ, 0])) if succ.any() else None,
            "confidences": conf.round(4).tolist(),
            "position_sigmas_m": [_num(float(v)) for v in sig[:, 0]],
            "rotation_sigmas_deg": [_num(float(v)) for v in sig[:, 1]]}
    return res


def _sigma_diagnosis(err: np.ndarray, sig: np.ndarray) -> dict[str, float | None]:
    """``factor_for_68``: what the sigmas (N,) must be multiplied by for 68 % of the errors
    (N,) to lie within 1 sigma; ``spearman``: rank correlation of sigma and error (None with
    fewer than 3 finite pairs)."""
    ok = np.isfinite(err) & np.isfinite(sig) & (sig > 0)
    if ok.sum() < 3:
        return {"factor_for_68": None, "spearman": None}
    rho = spearmanr(sig[ok], err[ok])[0]
    # the coverage the map's sigma fit aims at (core.pose.confidence.fit_sigma)
    return {"factor_for_68": float(np.quantile(err[ok] / sig[ok], COVERAGE_QUANTILE)),
            "spearman": _num(float(rho))}


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("maps", nargs="+")
    add_scene_args(ap)
    ap.add_argument("--crops", type=int, default=2)
    ap.add_argument("--per-source", type=int, default=0)
    ap.add_argument("--sources", default=",".join(SOURCES),
                    help="comma-separated out-of-map sources (bench/outofmap_sources.py)")
    ap.add_argument("--exclude", default="", help="comma-separated sources to leave out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    metas = [json.loads((Path(d) / "map.json").read_text()) for d in a.maps]
    for d, meta in zip(a.maps, metas, strict=True):
        if meta.get("calibration") is None:
            sys.exit(f"{d} has no calibration")
        if any(meta["files"].get(f) != metas[0]["files"].get(f) for f in SHARED):
            sys.exit(f"{d} does not share {', '.join(SHARED)} with {a.maps[0]}")
    t0 = time.perf_counter()
    ev = collect(a.maps[0], a)
    maps = {}
    for d, meta in zip(a.maps, metas, strict=True):
        cal = Calibration.from_dict(meta["calibration"])
        maps[d] = {"success_threshold": cal.success_threshold, "features": list(cal.features),
                   "calibrate": meta["config"]["calibrate"],
                   "query": score(cal, ev["query"], True), "crop": score(cal, ev["crop"], True),
                   "out_of_map": score(cal, ev["out"], False)}
        q, c, o = maps[d]["query"], maps[d]["crop"], maps[d]["out_of_map"]
        cov = {k: (v["position"], v["rotation"])
               for k, v in q["sigma_coverage_by_reference"].items()}
        fac = {k: (v["position"]["factor_for_68"], v["rotation"]["factor_for_68"])
               for k, v in q["sigma_diagnosis_by_reference"].items()}
        print(f"{d}: threshold {cal.success_threshold:.3f}; queries {q['successes']}/"
              f"{q['images']} succeed, {q['correct_among_successes']} correct, ECE "
              f"{q['ece']}, sigma coverage (position, rotation) {cov}, factor for 68 % "
              f"{fac}; crops "
              f"{c['successes']}/{c['images']}, {c.get('correct_among_successes', 0)} correct; "
              f"out-of-map {o['successes']}/{o['images']}")
    doc = {"machine": {"platform": platform.platform(), "python": platform.python_version()},
           "scene": a.scene, "split": a.split, "every": a.every, "crops": a.crops,
           "per_source": a.per_source, "seconds": time.perf_counter() - t0, "maps": maps,
           "errors": {k: [{"name": r["name"], "position_error_m": _num(r["position_error_m"]),
                           "rotation_error_deg": _num(r["rotation_error_deg"]),
                           "by_reference": {n: [_num(e[0]), _num(e[1])]
                                            for n, e in r["by_reference"].items()}}
                          for r in v]
                      for k, v in ev.items() if k != "out"}}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
