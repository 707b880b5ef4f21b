"""RGB-D fusion shared by the dataset importers (7-Scenes, TUM RGB-D).

A frame is a colour image (H, W, 3) uint8 BGR and a depth image (h, w) float32 metres
(0 = no reading) taken by a depth camera with pinhole intrinsics ``depth_cam`` (px) and pose
``cam_from_world`` (metres). ``frame_points`` back-projects the depth pixels that are not near
a depth discontinuity, samples their colour at the registered colour pixel (a
``ColorRegistration``: colour pinhole plus baseline in the depth camera's axes; for
pre-registered RGB-D such as TUM's, the depth camera's own intrinsics and no baseline, so a
depth pixel takes the colour of the same pixel) and places them in the world;
``VoxelAccumulator`` averages them per voxel; ``fuse`` runs both over a list of frames, decoding
the next frames in a background thread.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import TypeVar

import cv2
import numpy as np

from core.datasets.registration import ColorRegistration
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose
from core.io.scenes import PointCloud

Z_MIN, Z_MAX = 0.3, 4.0  # metres kept from the depth maps
EDGE_MARGIN = 2  # px: drop depth pixels this close to a discontinuity (flying pixels)
JUMP_REL = 0.04  # a neighbour differing by more than this fraction of z is a discontinuity
_KEY_BITS, _KEY_OFF = 21, 1 << 20

Progress = Callable[[str, float], None]
K = TypeVar("K")
#: frame key -> (colour (H, W, 3) uint8 BGR, depth (h, w) float32 metres, 0 = invalid)
FrameReader = Callable[[K], tuple[np.ndarray, np.ndarray]]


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


def depth_metres(raw: np.ndarray, units_per_metre: float, z_min: float = Z_MIN,
                 z_max: float = Z_MAX) -> np.ndarray:
    """uint16 depth image (h, w) in 1/``units_per_metre`` m -> float32 metres (h, w).

    0 and 65535 (no reading) and depths outside [z_min, z_max] m become 0 (invalid).
    """
    z = raw.astype(np.float32) * np.float32(1.0 / units_per_metre)
    z[(raw == 0) | (raw == 65535) | (z < z_min) | (z > z_max)] = 0.0
    return z


def valid_mask(z: np.ndarray) -> np.ndarray:
    """Pixels with depth and no discontinuity within EDGE_MARGIN px (drops flying pixels)."""
    k = np.ones((2 * EDGE_MARGIN + 1,) * 2, np.uint8)
    zmax = cv2.dilate(z, k)
    zmin = cv2.erode(z, k)  # invalid neighbours (0) make zmin 0 -> dropped as well
    return (z > 0) & (zmax - z <= JUMP_REL * z) & (z - zmin <= JUMP_REL * z)


@lru_cache(maxsize=8)
def depth_rays(depth_cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Normalised rays ((u - cx) / fx, (v - cy) / fy) of every depth pixel, two (h, w) float32
    arrays (cached per camera; do not modify)."""
    v, u = np.mgrid[0:depth_cam.height, 0:depth_cam.width].astype(np.float32)
    return (u - depth_cam.cx) / depth_cam.fx, (v - depth_cam.cy) / depth_cam.fy


def frame_points(color: np.ndarray, z: np.ndarray, pose: Pose, reg: ColorRegistration,
                 depth_cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one frame: world xyz (N, 3) float64 metres, rgb (N, 3) float32 0-255.

    ``color`` (H, W, 3) BGR, ``z`` (h, w) metres (0 = invalid) from ``depth_cam``, ``pose``
    the depth camera's cam_from_world. Colour is sampled bilinearly at the registered pixel
    (``reg.map_rays``: the depth point in the colour camera, projected); depth pixels
    landing outside the colour image are dropped.
    """
    if z.shape != (depth_cam.height, depth_cam.width):
        raise InvalidInputError(f"depth image {z.shape} does not match the depth camera "
                                f"({depth_cam.height}, {depth_cam.width})")
    un, vn = depth_rays(depth_cam)
    h, w = color.shape[:2]
    zz = np.where(z > 0, z, np.float32(1.0))
    uc, vc = reg.map_rays(un, vn, zz)
    uc, vc = uc.astype(np.float32), vc.astype(np.float32)
    with np.errstate(invalid="ignore"):  # NaN: behind the colour camera
        m = valid_mask(z) & (uc >= 0) & (uc <= w - 1) & (vc >= 0) & (vc <= h - 1)
    rgb = cv2.remap(color, uc, vc, cv2.INTER_LINEAR)[m][:, ::-1].astype(np.float32)
    zm = z[m].astype(np.float64)
    xc, yc = un[m] * zm, vn[m] * zm
    R, c = pose.R, pose.center  # X_w = R^T (X_c - t) = R^T X_c + c (no BLAS for 3x3)
    xyz = np.empty((len(zm), 3))
    for j in range(3):
        xyz[:, j] = R[0, j] * xc + R[1, j] * yc + R[2, j] * zm + c[j]
    return xyz, rgb


def check_voxel_size(voxel_size: float) -> float:
    """``voxel_size`` as a float, or InvalidInputError unless a positive number (metres)."""
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise InvalidInputError(f"voxel_size must be a positive number of metres, "
                                f"got {voxel_size}")
    return float(voxel_size)


class VoxelAccumulator:
    """Running per-voxel sums of xyz (metres) and rgb, with the number of frames per voxel.

    Each ``add`` reduces one frame to its voxels; frames are buffered and merged into
    the totals when the buffer outgrows them (amortised, memory ~ 70 B per voxel).
    """

    def __init__(self, voxel_size: float) -> None:
        self.voxel_size = check_voxel_size(voxel_size)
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


def prefetch(read: FrameReader[K], keys: Sequence[K]
             ) -> Iterator[tuple[K, np.ndarray, np.ndarray]]:
    """(key, colour, depth) of each key in order, decoded in a background thread (cv2
    releases the GIL) up to four frames ahead while the caller works."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending = deque(pool.submit(read, k) for k in keys[:4])
        for i, key in enumerate(keys):
            if i + 4 < len(keys):
                pending.append(pool.submit(read, keys[i + 4]))
            color, z = pending.popleft().result()
            yield key, color, z


def fuse(keys: Sequence[K], read: FrameReader[K], pose_of: Callable[[K], Pose],
         reg: ColorRegistration, depth_cam: Camera, voxel_size: float, min_views: int = 2,
         progress: Progress | None = None) -> PointCloud:
    """Fuse the frames ``keys`` into one coloured cloud (voxel means, see VoxelAccumulator).

    ``read(key)`` gives the frame, ``pose_of(key)`` its depth camera's cam_from_world.
    Voxels seen in fewer than ``min_views`` frames (capped at the number of frames) are
    dropped. ``progress("fusion", fraction)`` after each frame. Raises SceneFormatError if no
    voxel is left.
    """
    acc = VoxelAccumulator(voxel_size)
    for k, (key, color, z) in enumerate(prefetch(read, keys)):
        acc.add(*frame_points(color, z, pose_of(key), reg, depth_cam))
        if progress:
            progress("fusion", (k + 1) / len(keys))
    cloud = acc.cloud(max(1, min(min_views, len(keys))))
    if len(cloud) == 0:
        raise SceneFormatError("no valid depth in the train frames: the cloud is empty")
    return cloud
