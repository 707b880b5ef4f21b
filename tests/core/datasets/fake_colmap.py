"""A small COLMAP model of the synthetic room, for the COLMAP importer tests.

``write_fake_colmap`` writes the demo scene of SCENE (8 train, 2 query views, 320x240,
exact poses) and, from it, a COLMAP model (text or binary) with an image folder: each view
gets a camera of CAMERAS (ASSIGN), the pinhole ones its rendered image as it is, the
distorted ones an image distorted by that camera's model: every pixel of the distorted image
samples a pinhole rendering of the same view (wider, so nothing is missing) at the pixel its
undistorted ray projects to (cv2.undistortPoints / cv2.fisheye.undistortPoints to 1e-12, then
the pinhole projection; bilinear). COLMAP's params use its half-pixel convention: principal
point = OpenCV's + 0.5. Names sit in sub-folders; the last query is a JPEG.
"""

from __future__ import annotations

import functools
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.config import merge_config
from core.datasets.colmap_model import MODELS, ColmapCamera
from core.datasets.synthetic import DEFAULT_CONFIG, World, make_demo_scene, make_world, render
from core.geometry import Camera, Pose, quat_wxyz_from_matrix
from core.io.scenes import load_image, read_scene

SCENE: dict[str, Any] = {"n_train": 8, "n_query": 2, "point_spacing": 0.03,
                         "image_size": [320, 240], "focal": 262.5}
W, H, F = 320, 240, 262.5
CAMERAS = {
    1: ColmapCamera(1, "PINHOLE", W, H, (F, F, 160.0, 120.0)),
    2: ColmapCamera(2, "SIMPLE_PINHOLE", W, H, (F, 160.0, 120.0)),
    3: ColmapCamera(3, "SIMPLE_RADIAL", W, H, (255.0, 161.0, 119.0, -0.12)),
    4: ColmapCamera(4, "RADIAL", W, H, (270.0, 158.5, 121.0, -0.15, 0.03)),
    5: ColmapCamera(5, "OPENCV", W, H, (262.5, 266.0, 161.0, 118.5, -0.22, 0.06, 0.0015,
                                        -0.001)),
    6: ColmapCamera(6, "FULL_OPENCV", W, H, (260.0, 260.0, 160.0, 120.0, -0.2, 0.05, 0.001,
                                             -0.001, 0.005, 0.02, 0.003, 0.001)),
    7: ColmapCamera(7, "OPENCV_FISHEYE", W, H, (250.0, 250.0, 160.0, 120.0, 0.06, -0.02,
                                                0.004, 0.0)),
}
ASSIGN = [1, 1, 1, 2, 3, 4, 5, 7, 5, 6]  # view (train 0-7, query 0-1) -> camera id
DISTORTED = (3, 4, 5, 6, 7)


@dataclass(frozen=True)
class FakeColmap:
    """``demo`` the scene the model was made from, ``cloud`` its cloud, ``images`` the image
    folder, ``names`` the COLMAP name of each view (demo order: train, then query) and
    ``poses`` their cam_from_world; ``seed`` and ``config`` of the synthetic room."""

    demo: Path
    cloud: Path
    images: Path
    names: list[str]
    poses: list[Pose]
    seed: int
    config: str  # JSON of the make_demo_scene config

    def world_render(self, camera: Camera, pose: Pose) -> np.ndarray:
        """(H, W, 3) uint8 BGR pinhole rendering of the synthetic room."""
        rgb, _, _ = render(world(self.seed, self.config), camera, pose)
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


@functools.cache
def world(seed: int, config: str) -> World:
    return make_world(seed, merge_config(DEFAULT_CONFIG, json.loads(config)))


def scaled(cameras: dict[int, ColmapCamera], s: float) -> dict[int, ColmapCamera]:
    """The cameras for images ``s`` times as large (focal lengths and principal points
    scaled, distortion kept: the same lenses)."""
    out = {}
    for cid, c in cameras.items():
        n = 3 if c.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else 4
        params = tuple(x * s for x in c.params[:n]) + c.params[n:]
        out[cid] = ColmapCamera(cid, c.model, round(c.width * s), round(c.height * s), params)
    return out


def opencv_K(cam: ColmapCamera) -> np.ndarray:
    """(3, 3) K in OpenCV's pixel convention, from COLMAP's params (written out here, not
    taken from the importer: COLMAP's pixel centres are at +0.5)."""
    p = cam.params
    f, c = ((p[0], p[0]), p[1:3]) if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL",
                                                   "RADIAL") else (p[0:2], p[2:4])
    return np.array([[f[0], 0.0, c[0] - 0.5], [0.0, f[1], c[1] - 0.5], [0.0, 0.0, 1.0]])


def _rays(cam: ColmapCamera) -> np.ndarray:
    """(H, W, 2) normalised undistorted coordinates of every pixel of ``cam``'s image."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                       np.arange(cam.height, dtype=np.float64))
    px = np.stack([u, v], -1).reshape(-1, 1, 2)
    kind, d = cam.distortion
    K = opencv_K(cam)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    if kind == "fisheye":
        xy = cv2.fisheye.undistortPoints(px, K, d, criteria=crit)
        back = cv2.fisheye.distortPoints(xy, K, d)
    else:
        xy = cv2.undistortPoints(px, K, d, criteria=crit)
        pts = np.concatenate([xy, np.ones((len(xy), 1, 1))], -1)
        back, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, d)
    err = float(np.abs(back.reshape(-1, 2) - px.reshape(-1, 2)).max())
    if err > 1e-3:
        raise RuntimeError(f"distortion of camera {cam.camera_id} not inverted: {err} px")
    return xy.reshape(cam.height, cam.width, 2)


def distorted_view(room: World, cam: ColmapCamera, pose: Pose) -> np.ndarray:
    """(H, W, 3) uint8 BGR: the view of ``room`` as ``cam`` (with its distortion) sees it."""
    xy = _rays(cam)
    f = float(cam.params[0])
    lo, hi = xy.reshape(-1, 2).min(0) * f, xy.reshape(-1, 2).max(0) * f
    c = -lo + 2.0
    size = np.ceil(hi - lo + 4.0).astype(int)
    wide = Camera(f, f, float(c[0]), float(c[1]), int(size[0]), int(size[1]))
    rgb, _, _ = render(room, wide, pose)
    mx = (xy[..., 0] * f + c[0]).astype(np.float32)
    my = (xy[..., 1] * f + c[1]).astype(np.float32)
    out = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return cv2.cvtColor(out, cv2.COLOR_RGB2BGR)


def write_model(folder: Path, cameras: dict[int, ColmapCamera],
                images: list[tuple[int, int, str, Pose]], binary: bool) -> None:
    """COLMAP cameras + images files (text or binary), ``images`` as (image id, camera id,
    name, cam_from_world); image 1 gets three 2D points (to be skipped), the others none."""
    folder.mkdir(parents=True, exist_ok=True)
    points = [(10.5, 20.25, 7), (30.0, 40.0, -1), (1.0, 2.0, 3)]
    if binary:
        with open(folder / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", len(cameras)))
            for c in cameras.values():
                f.write(struct.pack("<IiQQ", c.camera_id, MODELS[c.model][0], c.width,
                                    c.height))
                f.write(struct.pack(f"<{len(c.params)}d", *c.params))
        with open(folder / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(images)))
            for iid, cid, name, pose in images:
                q = quat_wxyz_from_matrix(pose.R)
                f.write(struct.pack("<I7dI", iid, *q, *pose.t, cid))
                f.write(name.encode() + b"\0")
                pts = points if iid == 1 else []
                f.write(struct.pack("<Q", len(pts)))
                for x, y, pid in pts:
                    f.write(struct.pack("<ddq", x, y, pid))
        return
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    lines += [" ".join(map(str, [c.camera_id, c.model, c.width, c.height, *c.params]))
              for c in cameras.values()]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for iid, cid, name, pose in images:
        q = quat_wxyz_from_matrix(pose.R)
        lines.append(" ".join(map(repr, [iid, *map(float, q), *map(float, pose.t), cid]))
                     + f" {name}")
        lines.append(" ".join(f"{x} {y} {p}" for x, y, p in points) if iid == 1 else "")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")


def write_fake_colmap(root: Path, seed: int = 0, config: dict[str, Any] | None = None,
                      cameras: dict[int, ColmapCamera] | None = None,
                      assign: list[int] | None = None) -> FakeColmap:
    """The demo scene of ``config`` (default SCENE), the image folder and both models:
    ``root/sparse_txt`` (text) and ``root/sparse_bin`` (binary) hold the same model, view k
    taken by camera ``assign[k]`` of ``cameras`` (default CAMERAS, ASSIGN)."""
    config = SCENE if config is None else config
    cameras = CAMERAS if cameras is None else cameras
    assign = ASSIGN if assign is None else assign
    key = json.dumps(config, sort_keys=True)
    demo = root / "demo"
    make_demo_scene(demo, seed=seed, config=config)
    scene = read_scene(demo)
    images = root / "images"
    names, poses, rows = [], [], []
    for k, (im, cid) in enumerate(zip(scene.images, assign, strict=True)):
        cam = cameras[cid]
        ext = ".jpg" if k == len(assign) - 1 else ".png"
        name = f"{'left' if k % 2 else 'right'}/{im.split}_{k:02d}{ext}"
        path = images / name
        path.parent.mkdir(parents=True, exist_ok=True)
        img = (distorted_view(world(seed, key), cam, im.cam_from_world)
               if cam.distortion[0] != "none" else load_image(im.path))
        cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 98] if ext == ".jpg" else [])
        names.append(name)
        poses.append(im.cam_from_world)
        rows.append((k + 1, cid, name, im.cam_from_world))
    write_model(root / "sparse_txt", cameras, rows, binary=False)
    write_model(root / "sparse_bin", cameras, rows, binary=True)
    return FakeColmap(demo, scene.cloud_path, images, names, poses, seed, key)
