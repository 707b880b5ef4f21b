"""A tiny TUM RGB-D-like sequence rendered from the synthetic room (exact depth), for the TUM
importer tests: rgb.txt, depth.txt, groundtruth.txt with jittered timestamps, rgb/*.png and
depth/*.png (uint16, 5000 per metre) from a freiburg-3 pinhole camera, colour and depth
registered (the same camera), as TUM's are.

Each of the 12 frames (10 along the loop, then 2 near it; 0.5 s apart) has its rgb stamp
jittered by up to 3 ms and its depth stamp up to 12 ms from that; frame 3 has a second, farther
depth stamp. The ground truth has two samples around each rgb stamp (2-9 ms before and after)
on a constant-velocity path (0.5 m/s, 0.5 rad/s) through the true pose, so only interpolation
at the rgb stamp gives the truth (the nearest sample is millimetres off); quaternion signs
alternate. Two more rgb frames are not associated: one has no depth within 0.02 s, the other
no ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from core.datasets.synthetic import DEFAULT_CONFIG, make_cameras, make_world, render
from core.geometry import Camera, Pose

ROOM = DEFAULT_CONFIG | {"n_train": 10, "n_query": 2, "query_offset": [0.05, 0.15]}
FR3 = Camera(535.4, 539.2, 320.1, 247.6, 640, 480)
T0 = 1305031102.0  # seconds, UNIX time as in TUM's files


@dataclass(frozen=True)
class FakeTum:
    """The sequence folder, the true cam_from_world and rgb / depth stamps (s) of its 12
    associated frames, and the rgb stamps of the two frames that must not be associated."""

    root: Path
    poses: list[Pose]
    t_rgb: list[float]
    t_depth: list[float]
    no_depth: float
    no_pose: float


def _tum_line(t: float, pose: Pose, flip: bool) -> str:
    """TUM's groundtruth line: the camera centre and world_from_cam quaternion (qx qy qz qw)."""
    q = Rotation.from_matrix(pose.R.T).as_quat()
    q = -q if flip else q
    return f"{t:.9f} " + " ".join(f"{x:.12f}" for x in (*pose.center, *q))


def _moved(pose: Pose, v: np.ndarray, w: np.ndarray, dt: float) -> Pose:
    """The pose dt seconds later moving at v m/s (world) and turning at w rad/s (camera)."""
    R_wc = pose.R.T @ Rotation.from_rotvec(w * dt).as_matrix()
    c = pose.center + v * dt
    return Pose(R_wc.T, -R_wc.T @ c)


def write_fake_tum(parent: Path, seed: int = 0,
                   name: str = "rgbd_dataset_freiburg3_fake") -> FakeTum:
    root = parent / name
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    rng = np.random.default_rng([seed, 13])
    world = make_world(seed, ROOM)
    trains, queries = make_cameras(world, FR3, ROOM, seed)
    poses = trains + queries
    rgb_lines, depth_lines, gt_lines = ["# color images", "# timestamp filename"], [
        "# depth maps", "# timestamp filename"], ["# ground truth trajectory",
                                                  "# timestamp tx ty tz qx qy qz qw"]
    t_rgb, t_depth = [], []

    def write_frame(t: float, td: list[float], rgb: np.ndarray, z: np.ndarray) -> None:
        cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        raw = np.where(np.isfinite(z), np.rint(z * 5000.0), 0).astype(np.uint16)
        for d in td:
            cv2.imwrite(str(root / f"depth/{d:.6f}.png"), raw)
            depth_lines.append(f"{d:.6f} depth/{d:.6f}.png")

    for k, pose in enumerate(poses):
        t = float(f"{T0 + 0.5 * k + rng.uniform(-0.003, 0.003):.6f}")
        d = float(f"{t + rng.uniform(-0.012, 0.012):.6f}")
        rgb, z, _ = render(world, FR3, pose)
        write_frame(t, [d, t - 0.019 if d > t else t + 0.019] if k == 3 else [d], rgb, z)
        v, w = rng.normal(size=3), rng.normal(size=3)
        v, w = 0.5 * v / np.linalg.norm(v), 0.5 * w / np.linalg.norm(w)
        a, b = rng.uniform(0.002, 0.009, 2)
        gt_lines += [_tum_line(t - a, _moved(pose, v, w, -a), k % 2 == 1),
                     _tum_line(t + b, _moved(pose, v, w, b), False)]
        t_rgb.append(t)
        t_depth.append(d)
    rgb, z, _ = render(world, FR3, poses[0])
    no_depth, no_pose = T0 + 6.0, T0 + 6.5
    write_frame(no_depth, [no_depth + 0.05], rgb, z)  # depth 50 ms away: not associated
    write_frame(no_pose, [no_pose + 0.001], rgb, z)
    gt_lines.append(_tum_line(no_pose + 0.03, poses[0], False))  # ground truth 30 ms away
    for file, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines),
                        ("groundtruth.txt", gt_lines)):
        (root / file).write_text("\n".join(lines) + "\n")
    return FakeTum(root, poses, t_rgb, t_depth, no_depth, no_pose)
