"""Point cloud readers by file suffix (docs/SCENE_FORMAT.md, "Point clouds" has the details).

``READERS``: ``.ply`` / ``.pcd`` through open3d's tensor I/O (float64 kept, intensity read);
``.pts`` / ``.xyz`` through an own float64 ASCII parser (open3d reads PTS as float32 and
drops XYZ colour / intensity columns); ``.las`` / ``.laz`` through laspy (lazrs); ``.e57``
through pye57, every scan placed by its pose and merged. Colour when the file has it, else
intensity (or reflectance) as grey (``grey_from_intensity``), else SceneFormatError.
``read_cloud`` subtracts an ``origin`` (3,) m from the file's coordinates in float64 before
anything else sees them (float32 resolves 60 um at 1 km, 3 cm at 5e5 m) and records it:
file (world) coordinates = ``xyz + origin``.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import SceneFormatError
from core.io.defaults import MAX_POINTS

LARGE_COORD_M = 1e4          # an axis with |coordinate| above this gets an origin offset
ORIGIN_GRID_M = 1000.0       # origins are multiples of this (readable, stable)
BYTES_PER_POINT = 96         # peak memory per raw point while loading (file arrays + copies)
GREY_PERCENTILES = (0.5, 99.5)


@dataclass(frozen=True)
class PointCloud:
    """Coloured cloud: ``xyz`` (N, 3) float64 m in the local frame, ``rgb`` (N, 3) uint8
    (colour, or grey from intensity), ``origin`` (3,) float64 m subtracted from the file's
    coordinates (file frame = ``xyz + origin``; zeros unless georeferenced)."""

    xyz: np.ndarray
    rgb: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise SceneFormatError(f"cloud xyz must be (N, 3), got {self.xyz.shape}")
        if self.rgb.shape != self.xyz.shape:
            raise SceneFormatError(
                f"cloud rgb must match xyz {self.xyz.shape}, got {self.rgb.shape}")
        if np.shape(self.origin) != (3,) or not np.all(np.isfinite(self.origin)):
            raise SceneFormatError(f"cloud origin must be 3 finite numbers, got {self.origin}")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True)
class RawCloud:
    """A reader's output: ``xyz`` (N, 3) float64 m, ``rgb`` (N, 3) or None, ``intensity``."""

    xyz: np.ndarray
    rgb: np.ndarray | None
    intensity: np.ndarray | None


@dataclass(frozen=True)
class CloudReader:
    """``read`` a file; ``count`` its points from its header (None: the format does not say)."""

    read: Callable[[Path], RawCloud]
    count: Callable[[Path], int | None]


_PLY_BYTES = dict(zip(["char", "uchar", "short", "ushort", "int", "uint", "float", "double",
                       "int8", "uint8", "int16", "uint16", "int32", "uint32", "float32",
                       "float64"], [1, 1, 2, 2, 4, 4, 4, 8] * 2, strict=True))


def _header_count(path: Path) -> int | None:
    """The point count a PLY (``element vertex N``) or PCD (``POINTS N``) header declares."""
    ply = path.suffix.lower() == ".ply"
    with open(path, "rb") as f:
        head = f.read(1 << 16).decode("latin-1").splitlines()
    for line in head:
        parts = line.split()
        if parts[:1] == (["end_header"] if ply else ["DATA"]):
            break
        key = parts[:2] == ["element", "vertex"] if ply else parts[:1] == ["POINTS"]
        if key and parts[-1].isdigit() and len(parts) == (3 if ply else 2):
            return int(parts[-1])
    return None


def _check_ply_length(path: Path, n: int) -> None:
    """open3d reads a truncated PLY without error (the missing vertices are garbage): when
    the vertex element comes first, check the file is long enough for its ``n`` records
    (binary: bytes; ascii: non-empty lines)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        end = head.find(b"end_header")
        start = head.find(b"\n", end) + 1
        if end < 0 or start == 0:
            return
        words = [ln.split() for ln in head[:end].decode("latin-1").splitlines()]
        elements = [i for i, w in enumerate(words) if w[:1] == ["element"]] + [len(words)]
        if len(elements) < 2 or words[elements[0]][1:2] != ["vertex"]:
            return
        types = [w[1] for w in words[elements[0] + 1:elements[1]] if w[:1] == ["property"]]
        if any(w[:2] == ["format", "ascii"] for w in words):
            f.seek(start)
            have, need = sum(1 for ln in f if ln.strip()), n
        elif all(t in _PLY_BYTES for t in types):
            have, need = path.stat().st_size - start, n * sum(_PLY_BYTES[t] for t in types)
        else:
            return  # list properties in the vertex element: no fixed record size
    if have < need:
        raise SceneFormatError(f"point cloud is truncated: its header declares {n:,} points "
                               f"and the file is too short for them: {path}")


PCD_DATA = ("ascii", "binary", "binary_compressed")  # what open3d reads correctly
_PCD_NUMBER = re.compile(rb"[-+0-9.eEnaNAinfIF \t\r\n]*")  # ascii PCD rows: numbers only


def _check_pcd(path: Path) -> None:
    """open3d reads a PCD whose DATA it does not know (e.g. zstd) as uninitialised memory and
    an ASCII row with letters as zeros: refuse both before it reads (SceneFormatError)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        data = next((ln.split() for ln in head.splitlines() if ln.split()[:1] == [b"DATA"]),
                    None)
        if data is None or len(data) != 2:
            raise SceneFormatError(f"PCD header has no DATA line: {path.name}")
        kind = data[1].decode("latin-1").lower()
        if kind not in PCD_DATA:
            raise SceneFormatError(f"PCD DATA {kind!r} cannot be read (one of "
                                   f"{', '.join(PCD_DATA)}): {path.name}")
        if kind == "ascii":
            start = head.find(b"\n", head.find(b"DATA")) + 1
            f.seek(start)
            for n, row in enumerate(f, 1):
                if not _PCD_NUMBER.fullmatch(row):
                    raise SceneFormatError(f"PCD data row {n} is not numbers: {path.name}")


_INTENSITY_NAMES = ("intensity", "intensities", "scalar_intensity", "reflectance",
                    "scalar_reflectance")


def _read_open3d(path: Path) -> RawCloud:
    import open3d as o3d  # heavy import: only where needed

    if path.suffix.lower() == ".pcd":
        _check_pcd(path)
    pcd = o3d.t.io.read_point_cloud(path)
    attrs = {k.lower(): k for k in pcd.point}
    if "positions" not in attrs:
        return RawCloud(np.zeros((0, 3)), None, None)
    xyz = pcd.point.positions.numpy().astype(np.float64)
    if path.suffix.lower() == ".ply":
        _check_ply_length(path, len(xyz))
    rgb = pcd.point.colors.numpy() if "colors" in attrs else None
    name = next((attrs[n] for n in _INTENSITY_NAMES if n in attrs), None)
    inten = pcd.point[name].numpy().reshape(-1) if name is not None else None
    return RawCloud(xyz, rgb, inten)


def _ascii_layout(path: Path) -> tuple[int, str | None, int | None]:
    """(rows to skip, delimiter, declared count) of a PTS / XYZ file."""
    with open(path, encoding="latin-1") as f:
        first, second = f.readline(), f.readline()
    counted = first.strip().isdigit()
    delim = "," if "," in (second if counted else first) else None
    return int(counted), delim, (int(first) if counted else None)


def _read_ascii(path: Path) -> RawCloud:
    skip, delim, _ = _ascii_layout(path)
    try:
        with warnings.catch_warnings():  # an empty file: the caller says so
            warnings.simplefilter("ignore", UserWarning)
            a = np.loadtxt(path, dtype=np.float64, skiprows=skip, delimiter=delim, ndmin=2,
                           comments="#")
    except ValueError as e:
        raise SceneFormatError(f"cannot parse point cloud {path}: {e}") from e
    if a.size and (cols := a.shape[1]) not in (3, 4, 6, 7):
        raise SceneFormatError(f"point cloud rows must be x y z [i] [r g b], got {cols} "
                               f"columns: {path}")
    cols = a.shape[1]
    return RawCloud(a[:, :3], a[:, cols - 3:] if cols >= 6 else None,
                    a[:, 3] if cols in (4, 7) else None)


LAS_VLR_HEADER_BYTES = 54  # a variable-length record's header; its data follows


def _check_las_header(path: Path) -> None:
    """laspy trusts the header's VLR count: 0xFFFFFFFF made it loop, allocating ~35 MB/s
    (issue 33 item 2). The VLRs must fit between the header and the point data, and the point
    data start within the file (SceneFormatError otherwise)."""
    with open(path, "rb") as f:
        head = f.read(104)
    if len(head) < 104 or head[:4] != b"LASF":
        raise SceneFormatError(f"not a LAS/LAZ file (no LASF signature): {path.name}")
    header_size = int.from_bytes(head[94:96], "little")
    offset = int.from_bytes(head[96:100], "little")
    n_vlr = int.from_bytes(head[100:104], "little")
    size = path.stat().st_size
    if not header_size <= offset <= size or header_size + n_vlr * LAS_VLR_HEADER_BYTES > offset:
        raise SceneFormatError(
            f"LAS header is inconsistent ({n_vlr} variable-length records, point data at byte "
            f"{offset}, header {header_size} bytes, file {size} bytes): {path.name}")


def _las_count(path: Path) -> int | None:
    import laspy

    _check_las_header(path)
    try:
        with laspy.open(path) as r:
            return int(r.header.point_count)
    except Exception as e:  # laspy raises several unrelated types on a bad header
        raise SceneFormatError(f"cannot read LAS/LAZ header of {path}: {e}") from e


def _read_las(path: Path) -> RawCloud:
    import laspy

    _check_las_header(path)
    try:
        las = laspy.read(path)
    except Exception as e:  # LaspyException, ValueError, lazrs errors on truncated data
        raise SceneFormatError(f"cannot read LAS/LAZ point cloud {path}: {e}") from e
    xyz = np.column_stack([np.asarray(las[k], np.float64) for k in "xyz"])  # scaled
    dims = set(las.point_format.dimension_names)
    rgb = np.column_stack([np.asarray(las[k]) for k in ("red", "green", "blue")]) \
        if {"red", "green", "blue"} <= dims else None
    rgb = rgb if rgb is not None and rgb.any() else None  # colour fields left at zero: none
    return RawCloud(xyz, rgb, np.asarray(las.intensity) if "intensity" in dims else None)


_E57_COLOURS = ("colorRed", "colorGreen", "colorBlue")


def _e57_count(path: Path) -> int | None:
    import pye57
    try:
        with pye57.E57(str(path)) as e57:
            return sum(int(e57.get_header(i).point_count) for i in range(e57.scan_count))
    except Exception as e:  # libe57 raises its own exception types
        raise SceneFormatError(f"cannot read E57 file {path}: {e}") from e


def _read_e57(path: Path) -> RawCloud:
    """Every scan moved by its pose, merged; colour or intensity used when all scans have it."""
    import pye57

    try:
        with pye57.E57(str(path)) as e57:
            fields = [set(e57.get_header(i).point_fields) for i in range(e57.scan_count)]
            colour = bool(fields) and all(set(_E57_COLOURS) <= f for f in fields)
            inten = bool(fields) and all("intensity" in f for f in fields)
            scans = [e57.read_scan(i, colors=colour, intensity=inten, transform=True,
                                   ignore_missing_fields=True) for i in range(len(fields))]
    except Exception as e:  # libe57 raises its own exception types
        raise SceneFormatError(f"cannot read E57 file {path}: {e}") from e
    def cat(keys: tuple[str, ...]) -> np.ndarray:
        return np.concatenate([np.column_stack([s[k] for k in keys]) for s in scans]
                              or [np.zeros((0, len(keys)))])

    xyz = cat(("cartesianX", "cartesianY", "cartesianZ")).astype(np.float64)
    return RawCloud(xyz, cat(_E57_COLOURS) if colour else None,
                    cat(("intensity",)).reshape(-1) if inten else None)


READERS: dict[str, CloudReader] = {
    ".ply": CloudReader(_read_open3d, _header_count),
    ".pcd": CloudReader(_read_open3d, _header_count),
    ".pts": CloudReader(_read_ascii, lambda p: _ascii_layout(p)[2]),
    ".xyz": CloudReader(_read_ascii, lambda p: None),
    ".las": CloudReader(_read_las, _las_count),
    ".laz": CloudReader(_read_las, _las_count),
    ".e57": CloudReader(_read_e57, _e57_count),
}
CLOUD_SUFFIXES = tuple(READERS)


def colour_u8(c: np.ndarray) -> np.ndarray:
    """Colour (N, 3) of any numeric dtype -> uint8: 0-1 floats (non-integral, max <= 1)
    times 255, 16-bit colour (max > 255) divided by 257, 8-bit as is; rounded."""
    if c.dtype == np.uint8:
        return c
    c = c.astype(np.float64)
    top = float(c.max()) if c.size else 0.0
    if top <= 1.0 and not np.all(c == np.round(c)):
        c = c * 255.0
    elif top > 255.0:
        c = c / 257.0
    return np.clip(c + 0.5, 0, 255).astype(np.uint8)


def grey_from_intensity(intensity: np.ndarray) -> np.ndarray | None:
    """Intensity (N,) -> grey (N,) uint8: GREY_PERCENTILES mapped to 0 and 255, clipped;
    None when the intensity is constant (no information)."""
    i = intensity.astype(np.float64)
    lo, hi = np.percentile(i, GREY_PERCENTILES)
    lo, hi = (lo, hi) if hi > lo else (float(i.min()), float(i.max()))
    if not hi > lo:
        return None
    return np.clip((i - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)


def _rgb(raw: RawCloud, path: Path) -> np.ndarray:
    if raw.rgb is not None:
        return colour_u8(raw.rgb)
    grey = grey_from_intensity(raw.intensity) if raw.intensity is not None else None
    if grey is None:
        what = "its intensity is constant" if raw.intensity is not None else "no intensity"
        raise SceneFormatError(f"point cloud has no colours (red, green, blue) and {what} "
                               f"(or reflectance) to use as grey: {path}")
    return np.repeat(grey[:, None], 3, axis=1)


def auto_origin(points: np.ndarray) -> np.ndarray:
    """Origin (3,) m for points (N, 3) m: per axis whose |coordinate| exceeds LARGE_COORD_M,
    the centre of the points' range rounded to a multiple of ORIGIN_GRID_M; else 0."""
    origin = np.zeros(3)
    if len(points) == 0:
        return origin
    lo, hi = points.min(axis=0), points.max(axis=0)
    big = np.maximum(np.abs(lo), np.abs(hi)) > LARGE_COORD_M
    centre = np.round((lo + hi) / 2.0 / ORIGIN_GRID_M) * ORIGIN_GRID_M
    origin[big] = centre[big]
    return origin


def voxel_thin(xyz: np.ndarray, rgb: np.ndarray, voxel_size: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel of ``voxel_size`` m (open3d voxel_down_sample): the mean
    position (N', 3) float64 and the mean colour (N', 3) uint8 of its points."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    down = pcd.voxel_down_sample(float(voxel_size))
    return (np.asarray(down.points, dtype=np.float64),
            np.clip(np.asarray(down.colors) * 255.0 + 0.5, 0, 255).astype(np.uint8))


def _check_size(path: Path, n: int | None, voxel_size: float | None, max_points: int) -> None:
    """Before reading ``n`` points: refuse more than ``max_points`` with no thinning asked
    for, and a load over the available memory."""
    if n is not None and voxel_size is None and n > max_points:
        raise SceneFormatError(
            f"point cloud has {n:,} points, over the limit of {max_points:,}: thin it on load "
            f"with --voxel-size (metres; config cloud.voxel_size), or raise the limit "
            f"(--max-points, cloud.max_points): {path}")
    try:  # kB
        avail: int | None = int(Path("/proc/meminfo").read_text()
                                .split("MemAvailable:")[1].split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        avail = None
    if n is not None and avail is not None and n * BYTES_PER_POINT > avail:
        raise SceneFormatError(
            f"point cloud has {n:,} points: loading needs about "
            f"{n * BYTES_PER_POINT / 1e9:.1f} GB, {avail / 1e9:.1f} GB are available; "
            f"thin or tile the file before use: {path}")


def read_cloud(path: Path, *, origin: np.ndarray | None = None,
               voxel_size: float | None = None, max_points: int = MAX_POINTS) -> PointCloud:
    """Read a point cloud by its suffix (READERS). ``origin`` (3,) m is subtracted from the
    file's coordinates (float64) first; None: ``auto_origin`` of the points. ``voxel_size``
    (m) thins the cloud on load (``voxel_thin``, after the shift). More than ``max_points``
    points (after thinning), no colour nor intensity, no points or non-finite coordinates
    raise SceneFormatError."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise SceneFormatError(f"unsupported point cloud format {path.suffix!r} "
                               f"(supported: {', '.join(CLOUD_SUFFIXES)}): {path}")
    if not path.is_file():
        raise SceneFormatError(f"point cloud not found: {path}")
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise SceneFormatError(f"voxel size must be a positive number of metres: {voxel_size}")
    _check_size(path, reader.count(path), voxel_size, max_points)
    raw = reader.read(path)
    if len(raw.xyz) == 0:
        raise SceneFormatError(f"point cloud is empty or unreadable: {path}")
    if bad := int(np.count_nonzero(~np.isfinite(raw.xyz).all(axis=1))):
        raise SceneFormatError(f"point cloud has {bad:,} of {len(raw.xyz):,} points with "
                               f"non-finite (NaN / inf) coordinates: {path}")
    rgb = _rgb(raw, path)
    off = auto_origin(raw.xyz) if origin is None else np.asarray(origin, np.float64)
    if off.shape != (3,):
        raise SceneFormatError(f"cloud origin must be (3,) metres, got shape {off.shape}")
    xyz = raw.xyz - off if np.any(off) else raw.xyz
    if voxel_size is not None:
        xyz, rgb = voxel_thin(xyz, rgb, voxel_size)
    if len(xyz) > max_points:
        hint = ("a larger --voxel-size" if voxel_size is not None else "--voxel-size"
                ) + " (metres; config cloud.voxel_size)"
        raise SceneFormatError(f"point cloud has {len(xyz):,} points, over the limit of "
                               f"{max_points:,}: thin it on load with {hint}: {path}")
    return PointCloud(np.ascontiguousarray(xyz), np.ascontiguousarray(rgb), off.copy())
