"""Scene directory I/O (see SCENE_FORMAT.md): cloud.ply + cameras.json + images/.

A scene is one place: a dense coloured point cloud (metres, world frame) and posed,
undistorted images with pinhole intrinsics and a split (train / query / ...).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from core.errors import ImageDecodeError, SceneFormatError
from core.geometry import Camera, Pose, check_array


@dataclass(frozen=True)
class SceneImage:
    """One posed image of a scene. ``path`` is absolute; ``file`` as named in cameras.json.
    ``references``: other reference poses of the image by name (cameras.json's optional
    ``references`` key, e.g. ``map_icp`` from core.io.importers.reference)."""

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
class PointCloud:
    """Coloured cloud: ``xyz`` (N, 3) float64 metres, ``rgb`` (N, 3) uint8."""

    xyz: np.ndarray
    rgb: np.ndarray

    def __post_init__(self) -> None:
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise SceneFormatError(f"cloud xyz must be (N, 3), got {self.xyz.shape}")
        if self.rgb.shape != self.xyz.shape:
            raise SceneFormatError(
                f"cloud rgb must match xyz {self.xyz.shape}, got {self.rgb.shape}")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True)
class Scene:
    root: Path
    cloud_path: Path
    images: tuple[SceneImage, ...]

    def split(self, name: str) -> list[SceneImage]:
        return [im for im in self.images if im.split == name]

    def load_cloud(self) -> PointCloud:
        return read_cloud(self.cloud_path)


def read_cloud(path: Path) -> PointCloud:
    import open3d as o3d  # heavy import: only where needed

    if not path.is_file():
        raise SceneFormatError(f"point cloud not found: {path}")
    pcd = o3d.io.read_point_cloud(str(path))  # type: ignore[arg-type]
    xyz = np.asarray(pcd.points, dtype=np.float64)
    if len(xyz) == 0:
        raise SceneFormatError(f"point cloud is empty or unreadable: {path}")
    if not pcd.has_colors():
        raise SceneFormatError(f"point cloud has no colours (red, green, blue): {path}")
    rgb = np.clip(np.asarray(pcd.colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return PointCloud(xyz, rgb)


def write_cloud(path: Path, cloud: PointCloud) -> None:
    """Binary little-endian PLY: x y z float, red green blue uchar."""
    n = len(cloud)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                             ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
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
        width, height = int(rec["width"]), int(rec["height"])
        split = str(rec.get("split", "train"))
        camera = Camera.from_K(K, width, height)
        refs = rec.get("references") or {}
        if not isinstance(refs, dict):
            raise SceneFormatError(f"cameras.json images[{i}].references must be an object")
        references = {str(k): Pose(check_array(f"images[{i}].references.{k}.R", v["R"], (3, 3)),
                                   check_array(f"images[{i}].references.{k}.t", v["t"], (3,)))
                      for k, v in refs.items()}
    except KeyError as e:
        raise SceneFormatError(f"cameras.json images[{i}] lacks key {e}") from e
    except (TypeError, ValueError) as e:
        raise SceneFormatError(f"cameras.json images[{i}]: {e}") from e
    # lexical check ('..', absolute paths): a scene may symlink its images/ elsewhere
    base = Path(os.path.abspath(root))
    path = Path(os.path.normpath(base / file))
    if base not in path.parents:
        raise SceneFormatError(f"images[{i}].file escapes the scene directory: {file}")
    return SceneImage(file, path, split, camera, Pose(R, t), references)


def read_scene(root: str | os.PathLike[str]) -> Scene:
    """Read and validate a scene directory (images are not decoded here)."""
    root = Path(root)
    cams = root / "cameras.json"
    if not cams.is_file():
        raise SceneFormatError(f"not a scene directory (no cameras.json): {root}")
    try:
        doc = json.loads(cams.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SceneFormatError(f"cameras.json is not valid JSON: {e}") from e
    recs = doc.get("images") if isinstance(doc, dict) else None
    if not isinstance(recs, list) or not recs:
        raise SceneFormatError("cameras.json must have a non-empty 'images' list")
    images = tuple(_parse_image(root, i, r) for i, r in enumerate(recs))
    missing = [im.file for im in images if not im.path.is_file()]
    if missing:
        raise SceneFormatError(f"{len(missing)} image files are missing, e.g. {missing[0]}")
    return Scene(root, root / "cloud.ply", images)


def write_scene(root: Path, cloud: PointCloud, images: list[dict[str, object]]) -> None:
    """Write cloud.ply and cameras.json (image files must already be under root)."""
    root.mkdir(parents=True, exist_ok=True)
    write_cloud(root / "cloud.ply", cloud)
    doc = {"units": "metres", "convention": "x_cam = R @ x_world + t", "images": images}
    atomic_write_text(root / "cameras.json", json.dumps(doc, indent=1))


def image_record(file: str, split: str, camera: Camera, pose: Pose) -> dict[str, object]:
    return {
        "file": file, "split": split, "width": camera.width, "height": camera.height,
        "K": camera.K.tolist(), "R": pose.R.tolist(), "t": pose.t.tolist(),
    }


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
