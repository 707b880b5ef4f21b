"""Batch localization: many photos against one map, poses written in hloc's format.

Query list (``read_query_list``): a text file, one photo per line, ``image fx fy cx cy``
(image path relative to the list's directory or ``image_dir``, or absolute; pixels; ``#``
comments and blank lines skipped), or hloc's ``queries_with_intrinsics.txt`` line, ``image
MODEL width height params...`` with a COLMAP camera model (SIMPLE_PINHOLE, PINHOLE,
SIMPLE_RADIAL, RADIAL, OPENCV; COLMAP's half-pixel principal point is moved to OpenCV's, the
radial / tangential coefficients become the photo's distortion); or a scene directory,
whose ``query`` split (with its intrinsics) is used. With intrinsics "unknown" a line may
hold the image alone (its focal length is estimated with the pose, core.query.localize).

Pose file (``write_poses`` / ``read_poses``): hloc's localization output, one localized photo
per line, ``name qw qx qy qz tx ty tz`` with the ``cam_from_world`` rotation quaternion (w
first) and translation in metres (x_cam = R x_world + t, the map frame); photos that were not
localized have no line. The details of every photo (``LocalizationResult.to_dict``) go to a
JSON file beside it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose, matrix_from_quat_wxyz
from core.io.scenes import load_image, read_scene
from core.map.mapio import Map
from core.pose.prior import PosePrior
from core.query.intrinsics import Mode, resolve_query_camera
from core.query.localize import LocalizationResult, localize_image


@dataclass(frozen=True)
class Query:
    """One photo of a batch: ``name`` as written in the pose file, its path, and pinhole
    intrinsics (``width``/``height`` 0: taken from the image when it is read; ``fx`` 0: none
    given, a line of the image alone)."""

    name: str
    path: Path
    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0
    dist: tuple[float, ...] | None = None  # OpenCV k1 k2 p1 p2 [k3] of the lens


# COLMAP camera models of a query list line (``image MODEL width height params``)
LIST_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


def _colmap_query(name: str, path: Path, parts: list[str], where: str) -> Query:
    """A query of an hloc / COLMAP line ``MODEL width height params`` (``parts``)."""
    from core.datasets.colmap_model import MODELS, ColmapCamera

    model = parts[0].upper()
    if model not in LIST_MODELS:
        known = "" if model in MODELS else " (not a COLMAP camera model)"
        raise InvalidInputError(f"{where}: camera model {parts[0]!r}{known} is not one a query "
                                f"list takes: {', '.join(LIST_MODELS)}")
    n = MODELS[model][1]
    if len(parts) != 3 + n:
        raise InvalidInputError(f"{where}: {model} takes 'width height' and {n} parameters, "
                                f"got {len(parts) - 1} values")
    w, h = (_number(v, where) for v in parts[1:3])
    if not (w.is_integer() and h.is_integer() and w > 0 and h > 0):
        raise InvalidInputError(f"{where}: width and height must be positive integers")
    cam = ColmapCamera(0, model, int(w), int(h), tuple(_number(v, where) for v in parts[3:]))
    K = cam.K
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInputError(f"{where}: focal lengths must be positive")
    kind, coeffs = cam.distortion
    dist = None if kind == "none" else tuple(float(c) for c in coeffs[:5])
    return Query(name, path, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                 int(w), int(h), dist)


def _number(text: str, where: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InvalidInputError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise InvalidInputError(f"{where}: {text!r} is not finite")
    return v


def read_query_list(source: str | Path, bare: bool = False,
                    image_dir: str | Path | None = None) -> list[Query]:
    """The photos of a query list file or of a scene directory's query split (module
    docstring); ``bare``: lines of the image alone are allowed (intrinsics unknown);
    ``image_dir``: where relative image names are (default: the list's directory).
    InvalidInputError naming the line for a malformed list."""
    src = Path(source)
    if src.is_dir():
        return [Query(im.file, im.path, im.camera.fx, im.camera.fy, im.camera.cx, im.camera.cy,
                      im.camera.width, im.camera.height) for im in read_scene(src).split("query")]
    try:
        lines = src.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"cannot read the query list {src}: {e}") from e
    out = []
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        where = f"{src.name} line {n}"
        base = Path(image_dir) if image_dir is not None else src.parent
        path = Path(parts[0]) if Path(parts[0]).is_absolute() else base / parts[0]
        if len(parts) == 1 and bare:
            out.append(Query(parts[0], path, 0.0, 0.0, 0.0, 0.0))
            continue
        if len(parts) > 1 and parts[1][:1].isalpha():
            out.append(_colmap_query(parts[0], path, parts[1:], where))
            continue
        if len(parts) != 5:
            raise InvalidInputError(f"{where}: expected 'image fx fy cx cy' or 'image MODEL "
                                    "width height params'"
                                    + (" or 'image'" if bare else " (or 'image' alone with "
                                       "--intrinsics unknown)") + f", got {len(parts)} fields")
        fx, fy, cx, cy = (_number(p, where) for p in parts[1:])
        if fx <= 0 or fy <= 0:
            raise InvalidInputError(f"{where}: focal lengths must be positive")
        out.append(Query(parts[0], path, fx, fy, cx, cy))
    if not out:
        raise InvalidInputError(f"the query list {src} names no photo")
    return out


def localize_batch(m: Map, queries: list[Query], overrides: dict[str, Any] | None = None,
                   progress: Callable[[str, float], None] | None = None,
                   intrinsics: Mode | None = None, prior: PosePrior | None = None
                   ) -> Iterator[tuple[Query, LocalizationResult | None, str | None]]:
    """Localize every photo; yields (query, result, error). A photo that cannot be read, or
    whose intrinsics do not fit it, yields (query, None, why) and the batch goes on.
    ``intrinsics``: the mode of core.query.localize (None: exact for the photos with intrinsics,
    unknown for those without); ``prior``: one pose prior for every photo."""
    from core.errors import ScanlocError

    for i, q in enumerate(queries):
        if progress:
            progress(f"localizing {q.name}", i / len(queries))
        try:
            img = load_image(q.path)
            h, w = img.shape[:2]
            if (q.width, q.height) not in ((0, 0), (w, h)):
                raise InvalidInputError(f"the image is {w}x{h}, its intrinsics are for "
                                        f"{q.width}x{q.height}")
            if q.fx > 0:
                cam, mode = Camera(q.fx, q.fy, q.cx, q.cy, w, h), intrinsics or "exact"
            else:
                intr, mode = resolve_query_camera(w, h, mode=intrinsics or "unknown")
                cam = intr.camera
            dist = None if q.dist is None else np.array(q.dist)
            yield q, localize_image(m, img, cam, overrides, prior, distortion=dist,
                                    intrinsics=mode), None
        except (ScanlocError, SceneFormatError) as e:
            yield q, None, e.message


def pose_line(name: str, pose: Pose) -> str:
    """``name qw qx qy qz tx ty tz`` (hloc) of a cam_from_world pose; names may not hold
    whitespace."""
    if any(c.isspace() for c in name):
        raise InvalidInputError(f"image name {name!r} holds whitespace: not valid in a pose file")
    q, t = pose.quat_wxyz, pose.t
    return " ".join([name, *(f"{v:.12g}" for v in (*q, *t))])


def write_poses(path: str | Path, results: list[tuple[Query, LocalizationResult | None,
                                                      str | None]]) -> dict[str, Any]:
    """The pose file of the localized photos and ``PATH.json`` with every photo's details;
    returns the JSON document."""
    path = Path(path)
    lines, records = [], []
    for q, res, err in results:
        rec: dict[str, Any] = {"name": q.name}
        if res is None:
            rec |= {"success": False, "reason": err}
        else:
            rec |= res.to_dict()
            if res.success and res.cam_from_world is not None:
                lines.append(pose_line(q.name, res.cam_from_world))
        records.append(rec)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(line + "\n" for line in lines))
    doc = {"poses": str(path), "convention": "cam_from_world: x_cam = R @ x_world + t",
           "localized": len(lines), "queries": records}
    path.with_name(path.name + ".json").write_text(json.dumps(doc, indent=1))
    return doc


def read_poses(path: str | Path) -> dict[str, Pose]:
    """A pose file (hloc's format) as {name: cam_from_world}; InvalidInputError naming the
    line for a malformed one."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"cannot read the pose file {path}: {e}") from e
    poses = {}
    for n, line in enumerate(lines, 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        where = f"{path.name} line {n}"
        if len(parts) != 8:
            raise InvalidInputError(f"{where}: expected 'name qw qx qy qz tx ty tz'")
        vals = np.array([_number(p, where) for p in parts[1:]])
        norm = float(np.linalg.norm(vals[:4]))
        if norm < 1e-9:
            raise InvalidInputError(f"{where}: the quaternion is zero")
        poses[parts[0]] = Pose(matrix_from_quat_wxyz(vals[:4] / norm), vals[4:])
    return poses
