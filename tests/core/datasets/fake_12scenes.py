"""A small 12-Scenes scene folder rendered from the synthetic room of fake_7scenes (exact
depth), laid out as 12-Scenes is distributed: ``BUILDING/SCENE/`` with ``info.txt``,
``split.txt`` and ``data/frame-XXXXXX.{color.jpg,depth.png,pose.txt}``.

The cameras are 12-Scenes' at half size: colour 648x484 (its 1296x968 calibration halved),
depth 320x240 registered to it (same pose, the colour calibration scaled per axis to the
depth size, as m_calibrationDepthIntrinsic 572 / 320 / 240 is). Frames 0-3 (sequence0, the
test sequence) are near the training loop, frames 4-13 (sequence1) along it. The pose files
of ``invalid`` frames hold MSVC's ``-1.#INF`` (their images are still rendered); the pose of
``scaled`` is written with its rotation 1e-4 too large (as raw ground truth can be).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.datasets.synthetic import make_cameras, make_world, render
from core.geometry import Camera, Pose
from tests.core.datasets.fake_7scenes import ROOM

COLOR = Camera(579.15, 576.765, 324.5, 241.75, 648, 484)
DEPTH = Camera(286.0, 286.0, 160.0, 120.0, 320, 240)
ROOM12 = ROOM | {"n_query": 4}
N_TEST = 4


def _row(M: np.ndarray) -> str:
    return " ".join(f"{x:g}" for x in M.ravel()) + " "


def info_text(color: Camera = COLOR, depth: Camera = DEPTH, n_frames: int = 14) -> str:
    """info.txt in 12-Scenes' (BundleFusion's) format and line order."""
    Kc, Kd = np.eye(4), np.eye(4)
    Kc[:3, :3], Kd[:3, :3] = color.K, depth.K
    return (f"m_versionNumber = 4\nm_sensorName = StructureSensor\n"
            f"m_colorWidth = {color.width}\nm_colorHeight = {color.height}\n"
            f"m_depthWidth = {depth.width}\nm_depthHeight = {depth.height}\n"
            f"m_depthShift = 1000\n"
            f"m_calibrationColorIntrinsic = {_row(Kc)}\n"
            f"m_calibrationColorExtrinsic = 1 0 0 -0 0 1 0 -0 0 0 1 -0 0 0 0 1 \n"
            f"m_calibrationDepthIntrinsic = {_row(Kd)}\n"
            f"m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1 \n"
            f"m_frames.size = {n_frames}\n")


@dataclass(frozen=True)
class Fake12:
    """The scene folder, the true cam_from_world of each frame (index = frame number), the
    frames with an invalid pose file and the one written with a scaled rotation."""

    root: Path
    poses: list[Pose]
    invalid: tuple[int, ...]
    scaled: int


def write_fake_12scenes(parent: Path, seed: int = 0, invalid: tuple[int, ...] = (2, 7),
                        scaled: int = 5, scene: str = "apt1/kitchen") -> Fake12:
    root = parent / scene
    data = root / "data"
    data.mkdir(parents=True, exist_ok=True)
    world = make_world(seed, ROOM12)
    trains, queries = make_cameras(world, COLOR, ROOM12, seed)
    poses = queries + trains  # sequence0 (test) first, as in 12-Scenes
    for n, pose in enumerate(poses):
        stem = data / f"frame-{n:06d}"
        rgb, _, _ = render(world, COLOR, pose)
        cv2.imwrite(f"{stem}.color.jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        _, z, _ = render(world, DEPTH, pose)
        cv2.imwrite(f"{stem}.depth.png",
                    np.where(np.isfinite(z), np.rint(z * 1000.0), 0).astype(np.uint16))
        T = pose.inverse_matrix()
        if n == scaled:
            T[:3, :3] *= 1.0001
        text = "\n".join(" ".join(f"{x:.9f}" for x in row) for row in T) + "\n"
        if n in invalid:
            text = "\n".join(["-1.#INF -1.#INF -1.#INF -1.#INF"] * 4) + "\n"
        Path(f"{stem}.pose.txt").write_text(text)
    (root / "info.txt").write_text(info_text(n_frames=len(poses)))
    (root / "split.txt").write_text(
        f"sequence0 [frames={N_TEST}]  [start=0 ; end={N_TEST - 1}]\n"
        f"sequence1 [frames={len(trains)}]  [start={N_TEST} ; end={len(poses) - 1}]\n")
    return Fake12(root, poses, tuple(invalid), scaled)
