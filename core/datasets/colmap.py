"""Import a COLMAP model registered to a scan into a scene directory (SCENE_FORMAT.md).

Inputs: a COLMAP sparse model folder (``cameras`` + ``images``, text or binary: read by
``core.datasets.colmap_model``), the image folder COLMAP ran on (image names are paths
relative to it) and the scan, in *the same frame as the model*: the user has registered the
model to the scan (scaled to metres, e.g. ``colmap model_aligner`` or a similarity fitted on
control points). Nothing here estimates that alignment; ``cameras_near_cloud`` in the
report (camera centres within the cloud's bounding box grown by half its diagonal) flags a
model left in COLMAP's own frame when the cloud is small enough to read (MAX_CHECK_POINTS).

Splits (``select``): ``--query SEL`` and optionally ``--train SEL`` (default: every image
not in the query split), SEL one of ``A:B:STEP`` (indices into the model's images sorted by
name), ``@FILE`` (a list of image names, one per line, ``#`` comments) or a glob on the names
(fnmatch, ``*`` also matches ``/``). The two never share an image; images in neither are
left out.

Camera models (``Undistortion``): SIMPLE_PINHOLE and PINHOLE images, and any model whose
distortion coefficients are all zero, are copied as they are (K with the principal point
moved from COLMAP's half-pixel convention to OpenCV's: -0.5 px). SIMPLE_RADIAL, RADIAL,
OPENCV and FULL_OPENCV (OpenCV's k1 k2 p1 p2 [k3 k4 k5 k6] rational model) are undistorted
with cv2.initUndistortRectifyMap to a pinhole camera of the same size whose K keeps only
valid pixels (cv2.getOptimalNewCameraMatrix, alpha 0: no black border; fx and fy fitted
separately, smaller than the source's for barrel distortion, larger for pincushion);
OPENCV_FISHEYE likewise with cv2.fisheye (balance 0).
Resampling is bilinear; a pixel the map puts outside the source (at most a sliver at the
edge) repeats the edge. Undistorted images are written PNG when the source is a PNG, else
JPEG quality 95; other models (FOV, the other fisheyes, thin prism) are refused with an
error naming them.

Every selected image is decoded with its pixels as stored (EXIF orientation ignored: the
pixels COLMAP measured) and must have its camera's size; a JPEG with an EXIF orientation
other than 1 is re-encoded without it (scanloc's readers would rotate it). The cloud is
copied as it is as ``cloud.<suffix>`` (any format core.io.clouds reads; never re-encoded;
``link``: a symlink to it). The scene is written to a temporary folder beside SCENE and
renamed when complete: a failed import leaves nothing at SCENE.
"""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.datasets.colmap_model import ColmapCamera, ColmapImage, read_model
from core.datasets.rgbd import Progress, parse_slice
from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Camera
from core.io.clouds import CLOUD_SUFFIXES, READERS, read_cloud
from core.io.exif import read_exif
from core.io.scenes import image_record, write_cameras

MAX_CHECK_POINTS = 5_000_000  # clouds up to this size are read to check they are readable
JPEG_QUALITY = 95
_SLICE_RE = re.compile(r"\s*\d*\s*(:\s*\d*\s*){1,2}|\s*\d+\s*")
_COPYABLE = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class ColmapImportReport:
    """``n_model_images`` registered in the model, ``n_skipped`` of them in neither split;
    ``camera_models`` model name -> imported images; ``undistorted_cameras`` COLMAP camera
    ids whose images were resampled (``n_undistorted`` images); ``cloud`` the scene's cloud
    file and ``n_cloud_points`` its header count (None when the format has none);
    ``cameras_near_cloud`` fraction of imported camera centres near the cloud (None: cloud
    not read); ``seconds`` wall time."""

    n_train: int
    n_query: int
    n_model_images: int
    n_skipped: int
    model_format: str
    camera_models: dict[str, int]
    undistorted_cameras: tuple[int, ...]
    n_undistorted: int
    cloud: str
    n_cloud_points: int | None
    cameras_near_cloud: float | None
    warnings: tuple[str, ...]
    seconds: float


def select(text: str, names: list[str], what: str) -> list[str]:
    """The names (of ``names``, sorted) that ``text`` selects: ``A:B:STEP`` / ``A`` indices,
    ``@FILE`` a list of names, else a glob. InvalidInputError on an empty selection, a bad
    slice or a listed name the model does not have."""
    if text.startswith("@"):
        path = Path(text[1:])
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as e:
            raise InvalidInputError(f"{what}: cannot read the list {path}: {e}") from e
        listed = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
        known = set(names)
        unknown = [n for n in listed if n not in known]
        if unknown:
            raise InvalidInputError(f"{what}: {len(unknown)} names in {path} are not images of "
                                    f"the COLMAP model, e.g. {unknown[0]!r}")
        chosen = sorted(set(listed))
    elif _SLICE_RE.fullmatch(text):
        chosen = names[parse_slice(text)]
    else:
        chosen = [n for n in names if fnmatch.fnmatchcase(n, text)]
    if not chosen:
        raise InvalidInputError(f"{what} {text!r} selects none of the model's {len(names)} "
                                f"images (e.g. {names[0]!r})")
    return chosen


@dataclass(frozen=True)
class Undistortion:
    """How one COLMAP camera's images become pinhole images: ``camera`` the written
    intrinsics; ``maps`` (map_x, map_y), each (H, W) float32, the source pixel of every
    output pixel (None: the images are used as they are); ``border_fraction`` of output
    pixels whose source lies outside the image (edge repeated)."""

    source: ColmapCamera
    camera: Camera
    maps: tuple[np.ndarray, np.ndarray] | None
    border_fraction: float

    @classmethod
    def of(cls, cam: ColmapCamera) -> Undistortion:
        kind, d = cam.distortion
        size = (cam.width, cam.height)
        K = cam.K
        if kind == "none":
            return cls(cam, cam.pinhole(), None, 0.0)
        if kind == "fisheye":
            Kn = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                K, d, size, np.eye(3), balance=0.0, new_size=size)
            mx, my = cv2.fisheye.initUndistortRectifyMap(K, d, np.eye(3), Kn, size,
                                                         cv2.CV_32FC1)
        else:
            Kn, _ = cv2.getOptimalNewCameraMatrix(K, d, size, 0, size)
            mx, my = cv2.initUndistortRectifyMap(K, d, None, Kn, size, cv2.CV_32FC1)
        out = ~((mx >= -0.5) & (mx <= cam.width - 0.5) & (my >= -0.5) & (my <= cam.height - 0.5))
        try:
            pin = Camera.from_K(Kn, cam.width, cam.height)
        except InvalidInputError as e:
            raise InvalidInputError(f"COLMAP camera {cam.camera_id} ({cam.model}): cannot "
                                    f"undistort, {e.message}") from e
        return cls(cam, pin, (mx, my), float(out.mean()))

    def __call__(self, img: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 of the COLMAP camera -> the pinhole image (H, W, 3) uint8."""
        if self.maps is None:
            return img
        return cv2.remap(img, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _out_name(name: str) -> str:
    return f"images/{name}" if Path(name).suffix.lower() in _COPYABLE else f"images/{name}.png"


def _write_image(src: Path, dst: Path, und: Undistortion) -> None:
    """Decode ``src`` (as stored), check its size, write it to ``dst`` (copied when it is a
    PNG/JPEG shown as stored and needs no undistortion, else re-encoded)."""
    try:
        data = src.read_bytes()
    except OSError as e:
        raise SceneFormatError(f"cannot read image {src}: {e}") from e
    img = cv2.imdecode(np.frombuffer(data, np.uint8),
                       cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or img.size == 0:
        raise SceneFormatError(f"cannot decode image {src}")
    cam = und.source
    if img.shape[:2] != (cam.height, cam.width):
        raise SceneFormatError(
            f"image {src} is {img.shape[1]}x{img.shape[0]} px but its COLMAP camera "
            f"{cam.camera_id} is {cam.width}x{cam.height}: the images must be the files "
            "COLMAP was run on")
    suffix = dst.suffix.lower()
    rotated = suffix != ".png" and read_exif(data).orientation not in (None, 1)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if und.maps is None and not rotated and src.suffix.lower() in _COPYABLE:
        dst.write_bytes(data)
        return
    params = [] if suffix == ".png" else [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    ok, buf = cv2.imencode(suffix, und(img), params)
    if not ok:
        raise SceneFormatError(f"cannot encode {dst}")
    dst.write_bytes(buf.tobytes())


def _cloud_count(path: Path) -> int | None:
    """Check the cloud file (supported suffix, exists, readable header); its point count."""
    if path.suffix.lower() not in READERS:
        raise InvalidInputError(f"unsupported point cloud format {path.suffix!r} (supported: "
                                f"{', '.join(CLOUD_SUFFIXES)}): {path}")
    if not path.is_file():
        raise SceneFormatError(f"point cloud not found: {path}")
    try:
        return READERS[path.suffix.lower()].count(path)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"cannot read the header of point cloud {path}: {e}") from e


def _near_cloud(path: Path, n: int | None, centres: np.ndarray) -> float | None:
    """Read a small cloud (validating it) and return the fraction of camera centres (M, 3)
    within its bounding box grown by half its diagonal; None for a big cloud."""
    too_big = (n is None and path.stat().st_size > 64 * MAX_CHECK_POINTS) or \
        (n or 0) > MAX_CHECK_POINTS
    if too_big:
        return None
    cloud = read_cloud(path, origin=np.zeros(3))
    lo, hi = cloud.xyz.min(0), cloud.xyz.max(0)
    margin = 0.5 * float(np.linalg.norm(hi - lo))
    inside = np.all((centres >= lo - margin) & (centres <= hi + margin), axis=1)
    return float(inside.mean())


def _check_destination(dst: Path) -> None:
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise InvalidInputError(f"{dst} exists and is not an empty folder: give a new scene "
                                "folder (or remove it)")


def import_colmap(model_dir: Path, image_dir: Path, cloud_path: Path, dst: Path, query: str,
                  train: str | None = None, link: bool = False,
                  progress: Progress | None = None) -> ColmapImportReport:
    """Import the COLMAP model ``model_dir`` with the images of ``image_dir`` and the scan
    ``cloud_path`` (the model's frame, metres) into the new scene directory ``dst`` (module
    docstring). ``query`` / ``train`` selections (``select``; train default: the rest).
    ``link``: symlink the cloud (absolute path) instead of copying it. ``progress(stage,
    fraction)`` with the stage "images"."""
    t0 = time.perf_counter()
    model_dir, image_dir, cloud_path, dst = map(Path, (model_dir, image_dir, cloud_path, dst))
    report = progress or (lambda stage, frac: None)
    model = read_model(model_dir)
    if not image_dir.is_dir():
        raise SceneFormatError(f"image folder not found: {image_dir}")
    by_name = {im.name: im for im in model.images}
    names = sorted(by_name)
    query_n = select(query, names, "query")
    if train is None:
        qs = set(query_n)
        train_n = [n for n in names if n not in qs]
        if not train_n:
            raise InvalidInputError(f"query {query!r} selects all {len(names)} images: none "
                                    "is left to train on")
    else:
        train_n = select(train, names, "train")
        both = sorted(set(train_n) & set(query_n))
        if both:
            raise InvalidInputError(f"{len(both)} images are both train and query, e.g. "
                                    f"{both[0]!r}")
    chosen: list[tuple[ColmapImage, str]] = ([(by_name[n], "train") for n in train_n]
                                             + [(by_name[n], "query") for n in query_n])
    for cid in sorted({im.camera_id for im, _ in chosen}):
        model.cameras[cid].check_supported()
    missing = [image_dir / im.name for im, _ in chosen if not (image_dir / im.name).is_file()]
    if missing:
        raise SceneFormatError(f"{len(missing)} of the {len(chosen)} selected images are "
                               f"missing from {image_dir}, e.g. {missing[0]}")
    n_points = _cloud_count(cloud_path)
    _check_destination(dst)
    unds = {cid: Undistortion.of(model.cameras[cid]) for cid in {im.camera_id for im, _ in chosen}}
    near = _near_cloud(cloud_path, n_points, np.array([im.pose.center for im, _ in chosen]))
    warnings = [] if near is None or near >= 0.5 else [
        f"only {near:.0%} of the camera centres are near the cloud: is the COLMAP model "
        "registered to the scan (same frame, metres)?"]

    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", suffix=".importing", dir=dst.parent))
    try:
        cloud_name = f"cloud{cloud_path.suffix.lower()}"
        if link:
            os.symlink(cloud_path.resolve(), tmp / cloud_name)
        else:
            shutil.copyfile(cloud_path, tmp / cloud_name)
        records: list[dict[str, object]] = []
        for k, (im, split) in enumerate(chosen):
            report("images", k / len(chosen))
            und = unds[im.camera_id]
            name = _out_name(im.name)
            _write_image(image_dir / im.name, tmp / name, und)
            rec = image_record(name, split, und.camera, im.pose)
            rec.update(colmap_image_id=im.image_id, colmap_camera_id=im.camera_id,
                       colmap_name=im.name, colmap_model=und.source.model)
            records.append(rec)
        write_cameras(tmp, records, source={"importer": "colmap", "model": str(model_dir.resolve()),
                                            "format": model.format})
        os.chmod(tmp, 0o755)  # mkdtemp makes it 0700
        if dst.exists():
            dst.rmdir()  # empty (checked above)
        os.rename(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report("images", 1.0)
    undistorted = tuple(sorted(c for c, u in unds.items() if u.maps is not None))
    return ColmapImportReport(
        len(train_n), len(query_n), len(names), len(names) - len(chosen), model.format,
        dict(Counter(model.cameras[im.camera_id].model for im, _ in chosen)), undistorted,
        sum(im.camera_id in undistorted for im, _ in chosen), cloud_name, n_points, near,
        tuple(warnings), time.perf_counter() - t0)
