"""The scanloc command line. Errors print one line on stderr and exit non-zero."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from core import __version__
from core.cli.imports import add_import_commands, console_progress
from core.errors import InvalidInputError, ScanlocError


def _json_safe(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_json_safe(v) for v in o]
    return o


def cmd_demo_scene(a: argparse.Namespace) -> int:
    if a.realistic:
        from core.datasets.realistic import make_realistic_scene

        make_realistic_scene(Path(a.scene), seed=a.seed)
    else:
        from core.datasets.synthetic import make_demo_scene

        make_demo_scene(Path(a.scene), seed=a.seed)
    kind = "realistic synthetic" if a.realistic else "demo"
    print(f"wrote {kind} scene to {a.scene}", file=sys.stderr)
    return 0


def _json_object(text: str | None, option: str, example: str) -> dict[str, Any] | None:
    """A JSON-object option (empty or absent: None); InvalidInputError naming ``option``."""
    if not text:
        return None
    try:
        doc = json.loads(text)
    except ValueError as e:
        raise InvalidInputError(f"{option} is not valid JSON: {e}") from e
    if not isinstance(doc, dict):
        raise InvalidInputError(
            f"{option} must be a JSON object, got {type(doc).__name__}, e.g. '{example}'")
    return doc


def _config_overrides(text: str | None) -> dict[str, Any] | None:
    """--config: a JSON object of config overrides."""
    return _json_object(text, "--config", '{"pose": {"threshold_px": 6}}')


def cmd_build_map(a: argparse.Namespace) -> int:
    overrides = _config_overrides(a.config)  # before the heavy import: errors come at once
    cloud = {k: v for k, v in (("voxel_size", a.voxel_size), ("max_points", a.max_points))
             if v is not None}
    prev = (overrides or {}).get("cloud")
    if cloud and (prev is None or isinstance(prev, dict)):  # else the config check refuses it
        overrides = (overrides or {}) | {"cloud": (prev or {}) | cloud}
    prev = (overrides or {}).get("views")
    if a.allow_weak_views and (prev is None or isinstance(prev, dict)):
        overrides = (overrides or {}) | {"views": (prev or {}) | {"allow_weak": True}}
    from core.parallel import check_jobs, check_scheduler

    check_jobs(a.jobs)
    scheduler = check_scheduler(a.scheduler if a.scheduler is not None
                                else os.environ.get("SCANLOC_DASK_SCHEDULER"))
    from core.build.mapbuild import build_map

    rep = build_map(a.scene, a.out, preset=a.preset, overrides=overrides, work_dir=a.work_dir,
                    progress=console_progress(), jobs=a.jobs, scheduler=scheduler)
    print(json.dumps(rep.__dict__, default=str))
    return 0


def _option_error(e: InvalidInputError) -> InvalidInputError:
    """An intrinsics error (worded for the form fields fx, fy, cx, cy, dist) for the CLI."""
    return InvalidInputError(f"{e.message} (options --fx --fy --cx --cy --dist --intrinsics)",
                             **e.details)


def _prior_option(text: str | None) -> Any:
    """The ``--prior`` JSON as a core.pose.prior.PosePrior (None without one)."""
    from core.pose.prior import PosePrior

    doc = _json_object(text, "--prior", '{"position": [0, 0, 1.5], "radius_m": 1}')
    return PosePrior.from_mapping(doc) if doc is not None else None


def _localize_query(a: argparse.Namespace) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
    """localize's work, shared with visualize: (image (H, W, 3) BGR, core.query.intrinsics
    Intrinsics, distortion or None, LocalizationResult, the JSON answer)."""
    from core.io.exif import read_exif
    from core.io.scenes import decode_image
    from core.map.mapio import load_map
    from core.query.intrinsics import check_pairs, parse_distortion, resolve_query_camera
    from core.query.localize import localize_image

    prior = _prior_option(a.prior)
    try:
        check_pairs(a.fx, a.fy, a.cx, a.cy)
        dist = parse_distortion(a.dist)
    except InvalidInputError as e:
        raise _option_error(e) from e
    try:
        data = Path(a.image).read_bytes()
    except OSError as e:
        raise InvalidInputError(f"cannot read image {a.image}: {e}") from e
    overrides = None if a.min_confidence is None else {
        "localize": {"min_confidence": a.min_confidence}}
    t0 = time.perf_counter()
    m = load_map(a.map_dir)
    t_load = (time.perf_counter() - t0) * 1e3
    img = decode_image(data)
    try:
        intr, mode = resolve_query_camera(img.shape[1], img.shape[0], a.fx, a.fy, a.cx, a.cy,
                                          read_exif(data) if a.fx is None else None, dist,
                                          a.intrinsics)
    except InvalidInputError as e:
        raise _option_error(e) from e
    res = localize_image(m, img, intr.camera, overrides, prior, distortion=dist,
                         intrinsics=mode)
    out = res.to_dict()
    est = out.pop("estimated_intrinsics")  # as POST /localize: intrinsics used or estimated
    used = intr.to_dict() if est is None else est | {"given": intr.to_dict()}
    out |= {"map_id": m.map_id, "map_version": m.version, "intrinsics": used | {"mode": mode}}
    out["timings_ms"] = dict(out["timings_ms"], map_load=t_load)
    return img, intr, dist, res, out


def cmd_split_scene(a: argparse.Namespace) -> int:
    from core.datasets.site import split_scene

    plan = split_scene(a.scene, a.out, a.block_m, a.overlap_m, a.min_train, a.prefix)
    print(json.dumps({"site": str(plan.out_dir / "site.json"), "axes": list(plan.axes),
                      "blocks": [b.to_dict() for b in plan.blocks],
                      "skipped": [{"name": n, "n_train": t} for n, t in plan.skipped]}))
    return 0


def cmd_localize(a: argparse.Namespace) -> int:
    *_, res, out = _localize_query(a)
    print(json.dumps(_json_safe(out)))
    return 0 if res.success else 3


def cmd_visualize(a: argparse.Namespace) -> int:
    from core.eval.visualize import render_localization
    from core.map.preview import map_cloud

    img, intr, dist, res, out = _localize_query(a)
    view = render_localization(map_cloud(a.map_dir, a.cloud), img, intr.camera, res,
                               distortion=dist, max_side=a.max_side)
    try:
        Path(a.out).write_bytes(view.png)
    except OSError as e:
        raise InvalidInputError(f"cannot write {a.out}: {e}") from e
    print(json.dumps(_json_safe(out)))
    return 0 if res.success else 3


def cmd_localize_batch(a: argparse.Namespace) -> int:
    from core.map.mapio import load_map
    from core.query.batch import localize_batch, read_query_list, write_poses

    # before loading the map: list and prior errors come at once
    queries = read_query_list(a.queries, bare=a.intrinsics == "unknown", image_dir=a.image_dir)
    prior = _prior_option(a.prior)
    m = load_map(a.map_dir)
    results = list(localize_batch(m, queries, progress=console_progress(),
                                  intrinsics=a.intrinsics, prior=prior))
    doc = write_poses(a.out, results)
    print(f"localized {doc['localized']} of {len(queries)} photos: {a.out} (details in "
          f"{a.out}.json)", file=sys.stderr)
    return 0


def cmd_evaluate(a: argparse.Namespace) -> int:
    from core.eval.evaluate import evaluate
    from core.map.mapio import load_map
    from core.metrics import format_table

    if a.plot:
        from core.eval.plots import pyplot

        pyplot()  # a missing matplotlib fails now, not after the evaluation
    if Path(a.map_dir).is_file():  # a pose file (localize-batch, hloc's format) to score
        from core.eval.evaluate import score_poses
        from core.query.batch import read_poses

        res = score_poses(read_poses(a.map_dir), a.scene, split=a.split, reference=a.reference)
    else:
        res = evaluate(load_map(a.map_dir), a.scene, split=a.split, progress=console_progress(),
                       reference=a.reference)
    print(format_table(res["summary"]))
    if a.json:
        Path(a.json).write_text(json.dumps(_json_safe(res), indent=1))
    if a.plot:
        from core.eval.plots import plot_cdf

        plot_cdf([(Path(a.map_dir).name, res)], a.plot)
    return 0


def cmd_plot_cdf(a: argparse.Namespace) -> int:
    from core.eval.plots import plot_runs

    plot_runs(a.runs, a.labels, a.out, a.title)
    return 0


def _query_arguments(s: argparse.ArgumentParser) -> None:
    """The arguments of one query (localize, visualize)."""
    s.add_argument("map_dir")
    s.add_argument("image")
    for k in ("fx", "fy"):
        s.add_argument(f"--{k}", type=float, help="focal length, pixels (--fx and --fy "
                       "together, or neither for the JPEG's EXIF focal length)")
    for k in ("cx", "cy"):
        s.add_argument(f"--{k}", type=float, help="principal point, pixels (default: the "
                       "image centre)")
    s.add_argument("--dist", help="OpenCV distortion coefficients k1,k2,p1,p2[,k3], e.g. "
                   "--dist=-0.2,0.05,0,0 (with '=' when k1 is negative): the keypoints are "
                   "undistorted (default: an undistorted pinhole photo)")
    _intrinsics_argument(s)
    s.add_argument("--prior", help="pose prior as JSON (map frame, metres), e.g. "
                   "'{\"position\": [1, 2, 1.5], \"radius_m\": 1}' (keys as POST /localize)")
    s.add_argument("--min-confidence", type=float,
                   help="confidence a pose needs to be a success (default: the map's)")


def _intrinsics_argument(s: argparse.ArgumentParser) -> None:
    s.add_argument("--intrinsics", choices=("exact", "approximate", "unknown"),
                   help="how far to trust the intrinsics: exact (as given), approximate (focal "
                   "length and k1 estimated with the pose), unknown (estimated from the matches "
                   "alone; --fx/--fy not needed). Default: exact with --fx/--fy, approximate "
                   "for an EXIF focal length, unknown otherwise")


def parser() -> argparse.ArgumentParser:
    from core.build.presets import PRESETS

    p = argparse.ArgumentParser(prog="scanloc", description=__doc__)
    p.add_argument("--version", action="version", version=f"scanloc {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    add_import_commands(sub)
    s = sub.add_parser("demo-scene", help="write the synthetic demo scene")
    s.add_argument("scene")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--realistic", action="store_true",
                   help="a real scan's nuisances: cloud noise, colour offset, training pose "
                        "error, query photometry, distant query views (core/datasets/realistic.py)")
    s.set_defaults(fn=cmd_demo_scene)
    s = sub.add_parser("build-map", help="build a map from a scene's train split")
    s.add_argument("scene")
    s.add_argument("--out", required=True, help="map directory (its name is the map id)")
    s.add_argument("--preset", default="fast", choices=sorted(PRESETS),
                   help="config preset (default: fast, as the service's POST /maps)")
    s.add_argument("--config", help="JSON overrides, e.g. '{\"pose\": {\"threshold_px\": 6}}'")
    s.add_argument("--work-dir", help="stage outputs (default: .NAME.work beside the map); "
                   "maps built from one scene can share it")
    s.add_argument("--voxel-size", type=float, help="thin the cloud on load to one point per "
                   "voxel of this many metres, e.g. 0.01 for a dense scan (config "
                   "cloud.voxel_size; default: every point)")
    s.add_argument("--max-points", type=int, help="refuse a (thinned) cloud with more points "
                   "(config cloud.max_points; default 50,000,000)")
    s.add_argument("--allow-weak-views", action="store_true",
                   help="build without the training views whose photo does not agree with "
                   "the cloud at their pose (default: refuse the scene, naming them; config "
                   "views.allow_weak)")
    s.add_argument("--jobs", type=int, default=1, help="local worker processes for the "
                   "per-image, matcher and calibration tasks (-1: one per core; default 1: "
                   "in this process); the map is the same bit for bit")
    s.add_argument("--scheduler", help="run those tasks on a dask.distributed cluster: its "
                   "scheduler's tcp://HOST:PORT (default: $SCANLOC_DASK_SCHEDULER; wins over "
                   "--jobs); the workers need scanloc installed")
    s.set_defaults(fn=cmd_build_map)
    s = sub.add_parser("split-scene", help="cut a large site's scene into overlapping blocks: "
                       "one sub-scene (then build-map) each, bounds in site.json")
    s.add_argument("scene")
    s.add_argument("out", help="new (or empty) folder for the sub-scenes and site.json")
    s.add_argument("--block-m", type=float, required=True,
                   help="block side, metres, along the cloud's two widest axes")
    s.add_argument("--overlap-m", type=float, default=2.0,
                   help="bounds = block grown by this on each side, metres (default 2)")
    s.add_argument("--min-train", type=int, default=10,
                   help="leave out blocks with fewer training images (default 10)")
    s.add_argument("--prefix", default="block", help="sub-scene names PREFIX-I-J (map ids)")
    s.set_defaults(fn=cmd_split_scene)
    s = sub.add_parser("localize", help="localize one image; prints one JSON pose")
    _query_arguments(s)
    s.set_defaults(fn=cmd_localize)
    s = sub.add_parser("visualize", help="localize one image and draw what it sees of the map "
                       "(PNG); prints the JSON pose as localize does")
    _query_arguments(s)
    s.add_argument("--out", required=True, help="PNG: the photo | the map's cloud rendered from "
                   "the estimated pose | the inliers and their reprojections")
    s.add_argument("--cloud", help="draw this cloud file (scan frame) instead of the map's "
                   "preview (maps built before previews: default the map's scene cloud)")
    s.add_argument("--max-side", type=int, default=640,
                   help="panel size limit, pixels (longer side; default 640)")
    s.set_defaults(fn=cmd_visualize)
    s = sub.add_parser("localize-batch", help="localize many photos; writes an hloc pose file")
    s.add_argument("map_dir")
    s.add_argument("queries", help="a list file of lines 'image fx fy cx cy' or hloc's "
                   "'image MODEL width height params' (queries_with_intrinsics.txt; COLMAP "
                   "models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV), paths "
                   "relative to the list (or --image-dir); or a scene dir (its query split)")
    s.add_argument("--out", required=True, help="pose file: 'name qw qx qy qz tx ty tz' per "
                   "localized photo (cam_from_world); OUT.json gets every photo's details")
    s.add_argument("--image-dir", help="folder of the list's relative image names (hloc: the "
                   "query images' folder; default: the list's folder)")
    s.add_argument("--prior", help="one pose prior for every photo, JSON as POST /localize's "
                   "(e.g. '{\"position\": [0, 0, 1.5], \"radius_m\": 3}')")
    _intrinsics_argument(s)
    s.set_defaults(fn=cmd_localize_batch)
    s = sub.add_parser("evaluate", help="localize a split (or score a pose file) and print the "
                       "paper-style table")
    s.add_argument("map_dir", help="a map dir, or a pose file of localize-batch to score")
    s.add_argument("scene")
    s.add_argument("--split", default="query")
    s.add_argument("--json", help="write summary + per-query records here")
    s.add_argument("--plot", help="write the error CDFs here (PNG; matplotlib); several runs "
                   "in one plot: plot-cdf")
    s.add_argument("--reference", default="dataset",
                   help="poses scored against: dataset (cameras.json) or a named reference, "
                        "e.g. map_icp (written by import-7scenes)")
    s.set_defaults(fn=cmd_evaluate)
    s = sub.add_parser("plot-cdf", help="plot the error CDFs of evaluate --json runs (PNG)")
    s.add_argument("runs", nargs="+", help="JSON files of scanloc evaluate --json")
    s.add_argument("--labels", nargs="+", help="one legend label per run (default: file names)")
    s.add_argument("--title")
    s.add_argument("--out", required=True, help="PNG file")
    s.set_defaults(fn=cmd_plot_cdf)
    return p


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    try:
        return int(a.fn(a))
    except ScanlocError as e:
        print(f"scanloc: error: {e.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
