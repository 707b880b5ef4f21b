"""Read a COLMAP sparse model's cameras and image poses (text or binary; points3D not needed).

Layout (COLMAP's "Output Format" page and ``scripts/python/read_write_model.py``):

- ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per line; ``images.txt``: two
  lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then its 2D points (any
  content, possibly empty: skipped). ``#`` starts a comment line.
- ``cameras.bin``: uint64 count, then per camera uint32 id, int32 model id, uint64 width,
  uint64 height, float64 params (as many as the model has); ``images.bin``: uint64 count,
  then per image uint32 id, float64 qw qx qy qz tx ty tz, uint32 camera id, the NUL-terminated
  UTF-8 name, uint64 number of 2D points and 24 bytes per point (float64 x, y, int64 id).
  Little-endian throughout.

When a folder holds both, the binary files are read (COLMAP's own preference). COLMAP 3.12's
``rigs`` / ``frames`` files are ignored: images.{txt,bin} still carry every image's pose.

The pose ``q, t`` is ``cam_from_world`` (x_cam = R(q) x_world + t, OpenCV camera axes), as
scanloc's Pose. COLMAP puts the centre of the top-left pixel at (0.5, 0.5); scanloc (OpenCV)
at (0, 0): ``ColmapCamera.K`` subtracts 0.5 from the principal point.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, BinaryIO, TypeVar

import numpy as np

from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose, matrix_from_quat_wxyz

# COLMAP's camera models: name -> (model id, number of params)
MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5),
    "OPENCV": (4, 8), "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4), "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16),
}
MODEL_NAMES = {mid: name for name, (mid, _) in MODELS.items()}
SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV",
             "OPENCV_FISHEYE")
_T = TypeVar("_T")
_CAM_BYTES, _IMAGE_BYTES = 24, 64  # fixed part of one camera / image record in the .bin files


@dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera: ``model`` name, image ``width`` x ``height`` px, COLMAP ``params``
    (focal lengths and principal point in px with COLMAP's half-pixel convention, then the
    distortion coefficients)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    @property
    def K(self) -> np.ndarray:
        """(3, 3) OpenCV intrinsics (pixel centres at integer coordinates) of a supported
        model."""
        self.check_supported()
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:  # PINHOLE, OPENCV, FULL_OPENCV, OPENCV_FISHEYE: fx fy cx cy first
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])

    def check_supported(self) -> None:
        """InvalidInputError naming the model when scanloc does not import it."""
        if self.model not in SUPPORTED:
            raise InvalidInputError(
                f"COLMAP camera {self.camera_id} uses the camera model {self.model}, which "
                f"scanloc does not import (supported: {', '.join(SUPPORTED)}); undistort the "
                "images first, e.g. with `colmap image_undistorter` (it writes PINHOLE)")

    @property
    def distortion(self) -> tuple[str, np.ndarray]:
        """("none" | "opencv" | "fisheye", coefficients): OpenCV's k1 k2 p1 p2 [k3 k4 k5 k6]
        vector (cv2.undistort) or its fisheye k1 k2 k3 k4 (cv2.fisheye)."""
        self.check_supported()
        p = np.array(self.params)
        zero = np.zeros(4)
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            coeffs = zero
        elif self.model in ("SIMPLE_RADIAL", "RADIAL"):  # k1 [k2]
            coeffs = np.r_[p[3:], np.zeros(7 - len(p))]
        else:  # OPENCV k1 k2 p1 p2, FULL_OPENCV k1 k2 p1 p2 k3 k4 k5 k6, fisheye k1-k4
            coeffs = p[4:]
        if not np.any(coeffs):
            return "none", zero
        return ("fisheye" if self.model == "OPENCV_FISHEYE" else "opencv"), coeffs

    def pinhole(self) -> Camera:
        """The pinhole Camera of K (the image as it is when there is no distortion)."""
        return Camera.from_K(self.K, self.width, self.height)


@dataclass(frozen=True)
class ColmapImage:
    """One registered image: COLMAP ids, ``name`` relative to the image folder (``/``
    separated) and its ``pose`` cam_from_world (metres when the model is)."""

    image_id: int
    camera_id: int
    name: str
    pose: Pose


@dataclass(frozen=True)
class ColmapModel:
    """``format`` "text" or "binary"; ``images`` in file order."""

    root: Path
    format: str
    cameras: dict[int, ColmapCamera]
    images: tuple[ColmapImage, ...]


def _camera(where: str, cid: int, model: str, width: int, height: int,
            params: list[float]) -> ColmapCamera:
    if model not in MODELS:
        raise SceneFormatError(f"{where}: unknown COLMAP camera model {model!r}")
    n = MODELS[model][1]
    if len(params) != n:
        raise SceneFormatError(f"{where}: camera model {model} has {n} parameters, got "
                               f"{len(params)}")
    if width <= 0 or height <= 0 or not all(np.isfinite(params)):
        raise SceneFormatError(f"{where}: width, height and parameters must be positive / "
                               "finite")
    cam = ColmapCamera(cid, model, width, height, tuple(float(x) for x in params))
    if model in SUPPORTED:
        try:
            cam.pinhole()
        except InvalidInputError as e:
            raise SceneFormatError(f"{where}: {e.message}") from e
    return cam


def _image(where: str, iid: int, q: list[float], t: list[float], cid: int,
           name: str) -> ColmapImage:
    qa, ta = np.array(q, float), np.array(t, float)
    if not (np.all(np.isfinite(qa)) and np.all(np.isfinite(ta))):
        raise SceneFormatError(f"{where}: the pose of image {name!r} is not finite")
    if np.linalg.norm(qa) < 1e-6:
        raise SceneFormatError(f"{where}: image {name!r} has a zero quaternion")
    p = PurePosixPath(name.replace("\\", "/"))
    if not name or p.is_absolute() or ".." in p.parts:
        raise SceneFormatError(f"{where}: image name {name!r} is not a relative path inside "
                               "the image folder")
    return ColmapImage(iid, cid, str(p), Pose(matrix_from_quat_wxyz(qa), ta))


def _lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"cannot read {path}: {e}") from e
    return [(i, ln.strip()) for i, ln in enumerate(text.splitlines(), 1)]


def _numbers(where: str, fields: list[str], kind: Callable[[str], _T]) -> list[_T]:
    try:
        return [kind(x) for x in fields]
    except ValueError as e:
        raise SceneFormatError(f"{where}: {e}") from e


def read_cameras_text(path: Path) -> dict[int, ColmapCamera]:
    cams: dict[int, ColmapCamera] = {}
    for i, line in _lines(path):
        if not line or line.startswith("#"):
            continue
        f = line.split()
        where = f"{path} line {i}"
        if len(f) < 4:
            raise SceneFormatError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., "
                                   f"got {line!r}")
        cid, w, h = _numbers(where, [f[0], f[2], f[3]], int)
        cams[cid] = _camera(where, cid, f[1], w, h, _numbers(where, f[4:], float))
    return cams


def read_images_text(path: Path) -> list[ColmapImage]:
    images: list[ColmapImage] = []
    lines = _lines(path)
    k = 0
    while k < len(lines):
        i, line = lines[k]
        k += 1
        if not line or line.startswith("#"):
            continue
        where = f"{path} line {i}"
        if k < len(lines) and len(lines[k][1].split()) % 3:  # POINTS2D: X Y POINT3D_ID ...
            raise SceneFormatError(
                f"{path} line {lines[k][0]}: expected the 2D points (X Y POINT3D_ID ...) of "
                f"the image on line {i}: COLMAP writes two lines per image, the second "
                "possibly empty")
        k += 1  # the POINTS2D line, not needed
        f = line.split(maxsplit=9)
        if len(f) < 10:
            raise SceneFormatError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                                   f"NAME, got {line!r}")
        v = _numbers(where, f[1:8], float)
        iid, cid = _numbers(where, [f[0], f[8]], int)
        images.append(_image(where, iid, v[:4], v[4:], cid, f[9].strip()))
    return images


class _Reader:
    """Little-endian reads from a .bin file; a read past its end is a SceneFormatError."""

    def __init__(self, path: Path, f: BinaryIO) -> None:
        self.path, self.f = path, f
        self.size = path.stat().st_size

    def unpack(self, fmt: str, what: str) -> tuple[Any, ...]:
        n = struct.calcsize("<" + fmt)
        data = self.f.read(n)
        if len(data) < n:
            raise SceneFormatError(f"{self.path} is truncated (reading {what})")
        return struct.unpack("<" + fmt, data)

    def count(self, min_bytes: int, what: str) -> int:
        (n,) = self.unpack("Q", f"the number of {what}")
        if n * min_bytes > self.size - self.f.tell():
            raise SceneFormatError(f"{self.path} is truncated or corrupt: it declares {n} "
                                   f"{what}, more than its {self.size} bytes can hold")
        return int(n)

    def name(self, what: str) -> str:
        start = self.f.tell()
        chunk = self.f.read(4096)
        end = chunk.find(b"\0")
        if end < 0:
            raise SceneFormatError(f"{self.path} is truncated or corrupt (no end to the name "
                                   f"of {what})")
        self.f.seek(start + end + 1)
        try:
            return chunk[:end].decode("utf-8")
        except UnicodeDecodeError as e:
            raise SceneFormatError(f"{self.path}: the name of {what} is not UTF-8") from e

    def skip(self, n: int, what: str) -> None:
        if self.f.tell() + n > self.size:
            raise SceneFormatError(f"{self.path} is truncated (reading {what})")
        self.f.seek(n, 1)

    def end(self) -> None:
        if self.f.tell() != self.size:
            raise SceneFormatError(f"{self.path} is corrupt: {self.size - self.f.tell()} bytes "
                                   "after its last record")


def _open_bin(path: Path) -> BinaryIO:
    try:
        return open(path, "rb")
    except OSError as e:
        raise SceneFormatError(f"cannot read {path}: {e}") from e


def read_cameras_binary(path: Path) -> dict[int, ColmapCamera]:
    cams: dict[int, ColmapCamera] = {}
    with _open_bin(path) as f:
        r = _Reader(path, f)
        for k in range(r.count(_CAM_BYTES, "cameras")):
            cid, mid, w, h = r.unpack("IiQQ", f"camera {k}")
            where = f"{path} camera {cid}"
            if mid not in MODEL_NAMES:
                raise SceneFormatError(f"{where}: unknown COLMAP camera model id {mid}")
            model = MODEL_NAMES[mid]
            params = list(r.unpack("d" * MODELS[model][1], f"camera {cid}"))
            cams[cid] = _camera(where, cid, model, w, h, params)
        r.end()
    return cams


def read_images_binary(path: Path) -> list[ColmapImage]:
    images: list[ColmapImage] = []
    with _open_bin(path) as f:
        r = _Reader(path, f)
        for k in range(r.count(_IMAGE_BYTES + 9, "images")):
            iid, *v, cid = r.unpack("I7dI", f"image {k}")
            name = r.name(f"image {iid}")
            (n_points,) = r.unpack("Q", f"image {iid}")
            r.skip(24 * n_points, f"the 2D points of image {iid}")
            images.append(_image(f"{path} image {iid}", iid, v[:4], v[4:], cid, name))
        r.end()
    return images


def _hint(root: Path) -> str:
    """' (a model is in ...)' naming sub-folders that hold one (e.g. sparse/0), else ''."""
    found = sorted({p.parent for pat in ("*/cameras.*", "*/*/cameras.*")
                    for p in root.glob(pat) if p.suffix in (".txt", ".bin")})
    return f" (models found in: {', '.join(str(p) for p in found[:3])})" if found else ""


def read_model(root: str | Path) -> ColmapModel:
    """The cameras and images of the COLMAP model folder ``root`` (module docstring).

    SceneFormatError for a missing folder or files, a malformed line, a truncated or
    corrupt .bin, duplicate image ids or names, or an image naming an unknown camera."""
    root = Path(root)
    if not root.is_dir():
        raise SceneFormatError(f"COLMAP model folder not found: {root}")
    if (root / "cameras.bin").is_file() and (root / "images.bin").is_file():
        fmt = "binary"
        cams = read_cameras_binary(root / "cameras.bin")
        images = read_images_binary(root / "images.bin")
    elif (root / "cameras.txt").is_file() and (root / "images.txt").is_file():
        fmt = "text"
        cams = read_cameras_text(root / "cameras.txt")
        images = read_images_text(root / "images.txt")
    else:
        have = sorted(p.name for p in root.iterdir()
                      if p.stem in ("cameras", "images") and p.suffix in (".txt", ".bin"))
        raise SceneFormatError(
            f"not a COLMAP model: {root} needs cameras.txt + images.txt or cameras.bin + "
            f"images.bin (found: {', '.join(have) or 'neither'}){_hint(root)}")
    if not images:
        raise SceneFormatError(f"the COLMAP model {root} has no registered images")
    seen_ids: set[int] = set()
    seen_names: set[str] = set()
    for im in images:
        if im.camera_id not in cams:
            raise SceneFormatError(f"COLMAP image {im.name!r} uses camera {im.camera_id}, "
                                   f"which the model's cameras file does not list")
        if im.image_id in seen_ids or im.name in seen_names:
            raise SceneFormatError(f"the COLMAP model lists image {im.image_id} "
                                   f"{im.name!r} twice")
        seen_ids.add(im.image_id)
        seen_names.add(im.name)
    return ColmapModel(root, fmt, cams, tuple(images))
