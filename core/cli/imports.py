"""The ``scanloc import-*`` commands: dataset and scan importers that write a scene directory
(docs/SCENE_FORMAT.md). core/cli/main.py adds them to its parser with ``add_import_commands``."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from core.errors import InvalidInputError


def console_progress() -> Callable[[str, float], None]:
    """A fresh progress display for one command (core.progress.ConsoleProgress: a bar with
    the time left on a terminal, plain lines otherwise)."""
    from core.progress import ConsoleProgress

    return ConsoleProgress()


def check_imported(scene: Path) -> dict[str, object] | None:
    """The view check of a scene just written (core.build.viewcheck, as build-map runs it),
    as warnings on stderr: the scene is written either way, and build-map refuses what the
    check refuses (unless --allow-weak-views). Its summary, or None for a scene without
    training images or one the check refused as a whole."""
    from core.build.defaults import VIEWS
    from core.build.viewcheck import check_views
    from core.errors import SceneFormatError
    from core.io.scenes import read_scene

    s = read_scene(scene)
    train = s.split("train")
    if not train:
        return None
    try:
        result = check_views(s.load_cloud(), train, VIEWS | {"allow_weak": True})
    except SceneFormatError as e:
        print(f"scanloc: warning: {e.message} (build-map will refuse this scene)",
              file=sys.stderr)
        return None
    for f in result.weak:
        print(f"scanloc: warning: training view {f} does not agree with the cloud at its pose "
              "(build-map refuses it unless --allow-weak-views)", file=sys.stderr)
    return result.to_dict()


def cmd_import_7scenes(a: argparse.Namespace) -> int:
    """7-Scenes (flat folder or seq-XX sequences), or a 12-Scenes scene folder, detected."""
    from core.datasets.sevenscenes import import_7scenes, parse_slice
    from core.datasets.twelvescenes import scene_root

    if scene_root(Path(a.src)) is not None:
        if not (a.color_baseline and a.color_rotation and a.icp_reference):
            raise InvalidInputError("--no-color-baseline, --no-color-rotation and "
                                    "--no-icp-reference are 7-Scenes "
                                    "options: a 12-Scenes scene has registered depth and no "
                                    "ICP references")
        return cmd_import_12scenes(a)
    train = parse_slice(a.train) if a.train is not None else None
    query = parse_slice(a.query) if a.query is not None else None
    rep = import_7scenes(Path(a.src), Path(a.scene), train, query,
                         voxel_size=a.voxel_size, color_baseline=a.color_baseline,
                         color_rotation=a.color_rotation, progress=console_progress())
    out = dict(rep.__dict__)
    if a.icp_reference:
        from core.datasets.reference import add_icp_references

        out["icp_reference"] = add_icp_references(Path(a.scene), Path(a.src),
                                                  progress=console_progress())
    out["views"] = check_imported(Path(a.scene))
    print(json.dumps(out, default=str))
    return 0


def cmd_import_tum(a: argparse.Namespace) -> int:
    from core.datasets.tum import import_tum

    rep = import_tum(Path(a.src), Path(a.scene), a.train, a.query, camera=a.camera,
                     voxel_size=a.voxel_size, max_dt=a.max_dt, progress=console_progress())
    print(json.dumps(rep.__dict__ | {"views": check_imported(Path(a.scene))}, default=str))
    return 0


def cmd_import_e57(a: argparse.Namespace) -> int:
    from core.datasets.e57images import import_e57

    rep = import_e57(Path(a.src), Path(a.scene), a.query, link=a.link, progress=console_progress())
    print(json.dumps(rep.__dict__ | {"views": check_imported(Path(a.scene))}, default=str))
    return 0


def cmd_import_colmap(a: argparse.Namespace) -> int:
    from core.datasets.colmap import import_colmap

    rep = import_colmap(Path(a.model), Path(a.images), Path(a.cloud), Path(a.scene), a.query,
                        train=a.train, link=a.link, progress=console_progress())
    for w in rep.warnings:
        print(f"scanloc: warning: {w}", file=sys.stderr)
    print(json.dumps(rep.__dict__ | {"views": check_imported(Path(a.scene))}, default=str))
    return 0


def cmd_import_12scenes(a: argparse.Namespace) -> int:
    from core.datasets.rgbd import parse_slice
    from core.datasets.twelvescenes import import_12scenes

    train = parse_slice(a.train) if a.train is not None else None
    query = parse_slice(a.query) if a.query is not None else None
    rep = import_12scenes(Path(a.src), Path(a.scene), train, query, voxel_size=a.voxel_size,
                          progress=console_progress())
    print(json.dumps(rep.__dict__ | {"views": check_imported(Path(a.scene))}, default=str))
    return 0


def add_import_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The import-* subcommands, in the order ``scanloc --help`` lists them."""
    s = sub.add_parser("import-7scenes", help="fuse 7-Scenes (or 12-Scenes) RGB-D frames into "
                       "a scene dir; the layout is detected")
    s.add_argument("src")
    s.add_argument("scene")
    s.add_argument("--train", help="frame slice A:B:STEP; required for a flat folder of "
                   "frames; with seq-XX folders: frames of each TrainSplit sequence "
                   "(default 0::10)")
    s.add_argument("--query", help="frame slice C:D:STEP; required for a flat folder of "
                   "frames; with seq-XX folders: frames of each TestSplit sequence "
                   "(default 0::10)")
    s.add_argument("--voxel-size", type=float, default=0.01, help="metres (default 0.01)")
    s.add_argument("--no-icp-reference", dest="icp_reference", action="store_false",
                   help="skip the map-consistent reference poses of the queries (each query's "
                        "depth aligned to the cloud by ICP; evaluate --reference map_icp)")
    s.add_argument("--no-color-baseline", dest="color_baseline", action="store_false",
                   help="ignore the IR-RGB baseline: write the depth-camera pose")
    s.add_argument("--no-color-rotation", dest="color_rotation", action="store_false",
                   help="translation-only colour registration (tx, ty and intrinsics; no "
                        "rotation or tz), as imports before the rigid model")
    s.set_defaults(fn=cmd_import_7scenes)
    s = sub.add_parser("import-tum", help="fuse a TUM RGB-D sequence into a scene dir")
    s.add_argument("src", help="an extracted rgbd_dataset_freiburgN_... folder")
    s.add_argument("scene")
    for k in ("train", "query"):
        s.add_argument(f"--{k}", required=True,
                       help="A:B:STEP indices into the associated frames (rgb with depth and "
                            "pose), or As:Bs:STEP seconds since the first (STEP in frames)")
    s.add_argument("--camera", choices=["fr1", "fr2", "fr3", "ros"],
                   help="intrinsics (default: from the folder name rgbd_dataset_freiburgN_)")
    s.add_argument("--voxel-size", type=float, default=0.01, help="metres (default 0.01)")
    s.add_argument("--max-dt", type=float, default=0.02,
                   help="rgb-depth-groundtruth association tolerance, seconds (default 0.02)")
    s.set_defaults(fn=cmd_import_tum)
    s = sub.add_parser("import-e57", help="an E57 scan with its pinhole photos and their "
                       "poses -> scene dir")
    s.add_argument("src", help="E57 file: /data3D scans and /images2D pinhole images with poses")
    s.add_argument("scene")
    s.add_argument("--query", help="images held out as queries: A:B:STEP over the pinhole "
                   "images in file order (e.g. ::8, every 8th), or comma-separated image "
                   "names (default: none, all train)")
    s.add_argument("--link", action="store_true",
                   help="cloud.e57 as a symlink to SRC instead of a copy")
    s.set_defaults(fn=cmd_import_e57)
    s = sub.add_parser("import-colmap", help="a COLMAP model registered to a scan -> scene dir")
    s.add_argument("model", help="COLMAP sparse model folder: cameras + images, .txt or .bin")
    s.add_argument("images", help="the image folder COLMAP ran on")
    s.add_argument("cloud", help="the scan, in the model's frame (metres); copied as is")
    s.add_argument("scene", help="new (or empty) scene folder")
    sel = ("A:B:STEP indices into the images sorted by name, @FILE a list of names, or a glob "
           "on the names (quote it)")
    s.add_argument("--query", required=True, help=sel)
    s.add_argument("--train", help=sel + " (default: every image not in --query)")
    s.add_argument("--link", action="store_true", help="symlink the cloud instead of copying")
    s.set_defaults(fn=cmd_import_colmap)
    s = sub.add_parser("import-12scenes", help="fuse a 12-Scenes scene into a scene dir")
    s.add_argument("src", help="one scene folder as distributed, e.g. apt1/kitchen (data/, "
                   "info.txt, split.txt)")
    s.add_argument("scene")
    s.add_argument("--train", help="frame numbers A:B:STEP among the training frames (all "
                   "but split.txt's sequence0; default 0::10)")
    s.add_argument("--query", help="frame numbers C:D:STEP among the test frames "
                   "(sequence0; default 0::10)")
    s.add_argument("--voxel-size", type=float, default=0.01, help="metres (default 0.01)")
    s.set_defaults(fn=cmd_import_12scenes)
