"""Realistic synthetic scenes: the demo room with a real scan's nuisances, exact ground truth.

The room, textures, renders and camera placement are ``core.datasets.synthetic``'s; what a real
capture
adds is layered on top, each a named knob of ``DEFAULT_CONFIG`` (0 turns it off):

- the cloud at scanner-like spacing (``point_spacing`` 2 cm) with range noise along the
  surface normal (``normal_noise_m``, Gaussian sd 8 mm);
- colour misregistration: every point takes the colour of the surface ``color_offset_m``
  (1 cm) away in one fixed direction, as a scanner's camera-laser calibration error gives;
- training poses written with an error (``train_rotation_deg`` 0.3 deg about a random axis,
  ``train_position_m`` 5 mm in a random direction) while their images are rendered at the
  true poses (real maps' training poses are never exact); query poses are written exactly
  (they are the ground truth);
- query photometry: exposure gain, white balance (per-channel gains), Gaussian blur, sensor
  noise and JPEG compression (queries are written as .jpg);
- query viewpoints away from the training ones (``query_offset`` 0.3-0.6 m from the nearest
  training camera, wider view-direction jitter ``query_yaw_sd_rad``).

``make_realistic_scene`` writes the scene format; the same seed and config give the same
scene. ``scanloc demo-scene SCENE --realistic`` calls it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.config import merge_config
from core.datasets.synthetic import DEFAULT_CONFIG as ROOM_CONFIG
from core.datasets.synthetic import check_config as check_room_config
from core.datasets.synthetic import make_cameras, make_cloud, make_world, render
from core.errors import InvalidInputError
from core.geometry import Camera, Pose
from core.io.scenes import image_record, write_scene

DEFAULT_CONFIG: dict[str, Any] = {
    "room": {"point_spacing": 0.02, "query_offset": [0.3, 0.6], "n_query": 30},
    "normal_noise_m": 0.008,       # cloud range noise along the normal, sd metres
    "color_offset_m": 0.01,        # colour sampled this far off, one fixed direction, metres
    "train_rotation_deg": 0.3,     # written training pose error: rotation, degrees
    "train_position_m": 0.005,     # ... and position, metres
    "query_yaw_sd_rad": 0.25,      # query view direction jitter (synthetic default 0.12)
    "exposure": [0.6, 1.4],        # query brightness gain range
    "white_balance": 0.12,         # per-channel gain 1 +- this
    "blur_sigma_px": [0.0, 1.2],   # Gaussian blur sd range, pixels
    "noise_sd": 3.0,               # sensor noise sd, grey levels
    "jpeg_quality": 85,            # queries written as JPEG at this quality (0 = PNG)
}


def _rotation(rng: np.random.Generator, deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))
    return np.asarray(R)


def perturb_pose(pose: Pose, rng: np.random.Generator, deg: float, metres: float) -> Pose:
    """``pose`` with its rotation off by ``deg`` (random axis) and its centre by ``metres``."""
    R = _rotation(rng, deg) @ pose.R
    d = rng.normal(size=3)
    c = pose.center + d / np.linalg.norm(d) * metres
    return Pose(R, -R @ c)


def photometric(rgb: np.ndarray, rng: np.random.Generator, cfg: Mapping[str, Any]) -> np.ndarray:
    """Exposure, white balance, blur and sensor noise on an RGB uint8 image."""
    img: np.ndarray = rgb.astype(np.float32)
    lo, hi = (float(x) for x in cfg["exposure"])
    wb = 1.0 + rng.uniform(-1, 1, 3) * float(cfg["white_balance"])
    img = img * (np.float32(rng.uniform(lo, hi)) * wb.astype(np.float32))
    b_lo, b_hi = (float(x) for x in cfg["blur_sigma_px"])
    sigma = rng.uniform(b_lo, b_hi)
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img += rng.normal(0, float(cfg["noise_sd"]), img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _check(cfg: Mapping[str, Any]) -> None:
    for key in ("normal_noise_m", "color_offset_m", "train_rotation_deg", "train_position_m",
                "query_yaw_sd_rad", "white_balance", "noise_sd"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v < 10:
            raise InvalidInputError(f"realistic.{key} must be a number in [0, 10), got {v!r}")
    q = cfg["jpeg_quality"]
    if isinstance(q, bool) or not isinstance(q, int) or not 0 <= q <= 100:
        raise InvalidInputError(f"realistic.jpeg_quality must be an integer in [0, 100], got {q!r}")


def make_realistic_scene(dst: Path, seed: int = 0, config: Mapping[str, Any] | None = None
                         ) -> None:
    """Write a realistic synthetic scene (module docstring) to ``dst``.

    ``config`` overrides DEFAULT_CONFIG (``room`` overrides core.datasets.synthetic's
    DEFAULT_CONFIG);
    unknown keys raise InvalidInputError. ``cameras.json`` holds the written (perturbed)
    training poses and the exact query poses.
    """
    defaults = DEFAULT_CONFIG | {"room": merge_config(ROOM_CONFIG, DEFAULT_CONFIG["room"])}
    cfg = merge_config(defaults, config, "realistic")
    _check(cfg)
    room = cfg["room"]
    check_room_config(room)
    dst = Path(dst)
    rng = np.random.default_rng([seed, 7])
    world = make_world(seed, room)
    w, h = (int(x) for x in room["image_size"])
    f = float(room["focal"])
    cam = Camera(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    trains, queries = make_cameras(world, cam, room, seed,
                                   query_yaw_sd=float(cfg["query_yaw_sd_rad"]))
    (dst / "images").mkdir(parents=True, exist_ok=True)
    records: list[dict[str, object]] = []
    quality = int(cfg["jpeg_quality"])
    for split, poses in (("train", trains), ("query", queries)):
        for i, pose in enumerate(poses):
            rgb, _, _ = render(world, cam, pose)
            if split == "query":
                rgb = photometric(rgb, rng, cfg)
                name = f"images/{split}_{i:04d}." + ("jpg" if quality else "png")
                params = [cv2.IMWRITE_JPEG_QUALITY, quality] if quality else []
                written = pose
            else:
                name, params = f"images/{split}_{i:04d}.png", []
                written = perturb_pose(pose, rng, float(cfg["train_rotation_deg"]),
                                       float(cfg["train_position_m"]))
            if not cv2.imwrite(str(dst / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
                raise InvalidInputError(f"cannot write {dst / name}")
            records.append(image_record(name, split, cam, written))
    offset = rng.normal(size=3)
    offset *= float(cfg["color_offset_m"]) / np.linalg.norm(offset)
    cloud = make_cloud(world, float(room["point_spacing"]), normal_noise_m=float(
        cfg["normal_noise_m"]), color_offset=offset, rng=rng)
    write_scene(dst, cloud, records)
