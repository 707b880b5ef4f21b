"""Benchmark: scanloc (with and without the guided refinement) against the classical peer, on
the same scene directory, in one run.

    .venv/bin/python bench/bench_peer.py MAP_DIR --scene SCENE [--every 1] [--seeds 3] \
        [--peer ../shared/tools/peer_sift_lift.py] [--no-peer] [--peer-cache DIR] \
        --out bench/results/peer.json

scanloc variants (query-time overrides of the map's config): ``refine`` (the map's preset,
guided refinement on) and ``norefine`` (``{"refine": {"enabled": false}}``), each over
``--seeds`` pose seeds (median errors averaged over seeds; per-seed figures kept). The peer
(``peer_sift_lift.py``, deterministic) runs once on the same scene dir and its per-query
errors are scored by the same summary. ``--variants`` replaces the two variants.

Every method is scored against the dataset's poses and, where every query has one, against
the map-consistent reference ``map_icp`` (each query's depth aligned to the cloud by ICP,
written by ``scanloc import-7scenes``). The peer reports errors only, so for ``map_icp`` it
runs a second time on a copy of the scene dir (cloud and images linked) whose query poses are
the references; its training side is unchanged.

Prints a table per reference (median position / rotation, P25 / P75 / P90 position, within
2 / 5 / 10 cm at 5 deg, localized) and writes JSON with per-query errors.

With the peer, each scanloc variant is also compared with it query by query
(``versus_peer`` in the JSON, one line per variant): the difference of the medians (scanloc
minus peer; each query's scanloc error is its median over the seeds) with a 95 % interval
from a paired bootstrap over the queries, and on how many queries scanloc is the nearer.
28 queries leave intervals of about a centimetre and a few tenths of a degree on 7-Scenes:
a difference inside its interval is not a finding.
"""

from __future__ import annotations

import argparse
import hashlib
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

from core.io.scenes import load_image
from core.map.mapio import load_map
from core.metrics import observed_percentile, pose_errors
from core.query.localize import localize_image

DEFAULT_VARIANTS = {"refine": {}, "norefine": {"refine": {"enabled": False}}}


def summary(pos: np.ndarray, rot: np.ndarray) -> dict[str, float]:
    """Percentiles are observed values (``observed_percentile``)."""
    def pct(v: np.ndarray, q: float) -> float:
        return float(observed_percentile(v, q))

    out = {"queries": len(pos), "localized": float(np.mean(np.isfinite(pos))),
           "median_position_cm": pct(pos, 50) * 100, "median_rotation_deg": pct(rot, 50)}
    for q in (25, 75, 90):
        out[f"p{q}_position_cm"] = pct(pos, q) * 100
    for cm in (2, 5, 10):
        out[f"within_{cm}cm_5deg"] = float(np.mean((pos <= cm / 100) & (rot <= 5.0)))
    return out


def paired_versus(a_pos: np.ndarray, a_rot: np.ndarray, b_pos: np.ndarray, b_rot: np.ndarray,
                  n_boot: int = 2000, seed: int = 0) -> dict[str, float]:
    """Method a against method b on the same N queries (errors (N,) m and deg, inf where not
    localized): median(a) - median(b) for position (cm) and rotation (deg), each with a 95 %
    interval from ``n_boot`` paired bootstrap resamples of the queries (infinite at an end
    where more than 2.5 % of the resamples have an unlocalized median), and the share of
    queries where a's error is the smaller (a tie counts half; both unlocalized: a tie)."""
    a_pos, a_rot, b_pos, b_rot = (np.asarray(v, float) for v in (a_pos, a_rot, b_pos, b_rot))
    n = len(a_pos)
    if n == 0 or not (len(a_rot) == len(b_pos) == len(b_rot) == n):
        raise ValueError("paired_versus needs the same non-empty set of queries for a and b")
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    out: dict[str, float] = {"queries": n}
    for name, a, b, unit in (("position", a_pos, b_pos, 100.0), ("rotation", a_rot, b_rot, 1.0)):
        # medians as summary() takes them
        diff = (observed_percentile(a, 50) - observed_percentile(b, 50)) * unit
        with np.errstate(invalid="ignore"):  # inf - inf: both medians unlocalized
            boot = (observed_percentile(a[idx], 50, axis=1)
                    - observed_percentile(b[idx], 50, axis=1)) * unit
        # a resample whose median is unlocalized gives +-inf: an end of the interval is
        # infinite only when more than 2.5 % of the resamples are
        boot = boot[~np.isnan(boot)]
        lo, hi = (observed_percentile(boot, [2.5, 97.5]) if len(boot)
                  else (math.nan, math.nan))
        key = "cm" if name == "position" else "deg"
        out[f"median_{name}_diff_{key}"] = float(diff)
        out[f"median_{name}_diff_{key}_lo"] = float(lo)
        out[f"median_{name}_diff_{key}_hi"] = float(hi)
        # equal errors tie (both unlocalized too: inf == inf)
        out[f"{name}_share_better"] = float(np.mean(np.where(a == b, 0.5, a < b)))
    return out


def format_versus(v: dict[str, float]) -> str:
    """One line of ``paired_versus``'s figures."""
    def part(key: str, unit: str, digits: int) -> str:
        lo, hi = v[f"{key}_lo"], v[f"{key}_hi"]
        return f"{v[key]:+.{digits}f} {unit} [{lo:+.{digits}f}, {hi:+.{digits}f}]"

    return (f"medians {part('median_position_diff_cm', 'cm', 2)}, "
            f"{part('median_rotation_diff_deg', 'deg', 3)} (95 % paired bootstrap); nearer on "
            f"{100 * v['position_share_better']:.0f} % / {100 * v['rotation_share_better']:.0f} %"
            " of the queries (position / rotation)")


def run_peer(peer: Path, scene: str, every: int, reference: str = "dataset",
             cache: Path | None = None) -> list[dict]:
    """The peer's per-query records on ``scene``, scored against ``reference``. The peer is
    deterministic: with ``cache`` its records are kept under a key of the peer script, the
    scene's cameras.json and cloud.ply (size, mtime), ``every`` and ``reference``."""
    key = None
    if cache is not None:
        h = hashlib.sha256(Path(peer).read_bytes())
        h.update((Path(scene) / "cameras.json").read_bytes())
        st = (Path(scene) / "cloud.ply").stat()
        h.update(f"{st.st_size}:{st.st_mtime_ns}:{every}:{reference}".encode())
        key = cache / f"peer-{h.hexdigest()[:16]}.json"
        if key.is_file():
            return json.loads(key.read_text())
    with tempfile.TemporaryDirectory() as tmp:
        if reference != "dataset":
            scene = str(_reference_scene(Path(scene), Path(tmp) / "scene", reference))
        out = Path(tmp) / "peer.json"
        cmd = [sys.executable, str(peer), scene, "--json", str(out), "--query-step", str(every)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        queries = json.loads(out.read_text())["queries"]
    if key is not None:
        key.parent.mkdir(parents=True, exist_ok=True)
        key.write_text(json.dumps(queries))
    return queries


def _reference_scene(src: Path, dst: Path, reference: str) -> Path:
    """A copy of scene ``src`` at ``dst`` (cloud and images symlinked) whose query poses are
    their ``reference`` poses."""
    dst.mkdir(parents=True)
    (dst / "cloud.ply").symlink_to((src / "cloud.ply").resolve())
    (dst / "images").symlink_to((src / "images").resolve())
    doc = json.loads((src / "cameras.json").read_text())
    for rec in doc["images"]:
        if rec.get("split") == "query":
            ref = rec["references"][reference]
            rec["R"], rec["t"] = ref["R"], ref["t"]
    (dst / "cameras.json").write_text(json.dumps(doc))
    return dst


def references_of(images: list) -> list[str]:
    """``dataset`` and every named reference that all the images have."""
    names = set.intersection(*(set(im.references) for im in images)) if images else set()
    return ["dataset", *sorted(names)]


def print_table(title: str, rows: list[tuple[str, dict]]) -> None:
    print(f"\n{title}")
    print(f"{'method':20s} {'med cm':>7s} {'med deg':>8s} {'P25':>6s} {'P75':>6s} {'P90':>7s} "
          f"{'<2cm':>5s} {'<5cm':>5s} {'<10cm':>5s} {'loc':>5s} {'p50 ms':>7s}")
    for name, s in rows:
        print(f"{name:20s} {s['median_position_cm']:7.2f} {s['median_rotation_deg']:8.3f} "
              f"{s['p25_position_cm']:6.2f} {s['p75_position_cm']:6.2f} "
              f"{s['p90_position_cm']:7.2f} {s['within_2cm_5deg']:5.2f} "
              f"{s['within_5cm_5deg']:5.2f} {s['within_10cm_5deg']:5.2f} {s['localized']:5.2f} "
              f"{s.get('latency_p50_ms', float('nan')):7.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("map")
    add_scene_args(ap)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--variants", default=None, help="JSON {name: overrides}")
    ap.add_argument("--peer", default=str(Path(__file__).resolve().parents[2] / "shared" /
                                          "tools" / "peer_sift_lift.py"))
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--peer-cache", default=None,
                    help="keep the (deterministic) peer's records here, keyed by its inputs")
    ap.add_argument("--out", default="bench/results/peer.json")
    a = ap.parse_args()
    if a.seeds < 1 or a.every < 1:
        sys.exit("--seeds and --every must be at least 1")
    variants = json.loads(a.variants) if a.variants else DEFAULT_VARIANTS
    _scene, images = scene_images(a)
    if a.split != "query" and not a.no_peer:
        sys.exit("the peer localizes the query split only: use --split query or --no-peer")
    refs = references_of(images)
    m = load_map(a.map)
    imgs = [load_image(im.path) for im in images]
    localize_image(m, imgs[0], images[0].camera)  # warm-up (JIT, caches)
    res: dict = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
                 "map": a.map, "scene": a.scene, "every": a.every, "seeds": a.seeds,
                 "references": refs, "methods": {}}
    rows: dict[str, list[tuple[str, dict]]] = {r: [] for r in refs}
    for name, ov in variants.items():
        per_seed: dict[str, list[dict]] = {r: [] for r in refs}
        seed_errs: dict[str, list[np.ndarray]] = {r: [] for r in refs}  # (N, 2) per seed
        queries = []
        for s in range(a.seeds):
            over = {**ov, "pose": {**ov.get("pose", {}), "seed": s}}
            errs: dict[str, list[tuple[float, float]]] = {r: [] for r in refs}
            lat = []
            for im, img in zip(images, imgs, strict=True):
                t0 = time.perf_counter()
                r = localize_image(m, img, im.camera, over)
                lat.append((time.perf_counter() - t0) * 1e3)
                est = r.cam_from_world if r.success else None
                for ref in refs:
                    gt = im.reference(ref)
                    errs[ref].append(pose_errors(gt, est) if gt is not None else (math.inf,) * 2)
                if s == 0:
                    queries.append({"file": im.file, "errors": {k: v[-1] for k, v in errs.items()},
                                    "refined": r.refined, "inliers": r.num_inliers,
                                    "latency_ms": lat[-1], "timings_ms": r.timings_ms})
            for ref in refs:
                e = np.array(errs[ref])
                seed_errs[ref].append(e)
                sm = summary(e[:, 0], e[:, 1])
                sm["latency_p50_ms"] = float(np.percentile(lat, 50))
                sm["latency_p95_ms"] = float(np.percentile(lat, 95))
                per_seed[ref].append(sm)
        entry: dict = {"overrides": ov, "queries": queries, "summary": {}, "per_seed": per_seed,
                       # each query's median error over the seeds (m, deg; inf: not localized)
                       "query_median_errors": {r: np.median(np.stack(seed_errs[r]), axis=0)
                                               .tolist() for r in refs}}
        for ref in refs:
            mean = {k: float(np.mean([p[k] for p in per_seed[ref]])) for k in per_seed[ref][0]}
            entry["summary"][ref] = mean
            rows[ref].append((f"scanloc-{name}", mean))
        res["methods"][f"scanloc-{name}"] = entry
        print(f"  {name}: done", file=sys.stderr)
    if not a.no_peer:
        entry = {"summary": {}, "queries": {}}
        files = [im.file for im in images]
        for ref in refs:
            by_file = {q["file"]: q for q in run_peer(Path(a.peer), a.scene, a.every, ref,
                                                      Path(a.peer_cache) if a.peer_cache else None)}
            pos = np.array([by_file[f]["pos_m"] if by_file[f]["ok"] else math.inf
                            for f in files])
            rot = np.array([by_file[f]["rot_deg"] if by_file[f]["ok"] else math.inf
                            for f in files])
            sm = summary(pos, rot)
            sm["latency_p50_ms"] = float(np.median([by_file[f]["s"] for f in files]) * 1e3)
            entry["summary"][ref] = sm
            entry["queries"][ref] = list(by_file.values())
            rows[ref].append(("peer", sm))
            for name in variants:
                e = np.array(res["methods"][f"scanloc-{name}"]["query_median_errors"][ref])
                res.setdefault("versus_peer", {}).setdefault(ref, {})[f"scanloc-{name}"] = \
                    paired_versus(e[:, 0], e[:, 1], pos, rot)
        res["methods"]["peer"] = entry
    for ref in refs:
        print_table(f"against the {ref} poses ({len(images)} queries, scanloc over "
                    f"{a.seeds} seeds)", rows[ref])
        for name, v in res.get("versus_peer", {}).get(ref, {}).items():
            print(f"  {name} - peer: {format_versus(v)}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
