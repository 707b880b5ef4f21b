"""Stored maps: a directory holding map.json (format version, config, stats, SHA-256 of every
array file) and .npz arrays loaded with ``allow_pickle=False``.

    MAP_DIR/map.json            metadata + checksums
    MAP_DIR/keypoints3d.npz     xyz (N3, 3) float64 metres, descriptors (N3, D) float32
    MAP_DIR/matcher.npz         the Descriptor-Matcher's trees (core.matching.trees)
    MAP_DIR/candidates.npz      the fast preset's shortlist index (optional)
    MAP_DIR/lifted.npz          lifted training SIFT for the guided refinement (optional)
    MAP_DIR/preview.npz         a thinned copy of the scene's cloud for pictures (optional):
                                xyz (P, 3) float32 metres (map frame), rgb (P, 3) uint8;
                                ``load_map`` never reads it (``load_preview`` does)

map.json may hold ``calibration`` (core.pose.confidence.Calibration.to_dict: the fitted confidence
model as plain numbers); maps without it answer with the heuristic confidence.

Writing is atomic: the map is assembled in a hidden sibling directory and renamed into place;
an existing map is replaced only once the new one is complete.
"""

from __future__ import annotations

import copy
import ctypes
import errno
import hashlib
import io
import json
import os
import shutil
import tempfile
import time
import uuid
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import MapFormatError, MapNotFoundError, ScanlocError
from core.features.lifted import LiftedFeatures
from core.io.clouds import PointCloud
from core.map.ids import check_map_id
from core.matching.candidates import CandidateIndex
from core.matching.matcher import DescriptorMatcher
from core.pose.confidence import Calibration

FORMAT = "scanloc-map"
# 2: the map may hold lifted.npz (guided refinement), candidates.npz keeps its vectors only
#    inside the serialized index (no cand_desc array).
# 1: neither; version-1 maps load (without refinement; candidates with cand_desc too).
# preview.npz needs no new version: it is optional, and a reader that does not know it loads
# the map without it (load_map reads only the files it names), so maps with it stay readable
# by every scanloc that reads version 2, and maps without it still load here.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)

@dataclass(frozen=True)
class Map:
    """A loaded map. ``xyz`` (N3, 3) metres and ``descriptors`` (N3, D) of the 3D keypoints."""

    map_id: str
    version: str
    meta: dict[str, Any]
    xyz: np.ndarray
    descriptors: np.ndarray
    matcher: DescriptorMatcher
    candidates: CandidateIndex | None
    lifted: LiftedFeatures | None = None  # None: the map has no guided refinement database
    calibration: Calibration | None = None  # None: built without one (heuristic confidence)

    @property
    def config(self) -> dict[str, Any]:
        """The options the map was built with, as map.json stores them (a copy the caller may
        change); core.query.config.map_config fills in options added since."""
        return copy.deepcopy(self.meta["config"])

    @property
    def n_keypoints(self) -> int:
        return len(self.xyz)

    @cached_property
    def origin(self) -> np.ndarray:
        """(3,) metres: the map's frame is the scan's own frame minus this (georeferenced
        scenes, core.io.scenes); zeros for most maps. ``xyz`` and every stored array are in
        the map's frame; core.query.localize answers in the scan's frame."""
        return meta_origin(self.meta)


def meta_origin(meta: dict[str, Any]) -> np.ndarray:
    """(3,) metres: map.json's ``origin`` (zeros when absent); MapFormatError when invalid."""
    o = meta.get("origin")
    try:
        a = np.zeros(3) if o is None else np.asarray(o, np.float64).reshape(3)
    except (TypeError, ValueError) as e:
        raise MapFormatError(f"map origin {o!r} is not three numbers") from e
    if not np.all(np.isfinite(a)):
        raise MapFormatError(f"map origin {o!r} is not finite")
    return a


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def save_map(out_dir: Path, meta: dict[str, Any], xyz: np.ndarray, descriptors: np.ndarray,
             matcher: DescriptorMatcher, candidates: CandidateIndex | None,
             lifted: LiftedFeatures | None = None, preview: PointCloud | None = None) -> str:
    """Write a complete map atomically to ``out_dir``; returns its version string.
    ``preview``: the cloud for pictures (core.map.preview), in the map's frame."""
    out_dir = Path(out_dir)
    check_map_id(out_dir.name)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    files = {
        "keypoints3d.npz": _npz_bytes({"xyz": np.asarray(xyz, np.float64),
                                       "descriptors": np.asarray(descriptors, np.float32)}),
        "matcher.npz": _npz_bytes(matcher.arrays()),
    }
    if candidates is not None:
        files["candidates.npz"] = _npz_bytes(candidates.arrays())
    if lifted is not None:
        files["lifted.npz"] = _npz_bytes(lifted.arrays())
    if preview is not None:
        files["preview.npz"] = _npz_bytes({"xyz": np.asarray(preview.xyz, np.float32),
                                           "rgb": np.asarray(preview.rgb, np.uint8)})
    version = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + uuid.uuid4().hex[:6]
    doc = dict(meta)
    doc.update({"format": FORMAT, "format_version": FORMAT_VERSION, "map_id": out_dir.name,
                "version": version, "matcher_report": matcher.report,
                "files": {k: _sha256(v) for k, v in files.items()}})
    stage = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.staging-"))
    try:
        for name, data in files.items():
            (stage / name).write_bytes(data)
        (stage / "map.json").write_text(json.dumps(doc, indent=1, default=json_default))
        _fsync_dir(stage)
        replace_dir(stage, out_dir)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return version


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux ``renameat2`` with
    ``RENAME_EXCHANGE``); False where the C library or the file system cannot."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(new: Path, dst: Path) -> None:
    """Put directory ``new`` at ``dst``; an old ``dst`` is removed only after the swap. Where
    the system can exchange two directories atomically, a reader of ``dst`` sees the old or
    the new directory at every instant; elsewhere two renames leave a moment without one."""
    if dst.exists() and _exchange(new, dst):
        shutil.rmtree(new, ignore_errors=True)  # the old directory, now at ``new``
        return
    old = None
    if dst.exists():
        old = dst.with_name(f".{dst.name}.old-{uuid.uuid4().hex[:6]}")
        os.replace(dst, old)
    try:
        os.replace(new, dst)
    except BaseException:
        if old is not None:
            os.replace(old, dst)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _fsync_dir(path: Path) -> None:
    for p in path.iterdir():
        with open(p, "rb") as f:
            os.fsync(f.fileno())


def json_default(o: object) -> object:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_meta(map_dir: Path) -> dict[str, Any]:
    """map.json of a map directory, validated for format and version."""
    path = Path(map_dir) / "map.json"
    if not path.is_file():
        raise MapNotFoundError(f"no map at {map_dir} (map.json missing)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise MapFormatError(f"map.json of {map_dir} is not valid JSON: {e}") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise MapFormatError(f"{map_dir} is not a scanloc map")
    if doc.get("format_version") not in READABLE_VERSIONS:
        raise MapFormatError(
            f"map {map_dir} has format version {doc.get('format_version')}, this scanloc "
            f"reads versions {', '.join(map(str, READABLE_VERSIONS))}; rebuild the map")
    return doc


def _load_npz(map_dir: Path, name: str, sha: str) -> dict[str, np.ndarray]:
    path = map_dir / name
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MapFormatError(f"map file {name} is missing: {e}") from e
    if _sha256(data) != sha:
        raise MapFormatError(f"map file {name} fails its checksum (corrupt or modified)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise MapFormatError(f"map file {name} is unreadable: {e}") from e


def load_map(map_dir: str | os.PathLike[str]) -> Map:
    """Load and validate a map (format version, checksums, array shapes)."""
    map_dir = Path(map_dir)
    doc = read_meta(map_dir)
    files = doc.get("files") or {}
    for required in ("keypoints3d.npz", "matcher.npz"):
        if required not in files:
            raise MapFormatError(f"map.json lists no {required}")
    kp = _load_npz(map_dir, "keypoints3d.npz", files["keypoints3d.npz"])
    xyz, desc = kp.get("xyz"), kp.get("descriptors")
    if xyz is None or desc is None or xyz.ndim != 2 or xyz.shape[1] != 3 \
            or desc.ndim != 2 or len(desc) != len(xyz):
        raise MapFormatError("keypoints3d.npz has the wrong arrays or shapes")
    matcher = DescriptorMatcher.from_arrays(
        _load_npz(map_dir, "matcher.npz", files["matcher.npz"]), doc.get("matcher_report", {}))
    if matcher.dim3d != desc.shape[1]:
        raise MapFormatError("matcher and 3D descriptors disagree on the descriptor width")
    candidates = None
    if "candidates.npz" in files:
        candidates = CandidateIndex.from_arrays(
            _load_npz(map_dir, "candidates.npz", files["candidates.npz"]),
            doc["config"].get("candidates", {}))
        if candidates.kp3d.max() >= len(xyz):
            raise MapFormatError("candidate index names 3D keypoints the map does not have")
    lifted = None
    if "lifted.npz" in files:
        lifted = LiftedFeatures.from_arrays(_load_npz(map_dir, "lifted.npz", files["lifted.npz"]))
        _ = lifted.inverse_norms, lifted.offsets  # at load, not on the first query
    cal = doc.get("calibration")
    m = Map(str(doc.get("map_id", map_dir.name)), str(doc["version"]), doc,
            xyz.astype(np.float64), desc.astype(np.float32), matcher, candidates, lifted,
            Calibration.from_dict(cal) if cal is not None else None)
    stored = doc.get("config")
    if not isinstance(stored, dict) or not all(isinstance(v, dict) for v in stored.values()):
        raise MapFormatError("map config is invalid: map.json's config must be an object of "
                             "stage option objects")
    _ = m.origin  # at load, not on the first query
    return m


def load_preview(map_dir: str | os.PathLike[str]) -> PointCloud | None:
    """The map's preview cloud (preview.npz, checksum verified): xyz (P, 3) float32 metres in
    the map's frame, rgb (P, 3) uint8, ``origin`` the map's (scan frame = xyz + origin);
    None for a map built without one. Read on demand: ``load_map`` never holds it."""
    map_dir = Path(map_dir)
    doc = read_meta(map_dir)
    sha = (doc.get("files") or {}).get("preview.npz")
    if sha is None:
        return None
    arrays = _load_npz(map_dir, "preview.npz", sha)
    xyz, rgb = arrays.get("xyz"), arrays.get("rgb")
    if xyz is None or rgb is None or xyz.ndim != 2 or xyz.shape[1] != 3 \
            or rgb.shape != xyz.shape or rgb.dtype != np.uint8 or not np.all(np.isfinite(xyz)):
        raise MapFormatError("preview.npz has the wrong arrays, shapes or values")
    try:
        return PointCloud(xyz.astype(np.float32, copy=False), rgb, meta_origin(doc))
    except ScanlocError as e:
        raise MapFormatError(f"preview.npz: {e.message}") from e
