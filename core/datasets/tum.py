"""Import a TUM RGB-D sequence (Sturm et al., IROS 2012) into a scene directory.

Input, one extracted ``rgbd_dataset_freiburgN_NAME`` folder:

- ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` lines (``#`` comments), the files 640x480
  8-bit colour PNGs and 16-bit depth PNGs, 5000 units per metre, 0 = no reading.
- ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` (motion capture, ~100 Hz): the colour
  camera's optical centre and orientation in the world, i.e. ``world_from_cam``. Converted to
  scanloc's ``cam_from_world`` (x_cam = R x_world + t): ``R = R(q)^T``, ``t = -R (tx, ty, tz)``.

Association (``associate``, as TUM's associate.py): each rgb frame is paired with a depth
frame whose timestamp differs by less than ``max_dt`` (0.02 s), closest pairs first, each
depth frame used once. Its pose is the ground truth *interpolated* at the rgb timestamp
(linear in position, slerp in rotation) between the two samples around it when both lie
within ``max_dt``; otherwise the nearest sample if within ``max_dt`` (sequence ends);
otherwise the frame has no pose and is left out. The frames with depth and pose, in time
order, form the *associated list* that ``--train`` / ``--query`` select from: ``A:B:STEP`` by
index in that list, or ``As:Bs:STEP`` by time, seconds since its first frame (STEP in frames).

Intrinsics (``CAMERAS``, from TUM's file-format page): the colour camera of freiburg 1, 2 or 3
(chosen from the folder name, or ``camera``), or ``ros``, the ROS default that TUM's own
point-cloud tools use for every sequence. TUM's depth images are registered to the colour
images by the OpenNI driver (1:1 pixel correspondence, in all sequences): the importer
assumes so, back-projects depth with the colour intrinsics and takes each point's colour from
the same pixel (no baseline, no registration fit; no depth correction factor). fr1 and fr2
colour images are distorted (TUM's d0-d4 = OpenCV k1 k2 p1 p2 k3): both the colour and the
depth image are undistorted with the same map (depth nearest-neighbour) to a pinhole camera
whose intrinsics keep only valid pixels (``cv2.getOptimalNewCameraMatrix``, alpha 0); those
intrinsics are written and reported. fr3 and ros images are used as they are.
"""

from __future__ import annotations

import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from core.datasets.registration import ColorRegistration
from core.datasets.rgbd import Progress, check_voxel_size, depth_metres, fuse, parse_slice
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose
from core.io.scenes import image_record, write_scene

DEPTH_PER_METRE = 5000.0
MAX_DT = 0.02  # seconds: association tolerance (TUM's associate.py default)
WIDTH, HEIGHT = 640, 480
_FOLDER_RE = re.compile(r"rgbd_dataset_freiburg([123])_.*")
_NUMBER_RE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


@dataclass(frozen=True)
class TumCamera:
    """Pinhole intrinsics (px) of the raw colour images and OpenCV distortion k1 k2 p1 p2 k3."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


CAMERAS = {
    "fr1": TumCamera("fr1", 517.3, 516.5, 318.6, 255.3,
                     (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": TumCamera("fr2", 520.9, 521.0, 325.1, 249.7,
                     (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": TumCamera("fr3", 535.4, 539.2, 320.1, 247.6),
    "ros": TumCamera("ros", 525.0, 525.0, 319.5, 239.5),
}


@dataclass(frozen=True)
class TumFrame:
    """One associated frame: its ``index`` in the associated list, rgb timestamp ``t`` (s) and
    file, the matched depth timestamp and file (relative to the sequence folder) and the
    colour camera's ``pose`` (cam_from_world, metres) at ``t``."""

    index: int
    t: float
    rgb: str
    t_depth: float
    depth: str
    pose: Pose


@dataclass(frozen=True)
class TumImportReport:
    """``color_intrinsics`` (fx, fy, cx, cy) px of the written images; ``n_rgb`` rgb frames
    listed, ``n_associated`` of them with depth and pose, ``n_without_depth`` /
    ``n_without_pose`` left out; ``max_depth_dt_s`` the largest rgb-depth time difference
    among the imported frames; ``seconds`` wall time."""

    n_train: int
    n_query: int
    n_points: int
    color_intrinsics: tuple[float, float, float, float]
    seconds: float
    camera: str
    undistorted: bool
    n_rgb: int
    n_associated: int
    n_without_depth: int
    n_without_pose: int
    max_depth_dt_s: float


def camera_for(src: Path, name: str | None = None) -> TumCamera:
    """The camera ``name`` (fr1, fr2, fr3, ros), else the one the folder name tells
    (``rgbd_dataset_freiburgN_...``); InvalidInputError if neither."""
    if name is None:
        m = _FOLDER_RE.fullmatch(Path(src).resolve().name)
        if not m:
            raise InvalidInputError(
                f"cannot tell the camera from the folder name {Path(src).resolve().name!r} "
                "(TUM's are rgbd_dataset_freiburgN_...): give --camera fr1, fr2, fr3 or ros")
        name = f"fr{m.group(1)}"
    if name not in CAMERAS:
        raise InvalidInputError(f"unknown TUM camera {name!r}: one of {', '.join(CAMERAS)}")
    return CAMERAS[name]


def _rows(path: Path, n_min: int) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the data lines of a TUM text file (``#`` comments skipped)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"cannot read {path}: {e}") from e
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < n_min:
            raise SceneFormatError(f"{path} line {i}: expected {n_min} fields, got {line!r}")
        rows.append((i, fields))
    if not rows:
        raise SceneFormatError(f"{path} lists nothing")
    return rows


def _float(path: Path, i: int, text: str) -> float:
    v = float(text) if _NUMBER_RE.fullmatch(text) else float("nan")
    if not np.isfinite(v):
        raise SceneFormatError(f"{path} line {i}: {text!r} is not a finite number")
    return v


def read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """rgb.txt / depth.txt -> (timestamps (N,) s ascending, files relative to the folder)."""
    rows = _rows(path, 2)
    items = sorted((_float(path, i, f[0]), f[1]) for i, f in rows)
    for t, name in items:
        p = PurePosixPath(name)
        if p.is_absolute() or ".." in p.parts:
            raise SceneFormatError(f"{path}: file {name!r} (at {t}) is not inside the folder")
    return np.array([t for t, _ in items]), [name for _, name in items]


def pose_from_tum(txyz: np.ndarray, qxyzw: np.ndarray) -> Pose:
    """cam_from_world from a TUM pose: camera centre (3,) m and orientation quaternion
    (4,) (qx, qy, qz, qw) of world_from_cam."""
    R = Rotation.from_quat(qxyzw).as_matrix().T
    return Pose(R, -R @ np.asarray(txyz, float))


@dataclass(frozen=True)
class Trajectory:
    """Ground truth: times ``t`` (N,) s ascending, camera centres ``xyz`` (N, 3) m and
    world_from_cam rotations ``rot`` (scipy Rotation of N)."""

    t: np.ndarray
    xyz: np.ndarray
    rot: Rotation

    def poses_at(self, ts: np.ndarray, max_dt: float = MAX_DT) -> list[Pose | None]:
        """cam_from_world at each time of ``ts`` (M,) s: interpolated between the samples
        around it when both are within ``max_dt``, else the nearest within ``max_dt``, else
        None."""
        tg, n = self.t, len(self.t)
        i1 = np.clip(np.searchsorted(tg, ts), 0, n - 1)
        i0 = np.clip(i1 - 1, 0, n - 1)
        d0, d1 = ts - tg[i0], tg[i1] - ts
        inter = (i0 != i1) & (d0 >= 0) & (d1 >= 0) & (d0 < max_dt) & (d1 < max_dt)
        near = np.where(np.abs(d0) <= np.abs(d1), i0, i1)
        ok = inter | (np.abs(ts - tg[near]) < max_dt)
        a = np.where(inter, d0 / np.maximum(tg[i1] - tg[i0], 1e-12), 0.0)
        j0, j1 = np.where(inter, i0, near), np.where(inter, i1, near)
        xyz = (1 - a)[:, None] * self.xyz[j0] + a[:, None] * self.xyz[j1]
        r0 = self.rot[j0]
        rot = r0 * Rotation.from_rotvec((r0.inv() * self.rot[j1]).as_rotvec() * a[:, None])
        R_wc = rot.as_matrix()
        return [Pose(R_wc[k].T, -R_wc[k].T @ xyz[k]) if ok[k] else None for k in range(len(ts))]


def read_groundtruth(path: Path) -> Trajectory:
    """groundtruth.txt -> Trajectory (duplicate timestamps: the first sample kept)."""
    rows = _rows(path, 8)
    data = np.array([[_float(path, i, x) for x in f[:8]] for i, f in rows])
    q = data[:, 4:8]
    bad = np.linalg.norm(q, axis=1) < 1e-6
    if bad.any():
        raise SceneFormatError(f"{path} line {rows[int(np.argmax(bad))][0]}: zero quaternion")
    data = data[np.argsort(data[:, 0], kind="stable")]
    data = data[np.r_[True, np.diff(data[:, 0]) > 0]]
    return Trajectory(data[:, 0], data[:, 1:4], Rotation.from_quat(data[:, 4:8]))


def associate(a: np.ndarray, b: np.ndarray, max_dt: float = MAX_DT) -> list[tuple[int, int]]:
    """One-to-one pairs (i, j), |a_i - b_j| < max_dt, chosen closest first (TUM's
    associate.py); ``a`` (N,) and ``b`` (M,) ascending seconds; sorted by i."""
    cand = []
    for i, t in enumerate(a):
        lo, hi = np.searchsorted(b, [t - max_dt, t + max_dt])
        cand += [(abs(t - b[j]), i, j) for j in range(lo, hi) if abs(t - b[j]) < max_dt]
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _, i, j in sorted(cand):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def associate_frames(src: Path, max_dt: float = MAX_DT
                     ) -> tuple[list[TumFrame], dict[str, int]]:
    """The associated list of the sequence in ``src`` and counts (n_rgb, n_without_depth,
    n_without_pose)."""
    if not src.is_dir():
        raise SceneFormatError(f"TUM sequence folder not found: {src}")
    if not (src / "groundtruth.txt").is_file():
        raise SceneFormatError(f"{src / 'groundtruth.txt'} not found (TUM's validation and "
                               "calibration sequences ship without ground truth)")
    t_rgb, rgb = read_list(src / "rgb.txt")
    t_depth, depth = read_list(src / "depth.txt")
    traj = read_groundtruth(src / "groundtruth.txt")
    pairs = associate(t_rgb, t_depth, max_dt)
    poses = traj.poses_at(t_rgb[[i for i, _ in pairs]], max_dt) if pairs else []
    frames: list[TumFrame] = []
    for (i, j), pose in zip(pairs, poses, strict=True):
        if pose is not None:
            frames.append(TumFrame(len(frames), float(t_rgb[i]), rgb[i], float(t_depth[j]),
                                   depth[j], pose))
    counts = {"n_rgb": len(rgb), "n_without_depth": len(rgb) - len(pairs),
              "n_without_pose": len(pairs) - len(frames)}
    if not frames:
        raise SceneFormatError(f"no rgb frame in {src} has a depth frame and a ground-truth "
                               f"pose within {max_dt} s")
    return frames, counts


def _bound(text: str, what: str) -> float | None:
    if not text:
        return None
    try:
        v = float(text[:-1] if text.endswith("s") else text)
    except ValueError as e:
        raise InvalidInputError(f"{what}: {text!r} is not a number of seconds") from e
    if not (np.isfinite(v) and v >= 0):
        raise InvalidInputError(f"{what}: times must be >= 0 seconds")
    return v


def select(text: str, frames: list[TumFrame], what: str) -> list[TumFrame]:
    """The frames ``text`` selects: ``A:B:STEP`` indices into ``frames`` (python slice, stop
    clipped to the end) or ``As:Bs:STEP`` seconds since the first frame (As <= t - t0 < Bs,
    every STEP-th of those). InvalidInputError on bad syntax or an empty selection."""
    parts = [p.strip() for p in str(text).split(":")]
    if not any(p.endswith("s") for p in parts[:2]):
        sl = parse_slice(text)
        chosen = frames[sl]
        span = f"indices 0-{len(frames) - 1}"
    else:
        if len(parts) not in (2, 3):
            raise InvalidInputError(f"{what} {text!r}: a time selection is 'As:Bs' or "
                                    "'As:Bs:STEP' (seconds, STEP in frames)")
        start, stop = _bound(parts[0], what), _bound(parts[1], what)
        try:
            step = int(parts[2]) if len(parts) == 3 and parts[2] else 1
        except ValueError as e:
            raise InvalidInputError(f"{what} {text!r}: STEP must be a whole number of "
                                    "frames") from e
        if step <= 0 or (start is not None and stop is not None and stop <= start):
            raise InvalidInputError(f"{what} {text!r} selects no frames (step <= 0 or "
                                    "stop <= start)")
        rel = np.array([f.t for f in frames]) - frames[0].t
        m = (rel >= (start or 0.0)) & (rel < (np.inf if stop is None else stop))
        chosen = [frames[k] for k in np.flatnonzero(m)[::step]]
        span = f"0-{rel[-1]:.2f} s"
    if not chosen:
        raise InvalidInputError(f"{what} {text!r} selects no frames of the "
                                f"{len(frames)} associated ones ({span})")
    return chosen


class Undistorter:
    """Colour and depth undistortion to one pinhole ``camera`` (identity without
    distortion)."""

    def __init__(self, cam: TumCamera) -> None:
        self.active = any(cam.dist)
        K = cam.K
        if self.active:
            d = np.array(cam.dist)
            K, _ = cv2.getOptimalNewCameraMatrix(cam.K, d, (WIDTH, HEIGHT), 0)
            self.maps = cv2.initUndistortRectifyMap(cam.K, d, None, K, (WIDTH, HEIGHT),
                                                    cv2.CV_32FC1)
        self.camera = Camera.from_K(K, WIDTH, HEIGHT)

    def __call__(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        if not self.active:
            return img
        return cv2.remap(img, *self.maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _read_color(src: Path, f: TumFrame, und: Undistorter) -> np.ndarray:
    color = cv2.imread(str(src / f.rgb), cv2.IMREAD_COLOR)
    if color is None or color.shape[:2] != (HEIGHT, WIDTH):
        raise SceneFormatError(f"{src / f.rgb}: unreadable or not a 640x480 colour image")
    return und(color)


def read_frame(src: Path, f: TumFrame, und: Undistorter) -> tuple[np.ndarray, np.ndarray]:
    """(colour (480, 640, 3) uint8 BGR, depth (480, 640) float32 metres, 0 = invalid),
    undistorted by ``und``."""
    raw = cv2.imread(str(src / f.depth), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.shape != (HEIGHT, WIDTH) or raw.dtype != np.uint16:
        raise SceneFormatError(f"{src / f.depth}: unreadable or not a 640x480 uint16 depth PNG")
    return _read_color(src, f, und), depth_metres(und(raw, nearest=True), DEPTH_PER_METRE)


def import_tum(src: Path, dst: Path, train: str, query: str, camera: str | None = None,
               voxel_size: float = 0.01, max_dt: float = MAX_DT, fuse_every: int = 1,
               min_views: int = 2, progress: Progress | None = None) -> TumImportReport:
    """Import a TUM RGB-D sequence ``src`` into scene directory ``dst`` (module docstring).

    ``train`` / ``query``: frame selections (see ``select``), which must not share frames.
    Every ``fuse_every``-th train frame is fused at ``voxel_size`` metres, keeping voxels
    seen in ``min_views`` frames (capped at their number). ``progress(stage, fraction)``
    with stages fusion and writing.
    """
    t0 = time.perf_counter()
    src, dst = Path(src), Path(dst)
    report = progress or (lambda stage, frac: None)
    if fuse_every < 1 or min_views < 1:
        raise InvalidInputError("fuse_every and min_views must be >= 1")
    if not (np.isfinite(max_dt) and max_dt > 0):
        raise InvalidInputError(f"max_dt must be a positive number of seconds, got {max_dt}")
    check_voxel_size(voxel_size)
    cam = camera_for(src, camera)
    frames, counts = associate_frames(src, max_dt)
    train_f, query_f = select(train, frames, "train"), select(query, frames, "query")
    both = sorted({f.index for f in train_f} & {f.index for f in query_f})
    if both:
        raise InvalidInputError(f"{len(both)} frames are both train and query, e.g. index "
                                f"{both[0]}")
    files = [p for f in train_f for p in (f.rgb, f.depth)] + [f.rgb for f in query_f]
    missing = [src / p for p in files if not (src / p).is_file()]
    if missing:
        raise SceneFormatError(f"{len(missing)} selected image files are missing, e.g. "
                               f"{missing[0]}")
    if src.resolve() == dst.resolve():
        raise InvalidInputError("destination must differ from the source directory")

    und = Undistorter(cam)
    pin = und.camera
    reg = ColorRegistration(pin.fx, pin.fy, pin.cx, pin.cy)  # pre-registered: same pixel
    cloud = fuse(train_f[::fuse_every], lambda f: read_frame(src, f, und), lambda f: f.pose,
                 reg, pin, voxel_size, min_views, report)

    report("writing", 0.0)
    records: list[dict[str, object]] = []
    ids = [(f, "train") for f in train_f] + [(f, "query") for f in query_f]
    for k, (f, split) in enumerate(ids):
        name = f"images/{f.rgb}"
        (dst / name).parent.mkdir(parents=True, exist_ok=True)
        if und.active:
            if not cv2.imwrite(str(dst / name), _read_color(src, f, und)):
                raise SceneFormatError(f"cannot write {dst / name}")
        else:
            shutil.copyfile(src / f.rgb, dst / name)
        rec = image_record(name, split, pin, f.pose)
        rec.update(timestamp=f.t, depth_timestamp=f.t_depth, index=f.index)
        records.append(rec)
        if k % 50 == 0:
            report("writing", 0.9 * k / len(ids))
    write_scene(dst, cloud, records)
    report("writing", 1.0)
    used = train_f + query_f
    return TumImportReport(len(train_f), len(query_f), len(cloud),
                           (pin.fx, pin.fy, pin.cx, pin.cy), time.perf_counter() - t0, cam.name,
                           und.active, counts["n_rgb"], len(frames), counts["n_without_depth"],
                           counts["n_without_pose"], max(abs(f.t - f.t_depth) for f in used))
