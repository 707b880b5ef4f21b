"""Import one scene of 12-Scenes (Valentin et al., 3DV 2016, "Learning to Navigate the Energy
Landscape"; graphics.stanford.edu/projects/reloc) into a scene directory (SCENE_FORMAT.md).

As distributed, ``apt1.zip``, ``apt2.zip``, ``office1.zip``, ``office2.zip`` extract to
``BUILDING/SCENE/`` folders (``apt1/kitchen`` ... ``office2/5b``); SRC is one of them:

- ``data/frame-XXXXXX.color.jpg``, ``.depth.png`` (uint16, 1/m_depthShift m; 0 = none) and
  ``.pose.txt`` (4x4 ``world_from_cam``, metres). Pose files holding infinite values (``INF``)
  mean no pose: those frames are skipped and counted in the report.
- ``info.txt``, ``key = value`` lines (BundleFusion's format): ``m_colorWidth``,
  ``m_colorHeight``, ``m_depthWidth``, ``m_depthHeight``, ``m_depthShift``,
  ``m_calibrationColorIntrinsic`` / ``m_calibrationDepthIntrinsic`` (16 numbers: a row-major
  4x4 with K top left), identity ``m_calibration{Color,Depth}Extrinsic``. A copy quoted in
  other projects' tests: StructureSensor, colour 1296x968 with 1158.3 / 1153.53 / 649 / 483.5,
  depth 640x480 with 572 / 572 / 320 / 240, shift 1000; all are read from the file.
- ``split.txt``, a line per recorded sequence: ``sequenceK [frames=N]  [start=A ; end=B]``
  (frame numbers, inclusive); ``sequence0`` is the test sequence.

Sources: DSAC*'s and ACE's ``datasets/setup_12scenes.py`` (vislearn/dsacstar,
nianticlabs/ace): the download, the test frames from ``split.txt``'s first line
(``[frames=N]``: "frames up to split are test images, all remaining frames are training
images"), ``info.txt`` line 3 (colour height) and line 7 (colour intrinsics, fx and fy its
3rd and 8th fields), the ``data/`` names, and frames skipped when their pose contains
``INF``; PRAM's 12-Scenes loader for the whole split line (``sequence0 [frames=357]  [start=0 ;
end=356]``, test = frame numbers up to ``end``).

Split, as DSAC* / ACE: queries from ``sequence0``'s frames, training images from all other
frames of ``data/``; ``train`` / ``query`` slices select frame numbers (those of the file
names) within each (default ``0::10``, every 10th).

Registration: depth is registered to colour (one pose, only the intrinsics differ), as the
loaders assume: ACE back-projects depth with the colour focal length scaled to the depth
height (``f * depth height / colour height``) about the depth image centre; HSCNet's loader
colours a depth pixel from the colour image resized to 640x480 at the same pixel, with
K = 572 / 320 / 240, i.e. m_calibrationDepthIntrinsic, the colour calibration scaled per axis
(1158.3 * 640 / 1296 = 572). Here a depth pixel's ray comes from the depth intrinsics and its
colour from where the ray meets the colour image under the colour intrinsics
(``ColorRegistration`` without baseline); non-identity extrinsics are refused.

The training frames' depth is fused into one coloured cloud averaged per voxel
(``core.datasets.rgbd``); query frames only contribute image and pose. Colour images are
copied as they are, written with the colour intrinsics; rotations are projected to SO(3)
keeping the camera centre.
"""

from __future__ import annotations

import itertools
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.datasets.registration import ColorRegistration
from core.datasets.rgbd import Progress, check_voxel_size, depth_metres, fuse
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose, project_to_so3
from core.io.scenes import image_record, write_scene

INFO_KEYS = ("m_colorWidth", "m_colorHeight", "m_depthWidth", "m_depthHeight", "m_depthShift",
             "m_calibrationColorIntrinsic", "m_calibrationDepthIntrinsic")
EXTRINSIC_KEYS = ("m_calibrationColorExtrinsic", "m_calibrationDepthExtrinsic")
TEST_SEQUENCE = "sequence0"
#: frames selected within the train and test frames when no slice is given
DEFAULT_SLICE = slice(0, None, 10)
_FRAME_RE = re.compile(r"frame-(\d{6})\.color\.jpg")  # .fullmatch: `$` would allow a \n
_SPLIT_RE = re.compile(r"sequence(\d+)\s*\[\s*frames\s*=\s*(\d+)\s*\]"
                       r"(?:\s*\[\s*start\s*=\s*(\d+)\s*;\s*end\s*=\s*(\d+)\s*\])?")
_NONFINITE_RE = re.compile(r"inf|nan|#ind", re.IGNORECASE)  # inf, INF, MSVC's 1.#INF, 1.#IND


@dataclass(frozen=True)
class Info:
    """info.txt: colour and (registered) depth pinhole cameras (px), depth units per metre."""

    color: Camera
    depth: Camera
    depth_per_metre: float


@dataclass(frozen=True)
class Sequence:
    """A split.txt line: ``name`` (sequenceK) holds frame numbers ``start``-``end``."""

    name: str
    start: int
    end: int

    def __contains__(self, n: int) -> bool:
        return self.start <= n <= self.end


@dataclass(frozen=True)
class Frame:
    """One imported frame: its number, colour camera pose (cam_from_world, metres) and the
    split.txt sequence holding it ("" if none does)."""

    number: int
    pose: Pose
    sequence: str

    @property
    def file(self) -> str:
        return f"frame-{self.number:06d}.color.jpg"


@dataclass(frozen=True)
class TwelveScenesReport:
    """``color_intrinsics`` / ``depth_intrinsics`` (fx, fy, cx, cy) px and ``color_size``
    (width, height) px from info.txt; ``n_frames`` colour frames in data/, ``n_test_frames``
    of them in the test sequence; ``n_invalid_train`` / ``n_invalid_query`` selected frames
    skipped because their pose is invalid (INF); ``seconds`` wall time."""

    n_train: int
    n_query: int
    n_points: int
    color_intrinsics: tuple[float, float, float, float]
    color_size: tuple[int, int]
    depth_intrinsics: tuple[float, float, float, float]
    seconds: float
    n_frames: int
    n_test_frames: int
    n_invalid_train: int
    n_invalid_query: int
    test_sequence: str
    train_sequences: tuple[str, ...]


def scene_root(src: Path) -> Path | None:
    """The 12-Scenes scene folder that ``src`` is (data/ beside info.txt and split.txt) or
    the data/ folder of, else None."""
    src = Path(src)
    for root in (src, src.parent) if src.name == "data" else (src,):
        if (root / "data").is_dir() and (root / "split.txt").is_file() \
                and (root / "info.txt").is_file():
            return root
    return None


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"cannot read {path} (a 12-Scenes scene folder holds info.txt, "
                               f"split.txt and data/): {e}") from e


def _numbers(path: Path, fields: dict[str, str], key: str, count: int) -> np.ndarray:
    """The ``count`` finite numbers of info.txt's ``key`` (SceneFormatError otherwise)."""
    text = fields[key]
    try:
        vals = np.array([float(x) for x in text.split()])
    except ValueError:
        vals = np.array([np.nan])
    if not np.all(np.isfinite(vals)):
        raise SceneFormatError(f"{path}: {key} = {text[:60]!r} is not a list of finite numbers")
    if vals.size != count:
        raise SceneFormatError(f"{path}: {key} must hold {count} number"
                               f"{'s (a 4x4 matrix)' if count == 16 else ''}, got {vals.size}")
    return vals


def _camera(path: Path, fields: dict[str, str], key: str, size: tuple[str, str]) -> Camera:
    K = _numbers(path, fields, key, 16).reshape(4, 4)[:3, :3]
    w, h = (_numbers(path, fields, k, 1)[0] for k in size)
    if min(w, h) <= 0 or w != round(w) or h != round(h):
        raise SceneFormatError(f"{path}: {size[0]} and {size[1]} must be positive whole "
                               "numbers of pixels")
    if (K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[0, 1] != 0
            or np.any(K[1:, 0] != 0) or K[2, 1] != 0):
        raise SceneFormatError(f"{path}: {key} is not a pinhole intrinsic matrix "
                               f"(fx 0 cx 0 / 0 fy cy 0 / 0 0 1 0 / 0 0 0 1), got {K.tolist()}")
    return Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h))


def read_info(path: Path) -> Info:
    """Parse info.txt (see the module docstring); SceneFormatError naming the file and key
    when a key is missing or malformed, or the extrinsics are not the identity."""
    fields: dict[str, str] = {}
    for i, line in enumerate(_read_text(path).splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise SceneFormatError(f"{path} line {i}: expected 'key = value', got {line[:60]!r}")
        fields[key.strip()] = value.strip()
    missing = [k for k in INFO_KEYS if k not in fields]
    if missing:
        raise SceneFormatError(f"{path} lacks {', '.join(missing)}")
    for key in EXTRINSIC_KEYS:
        if key in fields and not np.allclose(_numbers(path, fields, key, 16), np.eye(4).ravel(),
                                             atol=1e-9):
            raise SceneFormatError(f"{path}: {key} is not the identity; only registered "
                                   "colour and depth (12-Scenes as distributed) are supported")
    shift = float(_numbers(path, fields, "m_depthShift", 1)[0])
    if shift <= 0:
        raise SceneFormatError(f"{path}: m_depthShift must be positive (depth units per metre)")
    return Info(_camera(path, fields, INFO_KEYS[5], ("m_colorWidth", "m_colorHeight")),
                _camera(path, fields, INFO_KEYS[6], ("m_depthWidth", "m_depthHeight")), shift)


def read_split(path: Path) -> list[Sequence]:
    """split.txt -> its sequences in file order. ``[start=A ; end=B]`` may be absent (the
    sequence then follows the previous one). SceneFormatError on a malformed line, a frame
    count that disagrees with start-end, overlapping or repeated sequences, or no sequence0."""
    seqs: list[Sequence] = []
    nxt = 0
    for i, line in enumerate(_read_text(path).splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        m = _SPLIT_RE.fullmatch(s)
        if not m:
            raise SceneFormatError(f"{path} line {i}: expected 'sequenceK [frames=N] "
                                   f"[start=A ; end=B]', got {s[:60]!r}")
        n = int(m.group(2))
        a = int(m.group(3)) if m.group(3) is not None else nxt
        b = int(m.group(4)) if m.group(4) is not None else a + n - 1
        if n < 1 or b - a + 1 != n:
            raise SceneFormatError(f"{path} line {i}: frames={n} does not match "
                                   f"start={a} ; end={b}")
        seqs.append(Sequence(f"sequence{int(m.group(1))}", a, b))
        nxt = b + 1
    names = [q.name for q in seqs]
    if len(set(names)) < len(names):
        raise SceneFormatError(f"{path} lists a sequence twice")
    for p, q in itertools.pairwise(sorted(seqs, key=lambda q: q.start)):
        if q.start <= p.end:
            raise SceneFormatError(f"{path}: {p.name} ({p.start}-{p.end}) and {q.name} "
                                   f"({q.start}-{q.end}) overlap")
    if TEST_SEQUENCE not in names:
        raise SceneFormatError(f"{path} names no {TEST_SEQUENCE} (the test sequence)")
    return seqs


def list_frames(data: Path) -> list[int]:
    """Sorted frame numbers with a ``frame-XXXXXX.color.jpg`` in the folder ``data``."""
    frames = sorted(int(m.group(1)) for p in data.iterdir()
                    if (m := _FRAME_RE.fullmatch(p.name)))
    if not frames:
        raise SceneFormatError(f"no frame-XXXXXX.color.jpg frames in {data}")
    return frames


def read_pose(path: Path) -> Pose | None:
    """cam_from_world (R projected to SO(3), camera centre kept) from a pose.txt holding a
    4x4 world_from_cam, or None when it holds infinite or NaN values (an invalid pose).
    SceneFormatError when the file is missing, not 16 numbers, or not a rigid transform."""
    tokens = _read_text(path).split()
    if any(_NONFINITE_RE.search(tok) for tok in tokens):
        return None
    try:
        T = np.array([float(tok) for tok in tokens])
    except ValueError as e:
        raise SceneFormatError(f"pose {path} is not a 4x4 matrix of numbers: {e}") from e
    if T.size != 16:
        raise SceneFormatError(f"pose {path} must hold a 4x4 matrix (16 numbers), "
                               f"got {T.size}")
    T = T.reshape(4, 4)
    if not np.all(np.isfinite(T)):
        return None  # overflowing values such as 1e999
    sv = np.linalg.svd(T[:3, :3], compute_uv=False)
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or np.linalg.det(T[:3, :3]) <= 0 \
            or sv.max() > 1.01 or sv.min() < 0.99:
        raise SceneFormatError(f"pose {path} is not a rigid transform (rotation and "
                               "translation over a 0 0 0 1 row)")
    R = project_to_so3(T[:3, :3]).T
    return Pose(R, -R @ T[:3, 3])


def _read_color(path: Path, cam: Camera) -> np.ndarray:
    color = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if color is None or color.shape[:2] != (cam.height, cam.width):
        raise SceneFormatError(f"{path}: unreadable or not a {cam.width}x{cam.height} colour "
                               "image (info.txt's m_colorWidth x m_colorHeight)")
    return color


def read_frame(data: Path, n: int, info: Info) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``n`` of ``data``: (colour (H, W, 3) uint8 BGR, depth (h, w) float32 metres,
    0 = invalid or outside Z_MIN-Z_MAX), the sizes those of info.txt."""
    color = _read_color(data / f"frame-{n:06d}.color.jpg", info.color)
    path = data / f"frame-{n:06d}.depth.png"
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    d = info.depth
    if raw is None or raw.shape != (d.height, d.width) or raw.dtype != np.uint16:
        raise SceneFormatError(f"{path}: unreadable or not a {d.width}x{d.height} uint16 "
                               "depth PNG (info.txt's m_depthWidth x m_depthHeight)")
    return color, depth_metres(raw, info.depth_per_metre)


def _select(data: Path, ids: list[int], sl: slice, what: str, seqs: list[Sequence]
            ) -> tuple[list[Frame], int]:
    """The frames of ``ids`` whose numbers ``sl`` selects, with valid poses; and how many
    selected frames were skipped for an invalid pose."""
    stop = ids[-1] + 1 if sl.stop is None else sl.stop
    wanted = range(sl.start or 0, stop, sl.step or 1)
    chosen = [n for n in ids if n in wanted]
    if not chosen:
        raise InvalidInputError(f"{what} slice {sl.start}:{sl.stop}:{sl.step} selects none "
                                f"of the {len(ids)} {what} frames ({ids[0]}-{ids[-1]}) in "
                                f"{data}")
    suffixes = (".pose.txt", ".depth.png") if what == "train" else (".pose.txt",)
    missing = [n for n in chosen
               if not all((data / f"frame-{n:06d}{s}").is_file() for s in suffixes)]
    if missing:
        raise SceneFormatError(f"{len(missing)} selected {what} frames lack their "
                               f"{' or '.join(s[1:] for s in suffixes)} in {data}, e.g. frame "
                               f"{missing[0]}")
    frames: list[Frame] = []
    for n in chosen:
        pose = read_pose(data / f"frame-{n:06d}.pose.txt")
        if pose is not None:
            seq = next((q.name for q in seqs if n in q), "")
            frames.append(Frame(n, pose, seq))
    if not frames:
        raise SceneFormatError(f"all {len(chosen)} selected {what} frames in {data} have "
                               "invalid (INF) poses")
    return frames, len(chosen) - len(frames)


def _find_root(src: Path) -> Path:
    """The scene folder of ``src`` (see scene_root), or SceneFormatError naming what is
    missing."""
    root = scene_root(src)
    if root is not None:
        return root
    if not src.is_dir():
        raise SceneFormatError(f"12-Scenes scene folder not found: {src}")
    base = src.parent if src.name == "data" and not (src / "data").is_dir() else src
    for need in ("info.txt", "split.txt"):
        _read_text(base / need)  # names the missing file
    raise SceneFormatError(f"{base} has no data/ folder of frames (a 12-Scenes scene folder "
                           "holds info.txt, split.txt and data/)")


def import_12scenes(src: Path, dst: Path, train: slice | None = None,
                    query: slice | None = None, voxel_size: float = 0.01,
                    fuse_every: int = 1, min_views: int = 2,
                    progress: Progress | None = None) -> TwelveScenesReport:
    """Import the 12-Scenes scene folder ``src`` (or its data/ folder) into scene directory
    ``dst`` (module docstring); returns a TwelveScenesReport.

    ``train`` / ``query``: slices over frame numbers (``rgbd.parse_slice``) within the
    training frames (all but sequence0's) and the test frames (sequence0's); default
    DEFAULT_SLICE. Every ``fuse_every``-th train frame is fused at ``voxel_size`` metres,
    keeping voxels seen in ``min_views`` fused frames (capped at their number).
    ``progress(stage, fraction)`` with stages fusion and writing.
    """
    t0 = time.perf_counter()
    src, dst = Path(src), Path(dst)
    report = progress or (lambda stage, frac: None)
    if fuse_every < 1 or min_views < 1:
        raise InvalidInputError("fuse_every and min_views must be >= 1")
    check_voxel_size(voxel_size)
    root = _find_root(src)
    if dst.resolve() in (root.resolve(), src.resolve()):
        raise InvalidInputError("destination must differ from the source directory")
    info = read_info(root / "info.txt")
    seqs = read_split(root / "split.txt")
    data = root / "data"
    frames = list_frames(data)
    test_seq = next(q for q in seqs if q.name == TEST_SEQUENCE)
    test_ids = [n for n in frames if n in test_seq]
    train_ids = [n for n in frames if n not in test_seq]
    for split_ids, what in ((test_ids, "test"), (train_ids, "training")):
        if not split_ids:
            raise SceneFormatError(f"no {what} frames in {data} ({TEST_SEQUENCE} is frames "
                                   f"{test_seq.start}-{test_seq.end} of split.txt)")
    train_f, bad_train = _select(data, train_ids, train or DEFAULT_SLICE, "train", seqs)
    query_f, bad_query = _select(data, test_ids, query or DEFAULT_SLICE, "query", seqs)

    c = info.color
    reg = ColorRegistration(c.fx, c.fy, c.cx, c.cy)  # registered: one pose, no baseline
    fused = train_f[::fuse_every]
    cloud = fuse(fused, lambda f: read_frame(data, f.number, info), lambda f: f.pose, reg,
                 info.depth, voxel_size, min_views, report)

    report("writing", 0.0)
    checked = {f.number for f in fused}  # read_frame checked their size
    todo = [(f, "train") for f in train_f] + [(f, "query") for f in query_f]
    for f, _ in todo:
        if f.number not in checked:
            _read_color(data / f.file, c)
    (dst / "images").mkdir(parents=True, exist_ok=True)
    records: list[dict[str, object]] = []
    for k, (f, split) in enumerate(todo):
        shutil.copyfile(data / f.file, dst / "images" / f.file)
        rec = image_record(f"images/{f.file}", split, c, f.pose)
        rec.update(frame=f.number, **({"sequence": f.sequence} if f.sequence else {}))
        records.append(rec)
        if k % 50 == 0:
            report("writing", 0.9 * k / len(todo))
    write_scene(dst, cloud, records)
    report("writing", 1.0)
    d = info.depth
    return TwelveScenesReport(
        len(train_f), len(query_f), len(cloud), (c.fx, c.fy, c.cx, c.cy), (c.width, c.height),
        (d.fx, d.fy, d.cx, d.cy), time.perf_counter() - t0, len(frames), len(test_ids),
        bad_train, bad_query, TEST_SEQUENCE,
        tuple(q.name for q in seqs if any(f.sequence == q.name for f in train_f)))
