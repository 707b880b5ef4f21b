"""Benchmark: the scene's queries as other cameras would deliver them, scanloc and the classical
peer side by side in one run (issue 29 item 1).

    .venv/bin/python bench/bench_cameras.py MAP_DIR --scene SCENE [--every 1] [--seeds 2] \
        [--variants default|all|NAME,NAME] [--modes exact,approximate] \
        [--render realistic:SEED] [--peer ../shared/tools/peer_sift_lift.py] [--no-peer] \
        [--peer-cache DIR] [--work DIR] [--config JSON] [--list] --out bench/results/cameras.json

Every variant (bench/cameras_variants.py; ``--list`` prints them) is a scene dir under
``--work`` (a temporary dir by default; bench/cameras_scenes.py): the training images and
the cloud symlinked, the every ``--every``-th query re-shot (magnification, field of view,
portrait, resolution, intrinsics reported off, unmodelled radial distortion, rolling-shutter
shear, ISP, no intrinsics), cameras.json holding the intrinsics as REPORTED and the ground
truth (unchanged by a crop or resize; turned with the camera frame by a portrait rotation).
``no-intrinsics`` reports nothing: scanloc and the peer get the same guess, focal 0.8 x the
longer side and the principal point at the centre. ``--render demo:SEED|realistic:SEED`` (a
scene written by ``scanloc demo-scene [--realistic] --seed SEED``) adds the ``render-*``
variants: the queries rendered through other cameras (other field, resolution, a real lens
distortion) with exact ground truth; without it they are skipped.

scanloc runs in-process on the loaded map with ``intrinsics="exact"`` and, with ``--modes``,
also with each other mode (the no-intrinsics variant takes ``unknown`` for ``approximate``);
where ``localize_image`` has no ``intrinsics`` keyword only ``exact`` runs (without passing
it). Each call opens the confidence gate (``localize.min_confidence`` 0, as
bench_outofmap.py): "gated" figures count a pose as localized only when its confidence
reaches the map's success threshold (what the service reports), "open" figures every pose
found. Pose seeds: ``{"pose": {"seed": s}, "refine": {"seed": s}}``; figures are means over
the seeds of each seed's figure. The peer (deterministic) runs once per variant scene, its
records cached with ``--peer-cache`` by the scene's content.

Per variant and method, against the dataset poses and (7-Scenes) the ``map_icp`` references
where every query has one: localized, within (5 cm, 5 deg) and (10 cm, 5 deg) (a failure is
a miss), median position / rotation over the localized queries, the same gate-open, the
estimated focal's error in % of the true one (modes that estimate it; the result's
``camera``), p50 / p95 latency. The JSON (``--out``) holds every query's figures per seed and
a provenance block.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_peer import references_of
from cameras_scenes import peer_records, query_records, synthetic_renderer, write_variant_scene
from cameras_variants import DEFAULT, VARIANTS

from core.eval.evaluate import truth_pose
from core.io.scenes import SceneImage, load_image, read_scene
from core.map.mapio import Map, load_map
from core.metrics import pose_errors
from core.pose.confidence import HEURISTIC_THRESHOLD
from core.query.localize import localize_image

MODES = ("exact", "approximate", "unknown")


def supports_intrinsics() -> bool:
    return "intrinsics" in inspect.signature(localize_image).parameters


def modes_for(name: str, modes: list[str], supported: bool) -> list[str]:
    """``exact`` and the other requested modes; ``approximate`` is ``unknown`` for the
    no-intrinsics variant; only ``exact`` where localize_image takes no mode."""
    out = ["exact"]
    for md in modes if supported else []:
        md = "unknown" if name == "no-intrinsics" and md == "approximate" else md
        if md not in out:
            out.append(md)
    return out


def estimated_camera(r: Any) -> tuple[Any, float | None, float | None]:
    """(camera, focal sigma px, k1) the result estimated (Nones: it used the request's): the
    result's ``camera_estimate`` or, in the shape first announced, ``camera`` with
    ``intrinsics_source`` "estimated" and ``focal_sigma_px``."""
    est = getattr(r, "camera_estimate", None)
    if est is not None:
        sig = float(est.focal_sigma_px)
        return est.camera, sig if math.isfinite(sig) else None, float(est.k1)
    if getattr(r, "intrinsics_source", None) == "estimated":
        return getattr(r, "camera", None), getattr(r, "focal_sigma_px", None), None
    return None, None, None


def gate_of(m: Map) -> float:
    return m.calibration.success_threshold if m.calibration is not None else HEURISTIC_THRESHOLD


def run_scanloc(m: Map, images: list[SceneImage], true_fx: list[float], refs: list[str],
                origin: np.ndarray, mode: str, seed: int, supported: bool,
                config: dict[str, Any] | None = None) -> list[dict]:
    """One record per query: gated and gate-open errors per reference, focal error, latency.
    ``config``: query-time overrides of the map's config (``--config``) under the seeds'."""
    over: dict[str, Any] = {k: dict(v) for k, v in (config or {}).items()}
    for stage, opts in (("pose", {"seed": seed}), ("refine", {"seed": seed}),
                        ("localize", {"min_confidence": 0.0})):
        over[stage] = over.get(stage, {}) | opts
    kw: dict[str, Any] = {"intrinsics": mode} if supported else {}
    gate, out = gate_of(m), []
    for im, fx in zip(images, true_fx, strict=True):
        img = load_image(im.path)
        t0 = time.perf_counter()
        r = localize_image(m, img, im.camera, over, **kw)
        ms = (time.perf_counter() - t0) * 1e3
        found = r.cam_from_world  # None when refused (today: any refusal)
        ok = found is not None and r.success and r.confidence >= gate
        cam, sigma, k1 = estimated_camera(r)
        ferr = 100 * (cam.fx - fx) / fx if cam is not None and mode != "exact" else None
        errs = {ref: pose_errors(truth_pose(im, ref, origin), found) for ref in refs}
        out.append({"file": im.file, "seed": seed, "success": ok, "pose_found": found is not None,
                    "confidence": float(r.confidence), "inliers": int(r.num_inliers),
                    "reason": r.reason, "warnings": list(getattr(r, "warnings", ())),
                    "latency_ms": ms, "focal_error_pct": ferr, "focal_sigma_px": sigma,
                    "k1": k1,
                    "errors_open": errs,
                    "errors": {k: v if ok else (math.inf, math.inf) for k, v in errs.items()}})
    return out


def _median(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.percentile(v, 50, method="inverted_cdf")) if len(v) else math.nan


def figures(pos: np.ndarray, rot: np.ndarray, open_pos: np.ndarray | None = None,
            open_rot: np.ndarray | None = None) -> dict[str, float]:
    """Errors (N,) m / deg, inf = not localized -> the table's figures (medians over the
    localized queries; the within-fractions count failures as misses)."""
    out = {"localized": float(np.mean(np.isfinite(pos))),
           "within_5cm_5deg": float(np.mean((pos <= 0.05) & (rot <= 5))),
           "within_10cm_5deg": float(np.mean((pos <= 0.10) & (rot <= 5))),
           "median_position_cm": _median(pos) * 100, "median_rotation_deg": _median(rot)}
    if open_pos is not None and open_rot is not None:
        out |= {"open_localized": float(np.mean(np.isfinite(open_pos))),
                "open_within_5cm_5deg": float(np.mean((open_pos <= 0.05) & (open_rot <= 5))),
                "open_median_position_cm": _median(open_pos) * 100,
                "open_median_rotation_deg": _median(open_rot)}
    return out


def scanloc_summary(recs: list[dict], ref: str, seeds: int) -> dict[str, float]:
    per_seed = []
    for s in range(seeds):
        rs = [r for r in recs if r["seed"] == s]
        e = np.array([r["errors"][ref] for r in rs], float)
        o = np.array([r["errors_open"][ref] for r in rs], float)
        sm = figures(e[:, 0], e[:, 1], o[:, 0], o[:, 1])
        fe = [abs(r["focal_error_pct"]) for r in rs if r["focal_error_pct"] is not None
              and r["pose_found"]]
        sm["focal_error_pct"] = float(np.median(fe)) if fe else math.nan
        sm["warned"] = float(np.mean([bool(r["warnings"]) for r in rs]))
        lat = [r["latency_ms"] for r in rs]
        sm["latency_p50_ms"] = float(np.percentile(lat, 50))
        sm["latency_p95_ms"] = float(np.percentile(lat, 95))
        per_seed.append(sm)
    with np.errstate(all="ignore"):  # a figure nan in every seed stays nan
        return {k: float(np.nanmean([p[k] for p in per_seed])) if any(
            math.isfinite(p[k]) for p in per_seed) else math.nan for k in per_seed[0]}


def peer_summary(recs: list[dict]) -> dict[str, float]:
    pos = np.array([q["pos_m"] if q["ok"] else math.inf for q in recs])
    rot = np.array([q["rot_deg"] if q["ok"] else math.inf for q in recs])
    sm = figures(pos, rot)
    lat = [q["s"] * 1e3 for q in recs]
    sm |= {"latency_p50_ms": float(np.percentile(lat, 50)),
           "latency_p95_ms": float(np.percentile(lat, 95))}
    return sm


def choose(spec: str, rendered: bool) -> tuple[list[str], list[str]]:
    """(variants to run, skipped ones with why) of ``--variants``."""
    names = (list(DEFAULT) if spec == "default" else list(VARIANTS) if spec == "all"
             else [s.strip() for s in spec.split(",") if s.strip()])
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variants {unknown}; --list shows them")
    run = [n for n in names if rendered or not VARIANTS[n].rendered]
    return run, [f"{n} (needs --render)" for n in names if n not in run]


def provenance(a: argparse.Namespace, m: Map, supported: bool) -> dict[str, Any]:
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                                  check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    return {"git_commit": git("rev-parse", "HEAD"), "git_dirty": bool(git("status", "--porcelain",
                                                                          "--untracked-files=no")),
            "command": [sys.executable, *sys.argv], "map": a.map, "map_id": m.map_id,
            "map_version": m.version, "scene": a.scene,
            "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
            "localize_image_takes_intrinsics": supported}


def fmt(v: float, spec: str) -> str:
    return format(v, spec) if math.isfinite(v) else "-".rjust(len(format(0.0, spec)))


def print_table(title: str, rows: list[tuple[str, str, dict]]) -> None:
    print(f"\n{title}")
    print(f"{'variant':22s} {'method':19s} {'loc':>4s} {'<5cm':>5s} {'<10cm':>5s} {'med cm':>7s} "
          f"{'med deg':>7s} {'open loc':>8s} {'open cm':>7s} {'warn':>4s} {'f err%':>6s} "
          f"{'p50 ms':>7s} {'p95 ms':>7s}")
    for var, meth, s in rows:
        print(f"{var:22s} {meth:19s} {100 * s['localized']:4.0f} "
              f"{100 * s['within_5cm_5deg']:5.0f} {100 * s['within_10cm_5deg']:5.0f} "
              f"{fmt(s['median_position_cm'], '7.2f')} {fmt(s['median_rotation_deg'], '7.2f')} "
              f"{fmt(100 * s.get('open_localized', math.nan), '8.0f')} "
              f"{fmt(s.get('open_median_position_cm', math.nan), '7.2f')} "
              f"{fmt(100 * s.get('warned', math.nan), '4.0f')} "
              f"{fmt(s.get('focal_error_pct', math.nan), '6.2f')} "
              f"{fmt(s['latency_p50_ms'], '7.0f')} {fmt(s['latency_p95_ms'], '7.0f')}")


def run_variant(a: argparse.Namespace, m: Map, src: Path, doc: dict,
                queries: list[tuple[int, dict]], name: str, work: Path, render: Any,
                modes: list[str], supported: bool, warm: bool) -> dict[str, Any]:
    """Write the variant's scene, localize it with scanloc in every mode and seed and with
    the peer; its JSON entry."""
    t0 = time.perf_counter()
    vdir = write_variant_scene(src, doc, queries, name, work / name, render)
    scene = read_scene(vdir)
    images = scene.split("query")
    vdoc = json.loads((vdir / "cameras.json").read_text())
    true_fx = [r["true_K"][0][0] for r in vdoc["images"] if r.get("split") == "query"]
    refs = references_of(images)
    if warm:
        localize_image(m, load_image(images[0].path), images[0].camera)  # JIT, caches
    entry: dict[str, Any] = {"family": VARIANTS[name].family, "about": VARIANTS[name].about,
                             "meta": vdoc["images"][-1].get("meta", {}), "methods": {}}
    for mode in modes_for(name, modes, supported):
        recs = [r for s in range(a.seeds) for r in run_scanloc(
            m, images, true_fx, refs, scene.origin, mode, s, supported,
            json.loads(a.config) if a.config else None)]
        entry["methods"][f"scanloc-{mode}"] = {
            "summary": {ref: scanloc_summary(recs, ref, a.seeds) for ref in refs},
            "queries": recs}
    if not a.no_peer:
        try:
            pr = peer_records(Path(a.peer), vdir, refs,
                              Path(a.peer_cache) if a.peer_cache else None)
        except (subprocess.CalledProcessError, RuntimeError) as e:  # the peer's failure
            entry["peer_error"] = str(e)
            print(f"  {name}: the peer failed: {e}", file=sys.stderr)
        else:
            entry["methods"]["peer"] = {"summary": {r: peer_summary(pr[r]) for r in refs},
                                        "queries": pr}
    entry["seconds"] = time.perf_counter() - t0
    print(f"  {name}: {entry['seconds']:.0f} s", file=sys.stderr)
    return entry


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("map", nargs="?")
    ap.add_argument("--scene")
    ap.add_argument("--every", type=int, default=1, help="use every n-th query")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--variants", default="default", help="default, all or NAME,NAME,...")
    ap.add_argument("--modes", default="exact", help=f"comma list of {', '.join(MODES)}")
    ap.add_argument("--render", default=None, help="demo:SEED or realistic:SEED")
    ap.add_argument("--peer", default=str(Path(__file__).resolve().parents[2] / "shared" /
                                          "tools" / "peer_sift_lift.py"))
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--peer-cache", default=None, help="keep the peer's records here")
    ap.add_argument("--work", default=None, help="write the variant scenes here (kept)")
    ap.add_argument("--list", action="store_true", help="print the variants and exit")
    ap.add_argument("--out", default="bench/results/cameras.json")
    ap.add_argument("--config", default=None,
                    help="query-time overrides of the map's config, JSON, e.g. "
                         "'{\"localize\": {\"match_scale\": \"map\"}}'")
    a = ap.parse_args()
    if a.list:
        for n, v in VARIANTS.items():
            print(f"{n:22s} {v.family:16s} {v.about}{' [default]' if n in DEFAULT else ''}")
        return 0
    if not a.map or not a.scene:
        ap.error("MAP_DIR and --scene are required")
    modes = [s.strip() for s in a.modes.split(",") if s.strip()]
    if a.seeds < 1 or a.every < 1 or not set(modes) <= set(MODES):
        sys.exit(f"--seeds and --every must be at least 1, --modes among {MODES}")
    src = Path(a.scene)
    doc = json.loads((src / "cameras.json").read_text())
    queries = query_records(doc, a.every)
    if not queries:
        sys.exit("the scene has no query images")
    names, skipped = choose(a.variants, a.render is not None)
    render = synthetic_renderer(a.render, doc, src) if a.render else None
    supported = supports_intrinsics()
    if not supported and set(modes) - {"exact"}:
        print("localize_image takes no intrinsics mode yet: mode exact only", file=sys.stderr)
    m = load_map(a.map)
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="bench-cameras-"))
    res: dict[str, Any] = {"provenance": provenance(a, m, supported), "every": a.every,
                           "seeds": a.seeds, "queries": len(queries), "skipped": skipped,
                           "gate": gate_of(m), "variants": {}}
    rows: dict[str, list[tuple[str, str, dict]]] = {}
    t_start = time.perf_counter()
    try:
        for name in names:
            try:
                entry = run_variant(a, m, src, doc, queries, name, work, render, modes,
                                    supported, warm=not res["variants"])
            except ValueError as e:  # e.g. a field of view no crop reaches
                skipped.append(f"{name} ({e})")
                continue
            for meth, e in entry["methods"].items():
                for ref, sm in e["summary"].items():
                    rows.setdefault(ref, []).append((name, meth, sm))
            res["variants"][name] = entry
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)
    res["seconds"] = time.perf_counter() - t_start
    for ref, rs in rows.items():
        print_table(f"against the {ref} poses ({len(queries)} queries, scanloc gated over "
                    f"{a.seeds} seed(s); medians over the localized)", rs)
    if skipped:
        print(f"skipped: {', '.join(skipped)}")
    print(f"{res['seconds']:.0f} s")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
