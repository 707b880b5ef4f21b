"""Import 7-Scenes style RGB-D frames into a scene directory (see SCENE_FORMAT.md).

Input: ``frame-XXXXXX.color.jpg`` (640x480), ``frame-XXXXXX.depth.png`` (uint16 mm; 0 and
65535 = no reading) and ``frame-XXXXXX.pose.txt`` (4x4 world_from_cam of the *depth* camera,
metres). Depth intrinsics: fx = fy = 585, cx = 320, cy = 240 px.

Colour and depth are not registered: the colour camera model, its fit
(``measure_color_registration``) and the measured figures are documented in
``core.io.importers.registration``.

Default (``color_baseline=True``): the scene's colour camera pose is the depth pose shifted by
(tx, ty, 0) with the measured intrinsics. Measured on the development split (fast preset,
same code otherwise): the parallax-free fit (f = 530.8, cx = 311.5, cy = 238.6, depth pose)
gives median 4.9 cm / 1.53 deg, with a -2.7 cm forward bias that its 1 % larger focal length
explains; the baseline model gives 4.0 cm / 1.24 deg. ``color_baseline=False`` writes the depth
pose with the parallax-free model.

The train frames' depth is fused into one coloured cloud averaged per voxel; query frames
only contribute their image and pose. Rotations are projected to SO(3) (the ground truth
carries a ~1e-4 scale error) keeping the camera centre.
"""

from __future__ import annotations

import re
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Pose, project_to_so3
from core.io.importers.registration import (
    DEFAULT_REGISTRATION,
    DEFAULT_REGISTRATION_NO_BASELINE,
    DEPTH_CX,
    DEPTH_CY,
    DEPTH_F,
    HEIGHT,
    WIDTH,
    ColorRegistration,
    measure_color_registration,
)
from core.io.scenes import PointCloud, image_record, write_scene

Z_MIN, Z_MAX = 0.3, 4.0  # metres kept from the depth maps
EDGE_MARGIN = 2  # px: drop depth pixels this close to a discontinuity (flying pixels)
JUMP_REL = 0.04  # a neighbour differing by more than this fraction of z is a discontinuity
_FRAME_RE = re.compile(r"frame-(\d{6})\.color\.jpg")  # .fullmatch: `$` allows a final \n
_KEY_BITS, _KEY_OFF = 21, 1 << 20

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class ImportReport:
    """``color_intrinsics`` (fx, fy, cx, cy) px; ``color_offset`` (tx, ty, tz) m = colour
    minus depth camera translation t; ``seconds`` wall time."""

    n_train: int
    n_query: int
    n_points: int
    color_intrinsics: tuple[float, float, float, float]
    seconds: float
    color_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    registration_measured: bool = False


def parse_slice(text: str) -> slice:
    """Parse ``"A:B:STEP"`` (python slice syntax over frame numbers; ``"A"`` = one frame).

    Start/stop must be non-negative integers and step positive; stop may be omitted
    (= to the last frame). Raises InvalidInputError on anything else.
    """
    parts = [p.strip() for p in str(text).split(":")]
    if len(parts) > 3 or parts == [""]:
        raise InvalidInputError(f"frame slice {text!r}: expected 'A:B' or 'A:B:STEP'")
    try:
        vals = [int(p) if p else None for p in parts]
    except ValueError as e:
        raise InvalidInputError(f"frame slice {text!r}: fields must be integers") from e
    if len(vals) == 1 and vals[0] is not None:
        vals = [vals[0], vals[0] + 1]
    start, stop, step = ([*vals, None])[:3]
    if any(x is not None and x < 0 for x in (start, stop)):
        raise InvalidInputError(f"frame slice {text!r}: frame numbers must be >= 0")
    if step is not None and step <= 0:
        raise InvalidInputError(f"frame slice {text!r}: step must be positive")
    if start is not None and stop is not None and stop <= start:
        raise InvalidInputError(f"frame slice {text!r} selects no frames (stop <= start)")
    return slice(start, stop, step)


def list_frames(src: Path) -> list[int]:
    """Sorted frame numbers that have a colour image in ``src``."""
    if not src.is_dir():
        raise SceneFormatError(f"7-Scenes source directory not found: {src}")
    frames = sorted(int(m.group(1)) for p in src.iterdir() if (m := _FRAME_RE.fullmatch(p.name)))
    if not frames:
        raise SceneFormatError(f"no frame-XXXXXX.color.jpg frames in {src}")
    return frames


def _select(src: Path, frames: list[int], sl: slice, what: str, need_depth: bool) -> list[int]:
    start = 0 if sl.start is None else sl.start
    stop = frames[-1] + 1 if sl.stop is None else sl.stop
    wanted = list(range(start, stop, sl.step or 1))
    if not wanted:
        raise InvalidInputError(f"{what} slice {sl} selects no frames")
    have = set(frames)
    suffixes = (".pose.txt", ".depth.png") if need_depth else (".pose.txt",)
    missing = [n for n in wanted if n not in have
               or not all((src / f"frame-{n:06d}{s}").is_file() for s in suffixes)]
    if missing:
        raise SceneFormatError(
            f"{len(missing)} {what} frames are missing in {src} (colour, pose"
            f"{', depth' if need_depth else ''}), e.g. frame {missing[0]}; "
            f"available: {frames[0]}-{frames[-1]}")
    return wanted


def read_pose(src: Path, n: int) -> Pose:
    """Orthonormalised cam_from_world (depth camera) of frame ``n``."""
    path = src / f"frame-{n:06d}.pose.txt"
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise SceneFormatError(f"cannot read pose {path}: {e}") from e
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SceneFormatError(f"pose {path} must be a finite 4x4 matrix, got {T.shape}")
    # project R to SO(3) first, then keep the camera centre T[:3, 3] exactly (going through
    # Pose.from_world_from_cam(T).orthonormalized() would move it by the ~1e-4 scale error)
    R = project_to_so3(T[:3, :3]).T
    return Pose(R, -R @ T[:3, 3])


def read_frame(src: Path, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(colour (480, 640, 3) uint8 BGR, depth (480, 640) float32 metres, 0 = invalid)."""
    color = cv2.imread(str(src / f"frame-{n:06d}.color.jpg"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(src / f"frame-{n:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
    if (color is None or raw is None or color.shape[:2] != (HEIGHT, WIDTH)
            or raw.shape != (HEIGHT, WIDTH) or raw.dtype != np.uint16):
        raise SceneFormatError(f"frame {n} in {src}: colour or depth unreadable or not "
                               "640x480 (colour JPEG, uint16 depth PNG)")
    z = raw.astype(np.float32) * np.float32(1e-3)
    z[(raw == 0) | (raw == 65535) | (z < Z_MIN) | (z > Z_MAX)] = 0.0
    return color, z


def _valid_mask(z: np.ndarray) -> np.ndarray:
    """Pixels with depth and no discontinuity within EDGE_MARGIN px (drops flying pixels)."""
    k = np.ones((2 * EDGE_MARGIN + 1,) * 2, np.uint8)
    zmax = cv2.dilate(z, k)
    zmin = cv2.erode(z, k)  # invalid neighbours (0) make zmin 0 -> dropped as well
    return (z > 0) & (zmax - z <= JUMP_REL * z) & (z - zmin <= JUMP_REL * z)


_V, _U = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
_UN, _VN = (_U - DEPTH_CX) / DEPTH_F, (_V - DEPTH_CY) / DEPTH_F  # normalised depth rays


def frame_points(color: np.ndarray, z: np.ndarray, pose: Pose, reg: ColorRegistration
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one frame: world xyz (N, 3) float64 metres, rgb (N, 3) float32 0-255.

    ``color`` (480, 640, 3) BGR, ``z`` (480, 640) metres (0 = invalid), ``pose`` the
    depth camera's cam_from_world. Colour is sampled bilinearly at the registered pixel.
    """
    zz = np.where(z > 0, z, np.float32(1.0))
    uc = (reg.fx * (_UN + np.float32(reg.tx) / zz) + reg.cx).astype(np.float32)
    vc = (reg.fy * (_VN + np.float32(reg.ty) / zz) + reg.cy).astype(np.float32)
    m = _valid_mask(z) & (uc >= 0) & (uc <= WIDTH - 1) & (vc >= 0) & (vc <= HEIGHT - 1)
    rgb = cv2.remap(color, uc, vc, cv2.INTER_LINEAR)[m][:, ::-1].astype(np.float32)
    zm = z[m].astype(np.float64)
    xc, yc = _UN[m] * zm, _VN[m] * zm
    R, c = pose.R, pose.center  # X_w = R^T (X_c - t) = R^T X_c + c (no BLAS for 3x3)
    xyz = np.empty((len(zm), 3))
    for j in range(3):
        xyz[:, j] = R[0, j] * xc + R[1, j] * yc + R[2, j] * zm + c[j]
    return xyz, rgb


class VoxelAccumulator:
    """Running per-voxel sums of xyz (metres) and rgb, with the number of frames per voxel.

    Each ``add`` reduces one frame to its voxels; frames are buffered and merged into
    the totals when the buffer outgrows them (amortised, memory ~ 70 B per voxel).
    """

    def __init__(self, voxel_size: float) -> None:
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise InvalidInputError(f"voxel_size must be a positive number of metres, "
                                    f"got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self._keys = np.empty(0, np.int64)
        self._sums = np.empty((0, 7), np.float64)  # x y z r g b n_points
        self._views = np.empty(0, np.int32)
        self._buf: list[tuple[np.ndarray, np.ndarray]] = []
        self._buf_len = 0

    def add(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """Add one frame's points: xyz (N, 3) metres, rgb (N, 3) 0-255."""
        if len(xyz) == 0:
            return
        idx = np.floor(xyz / self.voxel_size).astype(np.int64)
        if np.abs(idx).max() >= _KEY_OFF:
            raise InvalidInputError("points too far from the origin for this voxel size")
        idx += _KEY_OFF
        keys = (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]
        uk, inv = np.unique(keys, return_inverse=True)
        sums = np.empty((len(uk), 7))
        for c, col in enumerate((*xyz.T, *rgb.T)):
            sums[:, c] = np.bincount(inv, weights=col, minlength=len(uk))
        sums[:, 6] = np.bincount(inv, minlength=len(uk))
        self._buf.append((uk, sums))
        self._buf_len += len(uk)
        if self._buf_len > max(len(self._keys), 2_000_000):
            self._merge()

    def _merge(self) -> None:
        if not self._buf:
            return
        keys = np.concatenate([self._keys, *(k for k, _ in self._buf)])
        sums = np.concatenate([self._sums, *(s for _, s in self._buf)])
        views = np.concatenate([self._views, *(np.ones(len(k), np.int32) for k, _ in self._buf)])
        self._buf, self._buf_len = [], 0
        uk, inv = np.unique(keys, return_inverse=True)
        self._sums = np.stack([np.bincount(inv, weights=c, minlength=len(uk)) for c in sums.T], 1)
        self._views = np.bincount(inv, weights=views, minlength=len(uk)).astype(np.int32)
        self._keys = uk

    def cloud(self, min_views: int = 1) -> PointCloud:
        """Voxel means (xyz float64 m, rgb uint8) of voxels seen in >= min_views frames."""
        self._merge()
        keep = self._views >= min_views
        s = self._sums[keep]
        mean = s[:, :6] / s[:, 6:7]
        return PointCloud(mean[:, :3].copy(),
                          np.clip(np.rint(mean[:, 3:]), 0, 255).astype(np.uint8))


def _prefetch(src: Path, frames: list[int]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Decode frames in a background thread (cv2 releases the GIL) while the caller fuses."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending = deque(pool.submit(read_frame, src, n) for n in frames[:4])
        for i, n in enumerate(frames):
            if i + 4 < len(frames):
                pending.append(pool.submit(read_frame, src, frames[i + 4]))
            color, z = pending.popleft().result()
            yield n, color, z


def import_7scenes(src: Path, dst: Path, train: slice, query: slice, voxel_size: float = 0.01,
                   fuse_every: int = 1, measure_registration: bool = True,
                   progress: Progress | None = None, min_views: int = 2,
                   color_baseline: bool = True) -> ImportReport:
    """Import frames of ``src`` into scene directory ``dst``; returns an ImportReport.

    ``train`` / ``query``: slices over frame numbers (see ``parse_slice``); they must not
    share frames (neighbouring frames are near-duplicates: keep a gap). Every
    ``fuse_every``-th train frame is fused at ``voxel_size`` metres; voxels seen in fewer
    than ``min_views`` fused frames are dropped (capped at the number of fused frames).
    The colour registration is measured on up to 16 train frames, or taken from
    DEFAULT_REGISTRATION (or the no-baseline variant) when ``measure_registration`` is off.
    ``progress(stage, fraction)`` is called with stages registration, fusion, writing.
    """
    t0 = time.perf_counter()
    src, dst = Path(src), Path(dst)
    report = progress or (lambda stage, frac: None)
    if fuse_every < 1 or min_views < 1:
        raise InvalidInputError("fuse_every and min_views must be >= 1")
    frames = list_frames(src)
    train_ids = _select(src, frames, train, "train", need_depth=True)
    query_ids = _select(src, frames, query, "query", need_depth=False)
    both = sorted(set(train_ids) & set(query_ids))
    if both:
        raise InvalidInputError(f"{len(both)} frames are both train and query, e.g. {both[0]}")
    if src.resolve() == dst.resolve():
        raise InvalidInputError("destination must differ from the source directory")
    acc = VoxelAccumulator(voxel_size)

    reg = DEFAULT_REGISTRATION if color_baseline else DEFAULT_REGISTRATION_NO_BASELINE
    measured = False
    if measure_registration:
        report("registration", 0.0)
        pick = np.linspace(0, len(train_ids) - 1, min(16, len(train_ids))).round().astype(int)
        try:
            reg, _ = measure_color_registration((read_frame(src, train_ids[i]) for i in pick),
                                                baseline=color_baseline)
            measured = True
        except InvalidInputError:
            pass  # featureless frames: keep the default registration
        report("registration", 1.0)

    fuse_ids = train_ids[::fuse_every]
    for k, (n, color, z) in enumerate(_prefetch(src, fuse_ids)):
        acc.add(*frame_points(color, z, read_pose(src, n), reg))
        report("fusion", (k + 1) / len(fuse_ids))
    cloud = acc.cloud(min(min_views, len(fuse_ids)))
    if len(cloud) == 0:
        raise SceneFormatError("no valid depth in the train frames: the cloud is empty")

    report("writing", 0.0)
    (dst / "images").mkdir(parents=True, exist_ok=True)
    cam = reg.camera()
    records: list[dict[str, object]] = []
    ids = [(n, "train") for n in train_ids] + [(n, "query") for n in query_ids]
    for k, (n, split) in enumerate(ids):
        name = f"images/frame-{n:06d}.color.jpg"
        shutil.copyfile(src / f"frame-{n:06d}.color.jpg", dst / name)
        rec = image_record(name, split, cam, reg.color_pose(read_pose(src, n)))
        rec["frame"] = n
        records.append(rec)
        if k % 50 == 0:
            report("writing", 0.9 * k / len(ids))
    write_scene(dst, cloud, records)
    report("writing", 1.0)
    return ImportReport(len(train_ids), len(query_ids), len(cloud),
                        (reg.fx, reg.fy, reg.cx, reg.cy), time.perf_counter() - t0,
                        (float(reg.tx), float(reg.ty), 0.0), measured)

