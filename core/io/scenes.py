"""Scene directory I/O (see docs/SCENE_FORMAT.md): cloud.* + cameras.json + images/.

A scene is one place: a dense coloured point cloud (metres, world frame) and posed,
undistorted images with pinhole intrinsics and a split (train / query / ...). The cloud is
``cloud.{ply,pcd,pts,xyz,las,laz,e57}`` (exactly one), read by core.io.clouds.

Georeferenced scenes: ``read_scene`` chooses the scene's ``origin`` (3,) m (cameras.json's
``origin`` key, else ``auto_origin`` of the camera centres: zeros unless they are beyond
LARGE_COORD_M), and everything a Scene hands out is in the local frame ``world - origin``:
each pose's ``t`` becomes ``t + R @ origin`` (camera centre minus origin) and
``Scene.load_cloud`` subtracts the same origin from the cloud's coordinates.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from core.errors import ImageDecodeError, InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose, check_array
from core.io.clouds import (
    CLOUD_SUFFIXES,
    LARGE_COORD_M,
    MAX_POINTS,
    PointCloud,
    auto_origin,
    read_cloud,
)
from core.io.images import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE, header_size

MAX_CAMERAS_BYTES = 64 * 1024 * 1024  # cameras.json of 100k images is ~60 MB
ROTATION_TOLERANCE = 1e-3  # |R R^T - I| of a pose's rotation, at most (float32 round trips)
MAX_ORIGIN_M = 1e8  # a scene origin farther than this is no place on Earth
HEADER_BYTES = 1 << 16  # read first to find an image's size


@dataclass(frozen=True)
class SceneImage:
    """One posed image of a scene. ``path`` is absolute; ``file`` as named in cameras.json.
    ``references``: other reference poses of the image by name (cameras.json's optional
    ``references`` key, e.g. ``map_icp`` from core.datasets.reference)."""

    file: str
    path: Path
    split: str
    camera: Camera
    cam_from_world: Pose
    references: dict[str, Pose] = field(default_factory=dict)

    def reference(self, name: str) -> Pose | None:
        """The pose to score against: ``"dataset"`` (cam_from_world) or a named reference
        (None when this image has none of that name)."""
        return self.cam_from_world if name == "dataset" else self.references.get(name)


@dataclass(frozen=True)
class Scene:
    """``images``' poses are in the local frame (world - ``origin``, metres), like the
    cloud ``load_cloud`` returns; ``origin`` (3,) float64 is zeros for most scenes."""

    root: Path
    cloud_path: Path
    images: tuple[SceneImage, ...]
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def split(self, name: str) -> list[SceneImage]:
        return [im for im in self.images if im.split == name]

    def load_cloud(self, voxel_size: float | None = None,
                   max_points: int = MAX_POINTS) -> PointCloud:
        """The cloud (core.io.clouds.read_cloud) shifted by the scene's origin, optionally
        thinned to one point per ``voxel_size`` m voxel."""
        if not self.cloud_path.is_file():
            names = ", ".join(f"cloud{s}" for s in CLOUD_SUFFIXES)
            raise SceneFormatError(f"point cloud not found: {self.cloud_path} "
                                   f"(a scene has one of {names})")
        return read_cloud(self.cloud_path, origin=self.origin, voxel_size=voxel_size,
                          max_points=max_points)


def find_cloud(root: Path) -> Path:
    """The scene's cloud file: the one ``cloud.<suffix>`` with a readable suffix (any case);
    ``root / "cloud.ply"`` (missing) when there is none; SceneFormatError for several."""
    found = sorted(p for p in root.glob("cloud.*")
                   if p.suffix.lower() in CLOUD_SUFFIXES and p.is_file())
    if len(found) > 1:
        raise SceneFormatError(f"the scene has {len(found)} point clouds "
                               f"({', '.join(p.name for p in found)}): keep exactly one")
    return found[0] if found else root / "cloud.ply"


def write_cloud(path: Path, cloud: PointCloud) -> None:
    """Binary little-endian PLY of the cloud in its file frame (``xyz + origin``): x y z
    float (double when a coordinate exceeds LARGE_COORD_M m), red green blue uchar."""
    n = len(cloud)
    xyz = cloud.xyz + cloud.origin if np.any(cloud.origin) else cloud.xyz
    big = len(xyz) > 0 and float(np.abs(xyz).max()) > LARGE_COORD_M
    ftype, fdt = ("double", "<f8") if big else ("float", "<f4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        f"property {ftype} x\nproperty {ftype} y\nproperty {ftype} z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.empty(n, dtype=[("x", fdt), ("y", fdt), ("z", fdt),
                             ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["r"], rec["g"], rec["b"] = cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rec.tobytes())


def _parse_image(root: Path, i: int, rec: object) -> SceneImage:
    if not isinstance(rec, dict):
        raise SceneFormatError(f"cameras.json images[{i}] must be an object")
    try:
        file = str(rec["file"])
        K = check_array(f"images[{i}].K", rec["K"], (3, 3))
        R = check_array(f"images[{i}].R", rec["R"], (3, 3))
        t = check_array(f"images[{i}].t", rec["t"], (3,))
        width, height = _side(i, "width", rec["width"]), _side(i, "height", rec["height"])
        if width * height > MAX_IMAGE_PIXELS:
            raise SceneFormatError(f"cameras.json images[{i}] declares {width} x {height} = "
                                   f"{width * height} pixels, more than {MAX_IMAGE_PIXELS}")
        split = str(rec.get("split", "train"))
        camera = Camera.from_K(K, width, height)
        _check_rotation(f"images[{i}].R", R)
        refs = rec.get("references") or {}
        if not isinstance(refs, dict):
            raise SceneFormatError(f"cameras.json images[{i}].references must be an object")
        references = {str(k): Pose(check_array(f"images[{i}].references.{k}.R", v["R"], (3, 3)),
                                   check_array(f"images[{i}].references.{k}.t", v["t"], (3,)))
                      for k, v in refs.items()}
    except KeyError as e:
        raise SceneFormatError(f"cameras.json images[{i}] lacks key {e}") from e
    except (TypeError, ValueError, OverflowError) as e:
        raise SceneFormatError(f"cameras.json images[{i}]: {e}") from e
    # lexical check ('..', absolute paths): a scene may symlink its images/ elsewhere
    base = Path(os.path.abspath(root))
    path = Path(os.path.normpath(base / file))
    if base not in path.parents:
        raise SceneFormatError(f"images[{i}].file escapes the scene directory: {file}")
    return SceneImage(file, path, split, camera, Pose(R, t), references)


def _side(i: int, key: str, v: object) -> int:
    """An image side as cameras.json declares it: an integer in [1, MAX_IMAGE_SIDE]."""
    ok = not isinstance(v, bool) and (isinstance(v, int) or (
        isinstance(v, float) and v.is_integer())) and 1 <= v <= MAX_IMAGE_SIDE
    if not ok:
        raise SceneFormatError(f"cameras.json images[{i}].{key} must be an integer number of "
                               f"pixels in [1, {MAX_IMAGE_SIDE}], got {str(v)[:40]}")
    return int(v)  # type: ignore[call-overload]


def _check_rotation(name: str, R: np.ndarray) -> None:
    """SceneFormatError unless R (3, 3) is a rotation: orthonormal within ROTATION_TOLERANCE,
    determinant +1 (a scaled, reflected or random matrix is not a pose)."""
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if not (err <= ROTATION_TOLERANCE and det > 0):
        raise SceneFormatError(
            f"cameras.json {name} is not a rotation (|R R^T - I| = {err:.3g}, det {det:.3g}): "
            "R must be the orthonormal cam_from_world rotation, x_cam = R @ x_world + t")


def _shift(pose: Pose, origin: np.ndarray) -> Pose:
    """cam_from_world -> cam_from_local, local = world - origin: t' = t + R @ origin."""
    return Pose(pose.R, pose.t + pose.R @ origin)


def _scene_origin(doc: dict[str, object], images: tuple[SceneImage, ...]) -> np.ndarray:
    """cameras.json's ``origin`` [x, y, z] m when given, else ``auto_origin`` of the
    camera centres."""
    if "origin" in doc:
        try:
            origin = check_array("cameras.json origin", doc["origin"], (3,))
        except (InvalidInputError, TypeError, ValueError, OverflowError) as e:
            raise SceneFormatError(f"cameras.json origin must be [x, y, z] metres: {e}") from e
        if not np.all(np.abs(origin) <= MAX_ORIGIN_M):
            raise SceneFormatError(f"cameras.json origin must lie within {MAX_ORIGIN_M:g} m of "
                                   f"the file frame's zero, got {origin.tolist()}")
        return origin
    return auto_origin(np.array([-im.cam_from_world.R.T @ im.cam_from_world.t
                                 for im in images]))


def read_scene(root: str | os.PathLike[str]) -> Scene:
    """Read and validate a scene directory (images are not decoded here, the cloud is not
    read). Poses are returned in the scene's local frame (module docstring)."""
    root = Path(root)
    cams = root / "cameras.json"
    if not cams.is_file():
        raise SceneFormatError(f"not a scene directory (no cameras.json): {root}")
    try:
        size = cams.stat().st_size
        if size > MAX_CAMERAS_BYTES:
            raise SceneFormatError(f"cameras.json is {size} bytes, more than the "
                                   f"{MAX_CAMERAS_BYTES} a scene's cameras need")
        doc = json.loads(cams.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise SceneFormatError(f"cameras.json is not UTF-8 text (byte {e.start})") from e
    except RecursionError as e:
        raise SceneFormatError("cameras.json is nested too deeply to be a list of cameras") from e
    except (OSError, json.JSONDecodeError) as e:
        raise SceneFormatError(f"cameras.json is not valid JSON: {e}") from e
    recs = doc.get("images") if isinstance(doc, dict) else None
    if not isinstance(recs, list) or not recs:
        raise SceneFormatError("cameras.json must have a non-empty 'images' list")
    images = tuple(_parse_image(root, i, r) for i, r in enumerate(recs))
    missing = [im.file for im in images if not im.path.is_file()]
    if missing:
        raise SceneFormatError(f"{len(missing)} image files are missing, e.g. {missing[0]}")
    origin = _scene_origin(doc, images)
    if np.any(origin):
        images = tuple(replace(im, cam_from_world=_shift(im.cam_from_world, origin),
                               references={k: _shift(v, origin)
                                           for k, v in im.references.items()})
                       for im in images)
    return Scene(root, find_cloud(root), images, origin)


def write_scene(root: Path, cloud: PointCloud, images: list[dict[str, object]], *,
                origin: np.ndarray | None = None, source: object = None) -> None:
    """Write cloud.ply and cameras.json (image files must already be under root; poses in
    the cloud's file frame; ``origin`` and ``source`` as ``write_cameras``)."""
    root.mkdir(parents=True, exist_ok=True)
    write_cloud(root / "cloud.ply", cloud)
    write_cameras(root, images, origin=origin, source=source)


def write_cameras(root: Path, images: list[dict[str, object]], *,
                  origin: np.ndarray | None = None, source: object = None) -> None:
    """Write root/cameras.json atomically: the ``images`` records (``image_record``), the
    scene's ``origin`` (3,) metres when it is not zero (georeferenced scenes) and the
    importer's ``source`` description when given (JSON-serialisable)."""
    doc: dict[str, object] = {"units": "metres", "convention": "x_cam = R @ x_world + t"}
    if source is not None:
        doc["source"] = source
    if origin is not None and np.any(origin):
        doc["origin"] = np.asarray(origin, np.float64).tolist()
    doc["images"] = images
    atomic_write_text(root / "cameras.json", json.dumps(doc, indent=1))


def image_record(file: str, split: str, camera: Camera, pose: Pose) -> dict[str, object]:
    return {
        "file": file, "split": split, "width": camera.width, "height": camera.height,
        "K": camera.K.tolist(), "R": pose.R.tolist(), "t": pose.t.tolist(),
    }


def check_image_files(images: list[SceneImage] | tuple[SceneImage, ...]) -> None:
    """SceneFormatError unless every image file is a JPEG or PNG whose header declares the
    width x height cameras.json gives it (read from the header: nothing is decoded)."""
    for im in images:
        try:
            with open(im.path, "rb") as f:
                head = f.read(HEADER_BYTES)
                try:
                    fmt, w, h = header_size(head)
                except ImageDecodeError:
                    fmt, w, h = header_size(head + f.read())  # a JPEG's frame after big EXIF
        except OSError as e:
            raise SceneFormatError(f"cannot read image {im.file}: {e}") from e
        except ImageDecodeError as e:
            raise SceneFormatError(f"image {im.file}: {e.message}") from e
        if (w, h) != (im.camera.width, im.camera.height):
            raise SceneFormatError(
                f"image {im.file} is {w} x {h} pixels ({fmt.upper()} header) but cameras.json "
                f"declares {im.camera.width} x {im.camera.height}: the intrinsics must be those "
                "of the pixels in the file")


def decode_image(data: bytes) -> np.ndarray:
    """JPEG/PNG bytes -> (H, W, 3) uint8 BGR. Raises ImageDecodeError."""
    if not data:
        raise ImageDecodeError("image is empty")
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageDecodeError("image could not be decoded (not a complete JPEG or PNG file)")
    return img


def load_image(path: Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 BGR."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise SceneFormatError(f"cannot read image {path}: {e}") from e
    return decode_image(data)


def atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a scene or map is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
