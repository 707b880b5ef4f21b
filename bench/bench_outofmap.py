"""Benchmark: false successes on images not of the map's scene, and calibration on its queries.

    .venv/bin/python bench/bench_outofmap.py --map MAP_DIR \
        [--sources synthetic,sklearn,7scenes,procedural] [--exclude 7scenes] \
        [--per-source 50] [--seed 0] [--scene SCENE_DIR --split query --every 1] \
        [--crops N] [--variants default|NAME,NAME] \
        [--overrides JSON] --out bench/results/outofmap.json [--plot reliability.png]

Out-of-map part: ``--per-source`` images of each source of bench/outofmap_sources.py (minus
``--exclude``, e.g. 7scenes against a 7-Scenes map; sources without data are skipped) are
localized; any success is false. Reported per source and overall: the false-success rate
(successes / images) with its Wilson 95 % upper bound, and each false success's confidence
and inlier count.

Every image is localized with the confidence gate open (``localize.min_confidence`` 0), so
that a pose the gate refuses is still scored; "success" is then what the service would report
(confidence >= the map's success threshold, or ``--overrides``' min_confidence).

In-map part (with ``--scene``): the split's queries (``--crops``: and random crops of them;
``--variants``: and each query as other cameras deliver it, bench/cameras_variants.py).
Correct = the pose found, reported or refused, is within 10 cm and 5 deg of the scene's pose
(core.metrics.pose_errors); an image without a pose is incorrect. Reported: success
rate, the fraction correct among successes, the fraction of correct poses that succeed,
the ECE (10 bins) and reliability table of ``confidence`` against correctness over all
queries, and, for results that carry
``position_sigma_m`` / ``rotation_sigma_deg``, the 1-sigma coverage: the fraction of successful
queries whose position (rotation) error is at most that sigma. ``combined`` adds the out-of-map
images (all incorrect) to the queries: its ECE depends on the mix, so read it with the counts.

``--plot``: a PNG (matplotlib, Agg) with the reliability diagram of the in-map queries
(accuracy vs mean confidence per bin, the diagonal, bin counts) and histograms of the
confidences of in-map and out-of-map images.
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
from cameras_variants import DEFAULT, VARIANTS, Query
from outofmap_sources import SOURCES

from core.build.calibrate import crop_view
from core.eval.evaluate import truth_pose
from core.geometry import Camera, Pose
from core.io.scenes import load_image, read_scene
from core.map.mapio import Map, load_map
from core.metrics import expected_calibration_error, pose_errors, reliability, wilson_upper
from core.query.localize import LocalizationResult, localize_image

MAX_POS_M, MAX_ROT_DEG = 0.10, 5.0  # "correct": within (10 cm, 5 deg)
BINS = 10


def _sigma(res: LocalizationResult, name: str) -> float | None:
    v = getattr(res, name, None)  # the sigma fields are new: absent in older results
    return float(v) if v is not None and math.isfinite(v) else None


def localize_ungated(m: Map, img: np.ndarray, cam: Camera, overrides: dict[str, Any] | None
                     ) -> tuple[LocalizationResult, bool]:
    """The result with its pose even when the confidence gate would refuse it (so that the
    confidence can be scored against the pose's real error), and whether the service would
    report a success: confidence >= the request's min_confidence or the map's threshold."""
    gate = ((overrides or {}).get("localize") or {}).get("min_confidence")
    if gate is None:
        gate = m.calibration.success_threshold if m.calibration is not None else 0.5
    ov = dict(overrides or {})
    ov["localize"] = dict(ov.get("localize") or {}) | {"min_confidence": 0.0}
    res = localize_image(m, img, cam, ov)
    return res, bool(res.success and res.confidence >= gate)


def record(res: LocalizationResult, success: bool | None = None) -> dict[str, Any]:
    """The fields of one result this benchmark keeps; sigmas None when absent or not finite.
    ``pose_found``: the pose stage returned a pose (inliers > 0), whether or not it passed."""
    return {"success": bool(res.success if success is None else success),
            "confidence": float(res.confidence),
            "pose_found": int(res.num_inliers) > 0,
            "num_inliers": int(res.num_inliers), "num_matches": int(res.num_matches),
            "num_keypoints": int(res.num_keypoints), "reason": res.reason,
            "success_threshold": getattr(res, "success_threshold", None),
            "confidence_model": getattr(res, "confidence_model", None),
            "position_sigma_m": _sigma(res, "position_sigma_m"),
            "rotation_sigma_deg": _sigma(res, "rotation_sigma_deg")}


def rate(k: int, n: int) -> dict[str, Any]:
    """Successes ``k`` of ``n`` images: the rate and its Wilson 95 % upper bound."""
    return {"images": n, "false_successes": k, "false_success_rate": k / n if n else math.nan,
            "wilson_upper_95": wilson_upper(k, n)}


def run_outofmap(m: Map, names: list[str], per_source: int, seed: int,
                 overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Localize ``per_source`` images of each named source; per-source and overall rates."""
    per: dict[str, Any] = {}
    for name in names:
        recs: list[dict[str, Any]] = []
        for img_name, img, cam in SOURCES[name].generate(per_source, seed):
            t0 = time.perf_counter()
            res, ok = localize_ungated(m, img, cam, overrides)
            recs.append({"name": img_name, "latency_ms": (time.perf_counter() - t0) * 1e3}
                        | record(res, ok))
        false = [{"name": r["name"], "confidence": r["confidence"],
                  "num_inliers": r["num_inliers"], "num_matches": r["num_matches"]}
                 for r in recs if r["success"]]
        conf = np.array([r["confidence"] for r in recs])
        per[name] = rate(len(false), len(recs)) | {
            "poses_found": sum(r["pose_found"] for r in recs),
            "false_success_details": false,
            "max_confidence": float(conf.max()) if len(conf) else math.nan,
            "confidence_p90": float(np.percentile(conf, 90)) if len(conf) else math.nan,
            "images_detail": recs}
    every = [r for s in per.values() for r in s["images_detail"]]
    overall = rate(sum(r["success"] for r in every), len(every)) | {
        "poses_found": sum(r["pose_found"] for r in every),
        "max_confidence": max((r["confidence"] for r in every), default=math.nan)}
    return {"overall": overall, "sources": per}


def coverage(recs: list[dict[str, Any]], err_key: str, sigma_key: str) -> dict[str, Any] | None:
    """Fraction of successful queries with a sigma whose error is <= the sigma (1-sigma
    coverage; about 0.68 for a calibrated Gaussian-like sigma) and the median error / sigma,
    or None when no successful query carries the sigma."""
    have = [r for r in recs if r["success"] and r[sigma_key] is not None]
    if not have:
        return None
    inside = sum(r[err_key] <= r[sigma_key] for r in have)
    ratio = [r[err_key] / r[sigma_key] if r[sigma_key] > 0 else math.inf for r in have]
    return {"queries": len(have), "within_1_sigma": inside / len(have),
            "median_sigma": float(np.median([r[sigma_key] for r in have])),
            "median_error_over_sigma": float(np.median(ratio))}


def run_inmap(m: Map, scene_dir: str, split: str, every: int,
              overrides: dict[str, Any] | None, crops: int = 0, seed: int = 0,
              variants: tuple[str, ...] = ()) -> dict[str, Any]:
    """Localize the split's queries (and ``crops`` random crops of each, 30-60 % of the side,
    in ``crops``: the regime where poses go wrong; and each query as the other cameras of
    ``variants`` deliver it, bench/cameras_variants.py); success rate, accuracy, calibration
    and sigma coverage. A pose refused by the gate or the intrinsics checks is scored too."""
    scene = read_scene(scene_dir)
    images = scene.split(split)[:: max(1, every)]
    if not images:
        sys.exit(f"the scene has no images in split {split!r}")
    rng = np.random.default_rng(seed)
    recs: list[dict[str, Any]] = []
    crop_recs: list[dict[str, Any]] = []
    var_recs: dict[str, list[dict[str, Any]]] = {v: [] for v in variants}
    for i, im in enumerate(images):
        img = load_image(im.path)
        # the truth in the scan's own frame, as localize answers (georeferenced scenes)
        gt = truth_pose(im, "dataset", scene.origin)
        views = [(img, im.camera, recs, gt)] + [
            (*crop_view(img, im.camera, rng, (0.3, 0.6)), crop_recs, gt) for _ in range(crops)]
        for name in variants:
            shot = VARIANTS[name].make(Query(img, im.camera, i))
            if shot.reported is not None:  # the truth turns with a portrait camera frame
                views.append((shot.image, shot.reported, var_recs[name],
                              None if gt is None else Pose(shot.frame @ gt.R, shot.frame @ gt.t)))
        for v_img, v_cam, out, v_gt in views:
            res, ok = localize_ungated(m, v_img, v_cam, overrides)
            dp, dr = pose_errors(v_gt, res.cam_from_world)
            # correct: the pose found (reported or refused) is within the bounds
            out.append({"file": im.file, "position_error_m": dp, "rotation_error_deg": dr,
                        "correct": bool(dp <= MAX_POS_M and dr <= MAX_ROT_DEG)}
                       | record(res, ok))
    summary = _inmap_summary(recs)
    if crops:
        summary["crops"] = _inmap_summary(crop_recs)
        summary["with_crops"] = _inmap_summary(recs + crop_recs)
    if variants:
        summary["variants"] = {name: _inmap_summary(v) for name, v in var_recs.items()}
        summary["all_variants"] = _inmap_summary([r for v in var_recs.values() for r in v])
    return summary


def _inmap_summary(recs: list[dict[str, Any]]) -> dict[str, Any]:
    conf = np.array([r["confidence"] for r in recs])
    ok = np.array([r["correct"] for r in recs], bool)
    succ = np.array([r["success"] for r in recs], bool)
    return {
        "queries": len(recs), "success_rate": float(succ.mean()) if len(recs) else math.nan,
        "correct_rate": float(ok.mean()) if len(recs) else math.nan,
        "correct_among_successes": float(ok[succ].mean()) if succ.any() else math.nan,
        "success_among_correct": float(succ[ok].mean()) if ok.any() else math.nan,
        "successes": int(succ.sum()), "wrong_successes": int((succ & ~ok).sum()),
        "correct": int(ok.sum()),
        "ece": expected_calibration_error(conf, ok, BINS),
        "reliability": reliability(conf, ok, BINS),
        "position_coverage": coverage(recs, "position_error_m", "position_sigma_m"),
        "rotation_coverage": coverage(recs, "rotation_error_deg", "rotation_sigma_deg"),
        "queries_detail": recs,
    }


def plot(path: str, inmap: dict[str, Any] | None, out_conf: dict[str, np.ndarray]) -> None:
    """Reliability diagram (left) and confidence histograms (right) to a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    if inmap is not None:
        inmap = inmap.get("with_crops", inmap)
        t = inmap["reliability"]
        edges = np.array(t["edges"])
        acc = [a if a is not None else 0.0 for a in t["accuracy"]]
        ax.bar(edges[:-1], acc, width=np.diff(edges), align="edge", alpha=0.35,
               edgecolor="C0", label="accuracy per bin")
        filled = [i for i, n in enumerate(t["count"]) if n]
        mc = [t["mean_confidence"][i] for i in filled]
        ax.plot(mc, [t["accuracy"][i] for i in filled], "o-", color="C0",
                label="at mean confidence")
        for i in filled:  # bin counts along the bottom
            ax.annotate(f"n={t['count'][i]}", ((edges[i] + edges[i + 1]) / 2, 0.02),
                        ha="center", fontsize=7)
        ax.set_title(f"in-map images: ECE {inmap['ece']:.3f} ({inmap['queries']} images)")
    else:
        ax.set_title("no in-map queries (--scene)")
    ax.set(xlim=(0, 1), ylim=(0, 1.03), xlabel="confidence",
           ylabel=f"fraction within {MAX_POS_M * 100:.0f} cm, {MAX_ROT_DEG:.0f} deg")
    ax.legend(loc="upper left", fontsize=8)
    hist_bins = np.linspace(0, 1, 21)
    if inmap is not None:
        bx.hist([r["confidence"] for r in inmap["queries_detail"]], hist_bins, alpha=0.6,
                label=f"in-map ({inmap['queries']})")
    if out_conf:
        allc = np.concatenate(list(out_conf.values()))
        bx.hist(allc, hist_bins, alpha=0.6, label=f"out-of-map ({len(allc)})")
    bx.set_yscale("log")
    bx.set_ylim(bottom=0.7)
    bx.set(xlabel="confidence", ylabel="images", title="confidence histogram")
    bx.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def variant_names(spec: str) -> tuple[str, ...]:
    """The camera variants of ``--variants`` (exits on an unknown name or a rendered one)."""
    names = [n for n in spec.split(",") if n]
    if names == ["default"]:
        names = [n for n in DEFAULT if not VARIANTS[n].rendered and n != "as-captured"]
    bad = [n for n in names if n not in VARIANTS or VARIANTS[n].rendered]
    if bad:
        sys.exit(f"--variants: unknown or rendered (needs a synthetic scene): {bad}")
    return tuple(names)


def choose_sources(a: argparse.Namespace) -> tuple[list[str], dict[str, str]]:
    """The sources to run, and those skipped with why."""
    wanted = [s for s in a.sources.split(",") if s]
    excluded = {s for s in a.exclude.split(",") if s}
    unknown = sorted((set(wanted) | excluded) - set(SOURCES))
    if unknown:
        sys.exit(f"unknown source(s) {unknown}; known: {sorted(SOURCES)}")
    skipped = {s: "excluded (--exclude)" for s in wanted if s in excluded}
    skipped |= {s: "no data here" for s in wanted if s not in excluded
                and not SOURCES[s].available()}
    return [s for s in wanted if s not in skipped], skipped


def print_report(res: dict[str, Any]) -> None:
    print(f"{'source':<12} {'images':>6} {'poses':>5} {'false':>5} {'rate':>6} {'wilson95':>8} "
          f"{'maxconf':>7}  false successes (confidence / inliers)")
    rows = [*res["outofmap"]["sources"].items(), ("overall", res["outofmap"]["overall"])]
    for name, s in rows:
        det = ", ".join(f"{d['confidence']:.2f}/{d['num_inliers']}"
                        for d in s.get("false_success_details", [])[:8])
        more = len(s.get("false_success_details", [])) - 8
        det += f", ... (+{more})" if more > 0 else ""
        found, top = s.get("poses_found", ""), s.get("max_confidence", math.nan)
        print(f"{name:<12} {s['images']:>6} {found:>5} {s['false_successes']:>5} "
              f"{s['false_success_rate']:>6.1%} {s['wilson_upper_95']:>8.1%} {top:>7.3f}  {det}")
    for name, why in res["skipped_sources"].items():
        print(f"{name:<12} skipped: {why}")
    im = res.get("inmap")
    if im:
        print(f"in-map: {im['queries']} queries, success {im['success_rate']:.1%}, correct "
              f"{im['correct_rate']:.1%} (among successes {im['correct_among_successes']:.1%}; "
              f"of the correct poses {im['success_among_correct']:.1%} succeed), "
              f"ECE({BINS}) {im['ece']:.3f}")
        t = im["reliability"]
        for i, n in enumerate(t["count"]):
            if n:
                close = "]" if i == BINS - 1 else ")"
                print(f"  conf [{t['edges'][i]:.1f}, {t['edges'][i + 1]:.1f}{close} n={n:<4} "
                      f"mean conf {t['mean_confidence'][i]:.3f} accuracy {t['accuracy'][i]:.3f}")
        for key in ("position_coverage", "rotation_coverage"):
            c = im[key]
            print(f"  {key}: " + ("no sigmas in the results" if c is None else
                                  f"{c['within_1_sigma']:.1%} of {c['queries']} within 1 sigma, "
                                  f"median error / sigma {c['median_error_over_sigma']:.2f}"))
        rows = [(key, im.get(key)) for key in ("crops", "with_crops", "all_variants")]
        rows += list((im.get("variants") or {}).items())
        for key, c in rows:
            if c:
                print(f"{key}: {c['queries']} images, correct {c['correct']}, of them "
                      f"{c['success_among_correct']:.1%} succeed; {c['wrong_successes']} of "
                      f"{c['successes']} successes wrong, ECE({BINS}) {c['ece']:.3f}")
        print(f"combined (in-map + out-of-map as incorrect): ECE {res['combined']['ece']:.3f} "
              f"over {res['combined']['images']} images")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--map", required=True, help="map directory (core.map.mapio.load_map)")
    ap.add_argument("--sources", default=",".join(SOURCES),
                    help=f"comma-separated, of {sorted(SOURCES)}")
    ap.add_argument("--exclude", default="", help="sources of the map's own scene, e.g. 7scenes")
    ap.add_argument("--per-source", type=int, default=50, help="images per source")
    ap.add_argument("--seed", type=int, default=0, help="seed of every source")
    ap.add_argument("--scene", help="scene of the map, for the in-map queries (optional)")
    ap.add_argument("--split", default="query")
    ap.add_argument("--every", type=int, default=1, help="use every n-th image of the split")
    ap.add_argument("--overrides", default="{}", help="JSON query-time config overrides")
    ap.add_argument("--crops", type=int, default=0,
                    help="also localize this many random crops of each query (30-60 %% of the "
                         "side): a harder in-map set for the reliability diagram")
    ap.add_argument("--variants", default="",
                    help="also localize each query as these cameras deliver it (comma-"
                         "separated names of bench/cameras_variants.py, 'default' for its "
                         "DEFAULT list without the rendered ones)")
    ap.add_argument("--out", default="bench/results/outofmap.json")
    ap.add_argument("--plot", help="write the reliability diagram PNG here")
    a = ap.parse_args()
    if a.per_source < 1 or a.every < 1 or a.seed < 0:
        sys.exit("--per-source and --every must be >= 1, --seed >= 0")
    names, skipped = choose_sources(a)
    overrides = json.loads(a.overrides) or None
    t0 = time.perf_counter()
    m = load_map(a.map)
    load_s = time.perf_counter() - t0
    res: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
        "map": a.map, "map_id": m.map_id, "preset": m.meta.get("preset"), "load_seconds": load_s,
        "seed": a.seed, "per_source": a.per_source, "overrides": overrides,
        "correct": {"max_position_m": MAX_POS_M, "max_rotation_deg": MAX_ROT_DEG},
        "skipped_sources": skipped,
        "outofmap": run_outofmap(m, names, a.per_source, a.seed, overrides)}
    out_conf = {n: np.array([r["confidence"] for r in s["images_detail"]])
                for n, s in res["outofmap"]["sources"].items()}
    inmap = None
    if a.scene:
        inmap = run_inmap(m, a.scene, a.split, a.every, overrides, a.crops, a.seed,
                          variant_names(a.variants))
        res |= {"scene": a.scene, "split": a.split, "every": a.every, "inmap": inmap}
        conf = np.concatenate([[r["confidence"] for r in inmap["queries_detail"]],
                               *out_conf.values()])
        ok = np.concatenate([[r["correct"] for r in inmap["queries_detail"]],
                             np.zeros(len(conf) - inmap["queries"], bool)])
        res["combined"] = {"images": len(conf), "ece": expected_calibration_error(conf, ok, BINS),
                           "reliability": reliability(conf, ok, BINS)}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1, default=lambda o: None))
    print_report(res)
    if a.plot:
        plot(a.plot, inmap, out_conf)
        print(f"wrote {a.plot}")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
