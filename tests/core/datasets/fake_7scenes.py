"""A small 7-Scenes-like RGB-D sequence rendered from the synthetic room (exact depth), for the
importer tests that must run without ../shared: frame-NNNNNN.{color.jpg,depth.png,pose.txt}
with the Kinect's depth intrinsics and a colour camera offset by DEFAULT_REGISTRATION.
``write_official_layout`` rearranges such a flat folder (or the real redkitchen frames) into
7-Scenes as distributed: seq-XX/ folders of .color.png frames numbered from 0, with
TrainSplit.txt / TestSplit.txt."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from core.datasets.registration import DEFAULT_REGISTRATION
from core.datasets.sevenscenes import DEPTH_CX, DEPTH_CY, DEPTH_F
from core.datasets.synthetic import DEFAULT_CONFIG, make_cameras, make_world, render
from core.geometry import Camera, Pose

ROOM = DEFAULT_CONFIG | {"n_train": 10, "n_query": 2, "query_offset": [0.05, 0.15]}


def write_fake_7scenes(dst: Path, seed: int = 0,
                       drift: Callable[[int, Pose], Pose] | None = None) -> list[Pose]:
    """Write frames 0..11 (10 along the loop, then 2 near it) to ``dst``; returns the true depth
    poses (cam_from_world). ``drift(frame, true pose)``: the pose written to its pose.txt
    (images are always rendered at the truth)."""
    dst.mkdir(parents=True, exist_ok=True)
    world = make_world(seed, ROOM)
    depth_cam = Camera(DEPTH_F, DEPTH_F, DEPTH_CX, DEPTH_CY, 640, 480)
    trains, queries = make_cameras(world, depth_cam, ROOM, seed)
    poses = trains + queries
    for n, pose in enumerate(poses):
        _, z, _ = render(world, depth_cam, pose)
        mm = np.where(np.isfinite(z), np.rint(z * 1000.0), 0).astype(np.uint16)
        reg = DEFAULT_REGISTRATION
        rgb, _, _ = render(world, reg.camera(), reg.color_pose(pose))
        stem = dst / f"frame-{n:06d}"
        cv2.imwrite(f"{stem}.color.jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(f"{stem}.depth.png", mm)
        written = drift(n, pose) if drift is not None else pose
        np.savetxt(f"{stem}.pose.txt", written.inverse_matrix())
    return poses


def write_official_layout(flat: Path, dst: Path, train: dict[str, list[int]],
                          test: dict[str, list[int]]) -> dict[tuple[str, int], int]:
    """Copy frames of the flat folder ``flat`` into ``dst`` as 7-Scenes is distributed:
    ``train`` / ``test`` map a sequence folder (``seq-01``) to the flat frame numbers it holds,
    renumbered 0, 1, ... in that order; colour is re-encoded as PNG (the same decoded pixels),
    depth and pose files are copied, and TrainSplit.txt / TestSplit.txt name the sequences
    (``sequence1``). Returns (sequence, new number) -> flat frame number."""
    where: dict[tuple[str, int], int] = {}
    for split, seqs in (("TrainSplit.txt", train), ("TestSplit.txt", test)):
        lines = []
        for seq, frames in seqs.items():
            (dst / seq).mkdir(parents=True, exist_ok=True)
            lines.append(f"sequence{int(seq.split('-')[1])}")
            for k, n in enumerate(frames):
                src, out = flat / f"frame-{n:06d}", dst / seq / f"frame-{k:06d}"
                bgr = cv2.imread(f"{src}.color.jpg", cv2.IMREAD_COLOR)
                assert bgr is not None, src
                cv2.imwrite(f"{out}.color.png", bgr)
                shutil.copyfile(f"{src}.depth.png", f"{out}.depth.png")
                shutil.copyfile(f"{src}.pose.txt", f"{out}.pose.txt")
                where[(seq, k)] = n
        (dst / split).write_text("\n".join(lines) + "\n")
    return where
