"""Import an E57 file (ASTM E2807) holding scans and pinhole photos with poses, as
terrestrial scanners with a camera write it, into a scene directory.

Read through pye57's bindings of libE57Format (``pye57.libe57``):

- ``/data3D`` (the scans) is not converted: the file itself becomes the scene's
  ``cloud.e57`` (a copy, or a symlink with ``link=True``), which core.io.clouds reads with
  every scan moved into the file frame by its pose. Checked here from the headers only: at
  least one scan, points, cartesian or spherical coordinates, colour in every scan or
  intensity in every scan.
- ``/images2D``: each Image2D with a ``pinholeRepresentation`` and a ``pose`` becomes a
  scene image. Its ``jpegImage`` / ``pngImage`` blob is written unchanged to
  ``images/e57_NNNN.jpg|png`` (NNNN its index in /images2D) after checking that it decodes
  to ``imageWidth`` x ``imageHeight``. Intrinsics: ``fx = focalLength / pixelWidth``,
  ``fy = focalLength / pixelHeight`` (focal length and pixel size in metres),
  ``cx, cy = principalPointX, principalPointY`` (pixels, taken as OpenCV's pixel-centre
  coordinates); no distortion (E57 1.0 has no distortion model: the images are taken as
  undistorted; an ``imageMask`` is ignored).
- Skipped and counted in the report: spherical and cylindrical images (panoramas, no
  pinhole model), images with only a ``visualReferenceRepresentation`` (no projection
  model) and pinhole images without a ``pose``.

Poses. An E57 ``pose`` (``rotation`` quaternion w, x, y, z; ``translation`` x, y, z metres)
maps the element's own frame into the file frame, ``x_file = R(q) x_local + translation``,
for images as for scans (libE57Format's Image2D docs: "a rigid body transform that describes
the coordinate frame of the camera in the file-level coordinate system"; pye57's
``E57.to_global`` applies a scan's pose the same way). The pinhole camera frame has x to the
right, y *up* and the camera looking along *-z*: CloudCompare's E57 reader
(CloudCompare/CloudCompare, libs/qCC_io/E57Filter.cpp, ``LoadImage``) hands the pose
unchanged to a ``ccCameraSensor``, whose ``fromLocalCoordToImageCoord``
(libs/qCC_db/src/ccCameraSensor.cpp) projects ``(x, y, -z)``, and readers checked against
scanner files convert to OpenCV by right-multiplying the pose by ``diag(1, -1, -1)``. So the
OpenCV camera (x right, y down, z forward) is ``diag(1, -1, -1)`` times the E57 camera and
scanloc's cam_from_world is ``R = diag(1, -1, -1) R(q)^T``, ``t = -R translation``
(``pose_from_e57``; ``e57_pose`` is its inverse).

Split: every image is ``train`` unless ``query`` selects it (``select_query``): ``A:B:STEP``
over the pinhole images in file order (``::8`` every 8th, ``3::8`` every 8th from the
fourth), or a comma-separated list of Image2D names.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.datasets.rgbd import Progress, parse_slice
from core.errors import InvalidInputError, ScanlocError, SceneFormatError
from core.geometry import Camera, Pose, matrix_from_quat_wxyz, quat_wxyz_from_matrix
from core.io.clouds import CLOUD_SUFFIXES
from core.io.scenes import image_record, write_cameras

#: OpenCV camera axes from E57 pinhole camera axes (y up -> down, looking along -z -> +z)
CV_FROM_E57 = np.diag([1.0, -1.0, -1.0])
_SLICE_RE = re.compile(r"[\d\s:]*")
_COLOURS = ("colorRed", "colorGreen", "colorBlue")
_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_BLOBS = (("jpegImage", "jpg"), ("pngImage", "png"))


@dataclass(frozen=True)
class E57Image:
    """A pinhole image of /images2D: its ``index`` there, ``name`` (the Image2D's, else
    ``image<index>``), pinhole ``camera`` (px), ``pose`` (cam_from_world, OpenCV axes,
    metres, file frame), blob ``fmt`` ("jpg" or "png") and size ``n_bytes``."""

    index: int
    name: str
    camera: Camera
    pose: Pose
    fmt: str
    n_bytes: int


@dataclass(frozen=True)
class E57ImportReport:
    """``n_images2d`` Image2D entries, ``n_pinhole`` of them imported (``n_train`` +
    ``n_query``), ``skipped`` the others by reason (spherical, cylindrical,
    visual_reference, no_pose, no_representation); ``n_scans`` / ``n_points`` of /data3D;
    ``cloud`` the scene's cloud file name, ``linked`` whether it is a symlink; ``seconds``
    wall time."""

    n_train: int
    n_query: int
    n_images2d: int
    n_pinhole: int
    skipped: dict[str, int]
    n_scans: int
    n_points: int
    cloud: str
    linked: bool
    seconds: float


def _e57_error(path: Path, e: Exception) -> SceneFormatError:
    """libE57's messages run over several lines (a debug trace): keep the first."""
    first = (str(e).strip().splitlines() or [type(e).__name__])[0]
    return SceneFormatError(f"cannot read E57 file {path}: {first}")


@contextmanager
def open_e57(path: Path) -> Iterator[Any]:
    """The E57 file opened for reading (a pye57.E57); SceneFormatError when it is missing,
    truncated or corrupt, also for libE57 errors raised while it is open."""
    import pye57
    from pye57 import libe57

    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(f"E57 file not found: {path}")
    try:
        e57 = pye57.E57(str(path))
    except (libe57.E57Exception, OSError, ValueError) as e:
        raise _e57_error(path, e) from e
    try:
        yield e57
    except ScanlocError:
        raise
    except (libe57.E57Exception, ValueError) as e:  # a node missing or of the wrong type,
        raise _e57_error(path, e) from e           # a blob failing its checksum, ...
    finally:
        e57.close()


def pose_from_e57(q_wxyz: np.ndarray, translation: np.ndarray) -> Pose:
    """scanloc cam_from_world (OpenCV axes) from an E57 image pose: rotation quaternion
    (4,) (w, x, y, z; any norm > 0) and translation (3,) m of the camera frame (x right,
    y up, looking along -z) in the file frame (module docstring)."""
    R = CV_FROM_E57 @ matrix_from_quat_wxyz(np.asarray(q_wxyz, float)).T
    return Pose(R, -R @ np.asarray(translation, float))


def e57_pose(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``pose_from_e57``: (quaternion (4,) w, x, y, z with w >= 0, translation
    (3,) m) of a cam_from_world ``pose``."""
    return quat_wxyz_from_matrix(pose.R.T @ CV_FROM_E57), pose.center


def _number(node: Any, key: str, where: str) -> float:
    """The finite number ``key`` of a StructureNode (Float, Integer or ScaledInteger)."""
    from pye57 import libe57

    if not node.isDefined(key):
        raise SceneFormatError(f"{where} lacks {key}")
    child = node[key]
    if isinstance(child, libe57.ScaledIntegerNode):
        v = float(child.scaledValue())
    elif isinstance(child, libe57.FloatNode | libe57.IntegerNode):
        v = float(child.value())
    else:
        raise SceneFormatError(f"{where}.{key} is not a number")
    if not np.isfinite(v):
        raise SceneFormatError(f"{where}.{key} is not finite: {v}")
    return v


def _string(node: Any, key: str) -> str | None:
    from pye57 import libe57

    if not node.isDefined(key):
        return None
    child = node[key]
    return str(child.value()) if isinstance(child, libe57.StringNode) else None


def _read_pose(node: Any, where: str) -> Pose:
    pose = node["pose"]
    q = np.array([_number(pose["rotation"], k, f"{where}.pose.rotation") for k in "wxyz"]) \
        if pose.isDefined("rotation") else np.array([1.0, 0.0, 0.0, 0.0])
    t = np.array([_number(pose["translation"], k, f"{where}.pose.translation")
                  for k in "xyz"]) if pose.isDefined("translation") else np.zeros(3)
    if np.linalg.norm(q) < 1e-9:
        raise SceneFormatError(f"{where}.pose.rotation is a zero quaternion")
    return pose_from_e57(q, t)


def _read_pinhole(node: Any, index: int, name: str) -> E57Image:
    where = f"/images2D/{index} ({name})"
    rep = node["pinholeRepresentation"]
    w, h = (_number(rep, k, f"{where}.pinholeRepresentation")
            for k in ("imageWidth", "imageHeight"))
    f, pw, ph = (_number(rep, k, f"{where}.pinholeRepresentation")
                 for k in ("focalLength", "pixelWidth", "pixelHeight"))
    cx, cy = (_number(rep, k, f"{where}.pinholeRepresentation")
              for k in ("principalPointX", "principalPointY"))
    if w < 1 or h < 1 or w != int(w) or h != int(h):
        raise SceneFormatError(f"{where}: image size {w} x {h} px is not positive whole pixels")
    if min(f, pw, ph) <= 0:
        raise SceneFormatError(f"{where}: focalLength {f}, pixelWidth {pw} and pixelHeight "
                               f"{ph} (metres) must be positive")
    blob = next(((k, fmt) for k, fmt in _BLOBS if rep.isDefined(k)), None)
    if blob is None:
        raise SceneFormatError(f"{where}: the pinhole image has no jpegImage or pngImage blob")
    n_bytes = int(rep[blob[0]].byteCount())
    try:
        camera = Camera(f / pw, f / ph, cx, cy, int(w), int(h))
    except InvalidInputError as e:
        raise SceneFormatError(f"{where}: {e.message}") from e
    return E57Image(index, name, camera, _read_pose(node, where), blob[1], n_bytes)


def list_images(e57: Any) -> tuple[list[E57Image], int, dict[str, int]]:
    """(pinhole images with poses in /images2D order, number of Image2D entries, skipped
    entries by reason) of an open E57 (``open_e57``)."""
    from pye57 import libe57

    root = e57.root
    if not root.isDefined("images2D"):
        return [], 0, {}
    vec = root["images2D"]
    if not isinstance(vec, libe57.VectorNode):
        raise SceneFormatError("/images2D is not a vector")
    images: list[E57Image] = []
    skipped: Counter[str] = Counter()
    for i in range(vec.childCount()):
        node = vec[i]
        if not isinstance(node, libe57.StructureNode):
            raise SceneFormatError(f"/images2D/{i} is not a structure")
        name = _string(node, "name") or f"image{i}"
        if node.isDefined("pinholeRepresentation"):
            if node.isDefined("pose"):
                images.append(_read_pinhole(node, i, name))
            else:
                skipped["no_pose"] += 1
        else:
            kind = next((k for k in ("spherical", "cylindrical", "visualReference")
                         if node.isDefined(f"{k}Representation")), "no_representation")
            skipped["visual_reference" if kind == "visualReference" else kind] += 1
    return images, int(vec.childCount()), dict(skipped)


def check_scans(e57: Any, path: Path) -> tuple[int, int]:
    """(scans, points) of /data3D from the headers; SceneFormatError when core.io.clouds
    could not make a cloud of them (no points, no coordinates, neither colour nor
    intensity)."""
    n = int(e57.scan_count) if e57.root.isDefined("data3D") else 0
    fields = [set(e57.get_header(i).point_fields) for i in range(n)]
    points = sum(int(e57.get_header(i).point_count) for i in range(n))
    if not n or not points:
        raise SceneFormatError(f"{path} has no scan points (/data3D: {n} scans, {points} "
                               "points): a scene needs the point cloud")
    for i, f in enumerate(fields):
        if not (set(_CARTESIAN) <= f or set(_SPHERICAL) <= f):
            raise SceneFormatError(f"{path} scan {i} has neither cartesian nor spherical "
                                   "coordinates")
    if not (all(set(_COLOURS) <= f for f in fields) or all("intensity" in f for f in fields)):
        raise SceneFormatError(f"{path}: the scans have neither colour (colorRed/Green/Blue "
                               "in every scan) nor intensity (in every scan)")
    return n, points


def select_query(text: str | None, images: list[E57Image]) -> set[int]:
    """Positions in ``images`` of the query split: none for None / empty; ``A:B:STEP`` (a
    python slice over the list, stop clipped; ``A`` alone one image); else a comma-separated
    list of Image2D names. InvalidInputError on bad syntax, unknown names or an empty
    selection."""
    if text is None or not text.strip():
        return set()
    if _SLICE_RE.fullmatch(text):
        chosen = set(range(len(images))[parse_slice(text)])
        if not chosen:
            raise InvalidInputError(f"--query {text!r} selects none of the {len(images)} "
                                    f"pinhole images (positions 0-{len(images) - 1})")
        return chosen
    names = [s.strip() for s in text.split(",") if s.strip()]
    where = {im.name: k for k, im in enumerate(images)}
    unknown = [s for s in names if s not in where]
    if unknown:
        known = ", ".join(list(where)[:5]) + (", ..." if len(where) > 5 else "")
        raise InvalidInputError(f"--query: no pinhole image named {unknown[0]!r} "
                                f"(names: {known})")
    return {where[s] for s in names}


def read_blob(e57: Any, im: E57Image) -> bytes:
    """The image file bytes (JPEG or PNG) of ``im``, checked to decode to its size."""
    rep = e57.root["images2D"][im.index]["pinholeRepresentation"]
    data = bytes(rep["jpegImage" if im.fmt == "jpg" else "pngImage"].read_buffer())
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    where = f"/images2D/{im.index} ({im.name})"
    if img is None:
        raise SceneFormatError(f"{where}: the {im.fmt.upper()} blob does not decode")
    if img.shape[:2] != (im.camera.height, im.camera.width):
        raise SceneFormatError(f"{where}: the image is {img.shape[1]} x {img.shape[0]} px, "
                               f"its pinholeRepresentation says {im.camera.width} x "
                               f"{im.camera.height}")
    return data


def _check_dst(dst: Path) -> None:
    """InvalidInputError when ``dst`` is a file or already holds a cloud other than
    cloud.e57 (a scene has one cloud)."""
    if dst.exists() and not dst.is_dir():
        raise InvalidInputError(f"destination {dst} is a file, not a directory")
    others = sorted(p.name for p in dst.glob("cloud.*")
                    if p.suffix.lower() in CLOUD_SUFFIXES and p.name != "cloud.e57")
    if others:
        raise InvalidInputError(f"{dst} already holds {', '.join(others)}: import into a new "
                                "directory (a scene has one cloud)")


def _place_cloud(src: Path, dst: Path, link: bool) -> bool:
    """Make dst/cloud.e57 a copy of ``src`` or (``link``) a symlink to its real path; a
    cloud.e57 that is ``src``'s file itself is left alone. Whether it is a symlink."""
    target, real = dst / "cloud.e57", src.resolve()
    if target.exists() and not target.is_symlink() and os.path.samefile(target, real):
        return False
    if target.is_symlink() or target.exists():
        target.unlink()
    if link:
        target.symlink_to(real)
    else:
        shutil.copyfile(real, target)
    return link


def import_e57(src: Path, dst: Path, query: str | None = None, link: bool = False,
               progress: Progress | None = None) -> E57ImportReport:
    """Import the E57 file ``src`` into scene directory ``dst`` (module docstring):
    cloud.e57, images/e57_NNNN.jpg|png and cameras.json (extra keys per image: ``name``,
    ``e57_index``). ``query`` selects the query images (``select_query``), the rest are
    train. ``link``: cloud.e57 becomes a symlink to ``src`` instead of a copy.
    ``progress(stage, fraction)`` with stages images and cloud. SceneFormatError when the
    file has no pinhole images with poses (naming what it has instead) or no usable scans."""
    t0 = time.perf_counter()
    src, dst = Path(src), Path(dst)
    report = progress or (lambda stage, frac: None)
    _check_dst(dst)
    with open_e57(src) as e57:
        images, n_entries, skipped = list_images(e57)
        if not images:
            what = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(skipped.items()))
            has = f"{n_entries} images, none pinhole with a pose ({what})" if n_entries \
                else "no images (/images2D is empty or missing)"
            raise SceneFormatError(f"{src} has {has}; import-e57 needs the scanner's pinhole "
                                   "photos with their poses")
        n_scans, n_points = check_scans(e57, src)
        query_set = select_query(query, images)
        if len(query_set) == len(images):
            raise InvalidInputError(f"--query {query!r} selects all {len(images)} pinhole "
                                    "images: leave some for the map (train)")
        records: list[dict[str, object]] = []
        try:
            (dst / "images").mkdir(parents=True, exist_ok=True)
            for k, im in enumerate(images):
                report("images", k / len(images))
                name = f"images/e57_{im.index:04d}.{im.fmt}"
                (dst / name).write_bytes(read_blob(e57, im))
                rec = image_record(name, "query" if k in query_set else "train", im.camera,
                                   im.pose)
                rec.update(name=im.name, e57_index=im.index)
                records.append(rec)
        except OSError as e:
            raise InvalidInputError(f"cannot write the scene to {dst}: {e}") from e
    report("cloud", 0.0)
    try:
        linked = _place_cloud(src, dst, link)
        write_cameras(dst, records, source=src.name)
    except OSError as e:
        raise InvalidInputError(f"cannot write the scene to {dst}: {e}") from e
    report("cloud", 1.0)
    return E57ImportReport(len(images) - len(query_set), len(query_set), n_entries,
                           len(images), skipped, n_scans, n_points, "cloud.e57", linked,
                           time.perf_counter() - t0)
