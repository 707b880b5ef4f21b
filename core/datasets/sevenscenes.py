"""Import 7-Scenes RGB-D frames into a scene directory (see SCENE_FORMAT.md).

Two source layouts, detected by ``detect_layout``:

- ``flat``: ``frame-XXXXXX.{color.jpg|color.png,depth.png,pose.txt}`` in SRC itself (one
  extracted sequence, e.g. ../shared/data/7scenes-redkitchen); ``train`` / ``query`` slices
  over frame numbers are required.
- ``sequences`` (7-Scenes as distributed, each ``seq-XX.zip`` extracted): ``SRC/seq-XX/``
  folders of the same frame files (``.color.png``) and ``TrainSplit.txt`` / ``TestSplit.txt``
  naming sequences one per line (``sequence1`` = ``seq-01``). Training images come from the
  TrainSplit sequences, queries from the TestSplit ones; ``train`` / ``query`` select frames
  within each sequence (default ``0::10``; a stop beyond a sequence's last frame is clipped
  to it). Scene image names keep the sequence folder (``images/seq-01/frame-000000.color.png``)
  and each record carries its ``sequence`` beside its ``frame`` number.

Frames: colour 640x480, depth uint16 mm (0 and 65535 = no reading), pose.txt the 4x4
world_from_cam of the *depth* camera (metres). Depth intrinsics fx = fy = 585, cx = 320,
cy = 240 px.

Colour and depth are not registered: the colour camera model, its fit
(``measure_color_registration``) and the measured figures are documented in
``core.datasets.registration``.

Default (``color_baseline=True``, ``color_rotation=True``): the scene's colour camera pose is
the depth pose carried by the measured rigid transform (``x_colour = R x_depth + t``) with the
measured intrinsics. ``color_rotation=False``: the translation-only model (R = I, tz = 0), as
imports before it. ``color_baseline=False`` writes the depth pose with the parallax-free
model. The three models measured against each other: docs/decisions/0019.

The train frames' depth is fused into one coloured cloud averaged per voxel
(``core.datasets.rgbd``); query frames only contribute their image and pose. Rotations
are projected to SO(3) (the ground truth carries a ~1e-4 scale error) keeping the camera
centre.
"""

from __future__ import annotations

import math
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.datasets.registration import (
    DEFAULT_REGISTRATION,
    DEFAULT_REGISTRATION_NO_BASELINE,
    DEFAULT_REGISTRATION_TRANSLATION,
    DEPTH_CX,
    DEPTH_CY,
    DEPTH_F,
    HEIGHT,
    WIDTH,
    ColorRegistration,
    measure_color_registration,
)
from core.datasets.rgbd import (
    Z_MAX,
    Z_MIN,
    Progress,
    VoxelAccumulator,
    check_voxel_size,
    depth_metres,
    frame_points,
    fuse,
    parse_slice,
)
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera, Pose, project_to_so3
from core.io.scenes import image_record, write_scene

__all__ = ["DEPTH_CX", "DEPTH_CY", "DEPTH_F", "Z_MAX", "Z_MIN", "Frame", "ImportReport",
           "VoxelAccumulator", "detect_layout", "frame_points", "import_7scenes",
           "list_frames", "parse_slice", "read_frame", "read_pose", "read_split"]

DEPTH_CAMERA = Camera(DEPTH_F, DEPTH_F, DEPTH_CX, DEPTH_CY, WIDTH, HEIGHT)
COLOR_SUFFIXES = (".color.jpg", ".color.png")
_FRAME_RE = re.compile(r"frame-(\d{6})\.color\.(?:jpg|png)")  # .fullmatch: `$` allows a \n
SPLIT_FILES = {"train": "TrainSplit.txt", "query": "TestSplit.txt"}
_SPLIT_LINE_RE = re.compile(r"(?:sequence|seq-?)(\d{1,3})", re.IGNORECASE)
#: frames selected within each sequence of the sequence layout when no slice is given
DEFAULT_SEQUENCE_SLICE = slice(0, None, 10)


@dataclass(frozen=True)
class ImportReport:
    """``color_intrinsics`` (fx, fy, cx, cy) px; ``color_offset`` (tx, ty, tz) m and
    ``color_rotation_deg`` (rotation vector, degrees): the colour camera's registration
    ``x_colour = R x_depth + t`` (core.datasets.registration); ``seconds`` wall time;
    ``layout`` flat or sequences, with the sequences the train and query images came from."""

    n_train: int
    n_query: int
    n_points: int
    color_intrinsics: tuple[float, float, float, float]
    seconds: float
    color_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    registration_measured: bool = False
    layout: str = "flat"
    train_sequences: tuple[str, ...] = ()
    query_sequences: tuple[str, ...] = ()
    color_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def registration(self) -> ColorRegistration:
        """The colour registration the import wrote the colour poses with."""
        fx, fy, cx, cy = self.color_intrinsics
        rx, ry, rz = (math.radians(a) for a in self.color_rotation_deg)
        return ColorRegistration(fx, fy, cx, cy, *self.color_offset, (rx, ry, rz))


@dataclass(frozen=True)
class Frame:
    """One frame: ``folder`` holds its files (SRC, or SRC/seq-XX), ``number`` its frame
    number, ``sequence`` its sequence folder name ("" in the flat layout)."""

    folder: Path
    number: int
    sequence: str = ""

    @property
    def color_path(self) -> Path:
        return color_path(self.folder, self.number)

    @property
    def scene_file(self) -> str:
        """The image's name in the scene: images/[seq-XX/]frame-XXXXXX.color.{jpg,png}."""
        sub = f"{self.sequence}/" if self.sequence else ""
        return f"images/{sub}{self.color_path.name}"


def color_path(folder: Path, n: int) -> Path:
    """The colour image of frame ``n``: ``.color.jpg`` or ``.color.png`` (jpg if neither)."""
    paths = [folder / f"frame-{n:06d}{s}" for s in COLOR_SUFFIXES]
    return next((p for p in paths if p.is_file()), paths[0])


def list_frames(src: Path) -> list[int]:
    """Sorted frame numbers that have a colour image in ``src``."""
    if not src.is_dir():
        raise SceneFormatError(f"7-Scenes source directory not found: {src}")
    frames = sorted({int(m.group(1)) for p in src.iterdir()
                     if (m := _FRAME_RE.fullmatch(p.name))})
    if not frames:
        raise SceneFormatError(f"no frame-XXXXXX.color.jpg/.png frames in {src}")
    return frames


def detect_layout(src: Path) -> str:
    """``"flat"`` (frame files in ``src``) or ``"sequences"`` (seq-XX folders, split files)."""
    if not src.is_dir():
        raise SceneFormatError(f"7-Scenes source directory not found: {src}")
    from core.datasets.twelvescenes import scene_root

    if (root := scene_root(src)) is not None:  # its own intrinsics, split and registration
        raise SceneFormatError(f"{root} is a 12-Scenes scene (data/, info.txt, split.txt): "
                               f"import it with `scanloc import-12scenes {root} SCENE`")
    entries = list(src.iterdir())
    if any(_FRAME_RE.fullmatch(p.name) for p in entries):
        return "flat"
    if any(p.name in SPLIT_FILES.values() or (p.name.startswith("seq-") and p.is_dir())
           for p in entries):
        return "sequences"
    raise SceneFormatError(f"no frame-XXXXXX.color.jpg/.png frames and no seq-XX folders with "
                           f"TrainSplit.txt / TestSplit.txt in {src}")


def read_split(src: Path, file: str) -> list[str]:
    """Sequence folder names (``seq-XX``) listed in ``src/file``, in file order.

    Lines name a sequence as ``sequenceN`` (the dataset's spelling), ``seq-NN`` or ``seqN``;
    blank lines and ``#`` comments are skipped. Raises SceneFormatError if the file is
    missing, a line is not a sequence name, a named folder is missing, or none is named.
    """
    path = src / file
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"cannot read {path} (a 7-Scenes folder of seq-XX sequences "
                               f"needs TrainSplit.txt and TestSplit.txt): {e}") from e
    seqs: list[str] = []
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        m = _SPLIT_LINE_RE.fullmatch(s)
        if not m:
            raise SceneFormatError(f"{path} line {i}: expected a sequence like 'sequence1', "
                                   f"got {s[:40]!r}")
        name = f"seq-{int(m.group(1)):02d}"
        if not (src / name).is_dir():
            raise SceneFormatError(f"{path} line {i} names {s!r} but {src / name} is not a "
                                   "folder (extract the dataset's seq-XX.zip files in place)")
        if name not in seqs:
            seqs.append(name)
    if not seqs:
        raise SceneFormatError(f"{path} names no sequences")
    return seqs


def _select(src: Path, frames: list[int], sl: slice, what: str, need_depth: bool,
            clip: bool = False) -> list[int]:
    """Frame numbers of ``sl`` over ``frames`` (all present, or SceneFormatError); ``clip``:
    a stop beyond the last frame ends at it."""
    start = 0 if sl.start is None else sl.start
    stop = frames[-1] + 1 if sl.stop is None else sl.stop
    if clip:
        stop = min(stop, frames[-1] + 1)
    wanted = list(range(start, stop, sl.step or 1))
    if not wanted:
        raise InvalidInputError(f"{what} slice {sl.start}:{sl.stop}:{sl.step} selects no "
                                f"frames of {frames[0]}-{frames[-1]} in {src}")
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


def _select_flat(src: Path, train: slice | None, query: slice | None
                 ) -> tuple[list[Frame], list[Frame]]:
    if train is None or query is None:
        raise InvalidInputError(
            f"{src} holds the frames themselves (flat layout): give --train and --query frame "
            "slices A:B:STEP, e.g. --train 0:550:1 --query 560:700:5")
    frames = list_frames(src)
    train_ids = _select(src, frames, train, "train", need_depth=True)
    query_ids = _select(src, frames, query, "query", need_depth=False)
    both = sorted(set(train_ids) & set(query_ids))
    if both:
        raise InvalidInputError(f"{len(both)} frames are both train and query, e.g. {both[0]}")
    return [Frame(src, n) for n in train_ids], [Frame(src, n) for n in query_ids]


def _select_sequences(src: Path, train: slice | None, query: slice | None
                      ) -> tuple[list[Frame], list[Frame], list[str], list[str]]:
    train_seqs = read_split(src, SPLIT_FILES["train"])
    query_seqs = read_split(src, SPLIT_FILES["query"])
    both = [s for s in train_seqs if s in query_seqs]
    if both:
        raise InvalidInputError(f"{', '.join(both)} listed in both TrainSplit.txt and "
                                "TestSplit.txt")
    out: list[list[Frame]] = []
    for seqs, sl, what in ((train_seqs, train, "train"), (query_seqs, query, "query")):
        frames = []
        for seq in seqs:
            folder = src / seq
            ids = _select(folder, list_frames(folder), sl or DEFAULT_SEQUENCE_SLICE,
                          f"{what} ({seq})", need_depth=what == "train", clip=True)
            frames += [Frame(folder, n, seq) for n in ids]
        out.append(frames)
    return out[0], out[1], train_seqs, query_seqs


def read_pose(src: Path, n: int) -> Pose:
    """Orthonormalised cam_from_world (depth camera) of frame ``n`` in folder ``src``."""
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
    """Frame ``n`` of folder ``src``: (colour (480, 640, 3) uint8 BGR, depth (480, 640)
    float32 metres, 0 = invalid or outside Z_MIN-Z_MAX)."""
    color = cv2.imread(str(color_path(src, n)), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(src / f"frame-{n:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
    if (color is None or raw is None or color.shape[:2] != (HEIGHT, WIDTH)
            or raw.shape != (HEIGHT, WIDTH) or raw.dtype != np.uint16):
        raise SceneFormatError(f"frame {n} in {src}: colour or depth unreadable or not "
                               "640x480 (colour JPEG/PNG, uint16 depth PNG)")
    return color, depth_metres(raw, 1000.0)


def _read(f: Frame) -> tuple[np.ndarray, np.ndarray]:
    return read_frame(f.folder, f.number)


def _pose(f: Frame) -> Pose:
    return read_pose(f.folder, f.number)


def import_7scenes(src: Path, dst: Path, train: slice | None = None,
                   query: slice | None = None, voxel_size: float = 0.01,
                   fuse_every: int = 1, measure_registration: bool = True,
                   progress: Progress | None = None, min_views: int = 2,
                   color_baseline: bool = True, color_rotation: bool = True) -> ImportReport:
    """Import the frames of ``src`` (either layout, see the module docstring) into scene
    directory ``dst``; returns an ImportReport.

    ``train`` / ``query``: slices over frame numbers (see ``parse_slice``): required for
    the flat layout, where they must not share frames (neighbouring frames are
    near-duplicates: keep a gap); within each sequence for the sequence layout (default
    DEFAULT_SEQUENCE_SLICE). Every ``fuse_every``-th train frame is fused at ``voxel_size``
    metres; voxels seen in fewer than ``min_views`` fused frames are dropped (capped at the
    number of fused frames). The colour registration is measured on up to 16 train frames,
    or taken from DEFAULT_REGISTRATION (or the no-baseline variant) when
    ``measure_registration`` is off. ``progress(stage, fraction)`` is called with stages
    registration, fusion, writing.
    """
    t0 = time.perf_counter()
    src, dst = Path(src), Path(dst)
    report = progress or (lambda stage, frac: None)
    if fuse_every < 1 or min_views < 1:
        raise InvalidInputError("fuse_every and min_views must be >= 1")
    layout = detect_layout(src)
    train_seqs: list[str] = []
    query_seqs: list[str] = []
    if layout == "flat":
        train_frames, query_frames = _select_flat(src, train, query)
    else:
        train_frames, query_frames, train_seqs, query_seqs = _select_sequences(src, train, query)
    if src.resolve() == dst.resolve():
        raise InvalidInputError("destination must differ from the source directory")
    check_voxel_size(voxel_size)

    reg = (DEFAULT_REGISTRATION_NO_BASELINE if not color_baseline else
           DEFAULT_REGISTRATION if color_rotation else DEFAULT_REGISTRATION_TRANSLATION)
    measured = False
    if measure_registration:
        report("registration", 0.0)
        n = len(train_frames)
        pick = np.linspace(0, n - 1, min(16, n)).round().astype(int)
        try:
            reg, _ = measure_color_registration((_read(train_frames[i]) for i in pick),
                                                baseline=color_baseline,
                                                rigid=color_rotation)
            measured = True
        except InvalidInputError:
            pass  # featureless frames: keep the default registration
        report("registration", 1.0)

    cloud = fuse(train_frames[::fuse_every], _read, _pose, reg, DEPTH_CAMERA, voxel_size,
                 min_views, report)

    report("writing", 0.0)
    cam = reg.camera()
    records: list[dict[str, object]] = []
    ids = [(f, "train") for f in train_frames] + [(f, "query") for f in query_frames]
    for k, (f, split) in enumerate(ids):
        (dst / f.scene_file).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f.color_path, dst / f.scene_file)
        rec = image_record(f.scene_file, split, cam, reg.color_pose(_pose(f)))
        rec["frame"] = f.number
        if f.sequence:
            rec["sequence"] = f.sequence
        records.append(rec)
        if k % 50 == 0:
            report("writing", 0.9 * k / len(ids))
    write_scene(dst, cloud, records)
    report("writing", 1.0)
    rx, ry, rz = (math.degrees(float(r)) for r in reg.rotation)
    return ImportReport(len(train_frames), len(query_frames), len(cloud),
                        (reg.fx, reg.fy, reg.cx, reg.cy), time.perf_counter() - t0,
                        (float(reg.tx), float(reg.ty), float(reg.tz)), measured, layout,
                        tuple(train_seqs), tuple(query_seqs),
                        (rx, ry, rz))
