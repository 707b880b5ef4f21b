"""Colour-to-depth registration of Kinect RGB-D frames (7-Scenes).

Colour and depth are not registered. The colour camera is modelled as a pinhole
(fx, fy, cx, cy) with the depth camera's orientation and its centre displaced by a small
baseline: ``x_colour = x_depth + (tx, ty, 0)`` (metres, depth camera axes). A depth pixel
(u, v) at depth z therefore lands at ``u_c = fx * ((u - 320) / 585 + tx / z) + cx`` (same for
v with fy, cy, ty) in the colour image. ``measure_color_registration`` fits these parameters
by aligning depth discontinuities with colour-image edges (truncated chamfer distance to
Canny edges, coarse grid over (cx, cy) then Nelder-Mead over all parameters).

Measured on redkitchen (36 frames, 0-699 every 20th): fx = fy = 526.2, cx = 321.9,
cy = 235.7 px, (tx, ty) = (-2.9, +0.8) cm, mean edge distance 2.24 px. A parallax-free
model (baseline fixed to 0, the README's model) fits best at f = 530.0, cx = 311.9,
cy = 238.6 px with 2.42 px (README figure 525 / 315.5 / 237.3: 2.70 px); its best cx drifts
from 308 px for edges at 1 m to 316 px at 3 m, which is the ~3 cm Kinect IR-RGB baseline.
Held-out frames confirm it (2.37 vs 2.55 px, 2.13 vs 2.30 px), and so does multi-view
colour consistency of the fused cloud (mean grey std per 2 cm voxel, 55 frames): baseline
12.53, README 12.75, no-baseline fit 13.01, naive 525/320/240 13.33.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import minimize

from core.errors import InvalidInputError
from core.geometry import Camera, Pose

DEPTH_F, DEPTH_CX, DEPTH_CY = 585.0, 320.0, 240.0
WIDTH, HEIGHT = 640, 480


@dataclass(frozen=True)
class ColorRegistration:
    """Colour camera in the depth camera's frame: pinhole (px) plus baseline (tx, ty) metres."""

    fx: float
    fy: float
    cx: float
    cy: float
    tx: float = 0.0
    ty: float = 0.0

    def camera(self, width: int = WIDTH, height: int = HEIGHT) -> Camera:
        return Camera(self.fx, self.fy, self.cx, self.cy, width, height)

    def color_pose(self, depth_pose: Pose) -> Pose:
        """cam_from_world of the colour camera from the depth camera's."""
        return Pose(depth_pose.R, depth_pose.t + np.array([self.tx, self.ty, 0.0]))

    def color_pixels(self, u: np.ndarray, v: np.ndarray, z: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Depth pixels (u, v) px at depth z m (same shapes) -> colour pixels (u_c, v_c)."""
        uc = self.fx * ((u - DEPTH_CX) / DEPTH_F + self.tx / z) + self.cx
        vc = self.fy * ((v - DEPTH_CY) / DEPTH_F + self.ty / z) + self.cy
        return uc, vc


#: Measured on redkitchen (see module docstring); used when measurement is off or fails.
DEFAULT_REGISTRATION = ColorRegistration(526.2, 526.2, 321.9, 235.7, -0.029, 0.008)
#: The same data fitted without baseline (parallax-free colour camera).
DEFAULT_REGISTRATION_NO_BASELINE = ColorRegistration(530.0, 530.0, 311.9, 238.6)


def _depth_edges(z: np.ndarray) -> np.ndarray:
    """Foreground side of depth discontinuities: (M, 3) rows (u px, v px, z m)."""
    out = []
    for dy, dx in ((0, 1), (1, 0)):
        a, b = z[: HEIGHT - dy, : WIDTH - dx], z[dy:, dx:]
        ok = (a > 0) & (b > 0)
        jump = ok & (np.abs(a - b) > np.maximum(0.1, 0.1 * np.minimum(a, b)))
        for side, near, (oy, ox) in ((jump & (a < b), a, (0, 0)), (jump & (b < a), b, (dy, dx))):
            ys, xs = np.nonzero(side)
            out.append(np.c_[xs + ox, ys + oy, near[side]])
    return np.concatenate(out).astype(np.float64)


def _edge_cost(reg: ColorRegistration, data: list[tuple[np.ndarray, np.ndarray]],
               trunc: float = 6.0) -> float:
    """Mean truncated distance (px) from registered depth edges to the nearest colour edge."""
    total, count = 0.0, 0
    for dist, e in data:
        uc, vc = reg.color_pixels(e[:, 0], e[:, 1], e[:, 2])
        m = (uc >= 0) & (uc < WIDTH - 1) & (vc >= 0) & (vc < HEIGHT - 1)
        k = int(m.sum())
        if k == 0:
            continue
        maps = np.zeros((2, -(-k // 1024) * 1024), np.float32)  # cv2 maps: < 32767 per side
        maps[0, :k], maps[1, :k] = uc[m], vc[m]
        val = cv2.remap(dist, maps[0].reshape(-1, 1024), maps[1].reshape(-1, 1024),
                        cv2.INTER_LINEAR).ravel()[:k]
        total += float(np.minimum(val, trunc).sum())
        count += k
    return total / count if count else float("inf")


def measure_color_registration(frames: Iterable[tuple[np.ndarray, np.ndarray]],
                               baseline: bool = True) -> tuple[ColorRegistration, float]:
    """Fit the colour registration on ``frames``; returns (registration, mean edge px).

    ``frames``: (colour (480, 640, 3) uint8 BGR, depth (480, 640) metres, 0 = invalid)
    pairs, e.g. from ``sevenscenes.read_frame`` (an iterator is consumed one frame at a time).
    Raises InvalidInputError on other shapes or if the frames have too few depth
    discontinuities (< 500).
    """
    data = []
    for color, z in frames:
        if color.shape != (HEIGHT, WIDTH, 3) or z.shape != (HEIGHT, WIDTH):
            raise InvalidInputError(f"frames must be colour ({HEIGHT}, {WIDTH}, 3) and depth "
                                    f"({HEIGHT}, {WIDTH}), got {color.shape} and {z.shape}")
        grey = cv2.GaussianBlur(cv2.cvtColor(color, cv2.COLOR_BGR2GRAY), (5, 5), 1.0)
        edges = cv2.Canny(grey, 30, 90)
        data.append((cv2.distanceTransform(255 - edges, cv2.DIST_L2, 5), _depth_edges(z)))
    if sum(len(e) for _, e in data) < 500:
        raise InvalidInputError("too few depth discontinuities to measure colour registration")
    f0 = 525.0
    grid = [(_edge_cost(ColorRegistration(f0, f0, cx, cy), data), cx, cy)
            for cx in np.arange(306.0, 334.1, 2.0) for cy in np.arange(226.0, 254.1, 2.0)]
    _, cx0, cy0 = min(grid)

    def unpack(q: np.ndarray) -> ColorRegistration:
        tx, ty = (q[3] / 100.0, q[4] / 100.0) if baseline else (0.0, 0.0)
        return ColorRegistration(float(q[0]), float(q[0]), float(q[1]), float(q[2]), tx, ty)

    def cost(q: np.ndarray) -> float:
        # plausible bounds: f 490-560 px, centre within 30 px, baseline within 6 cm
        if abs(q[0] - 525) > 35 or abs(q[1] - 320) > 30 or abs(q[2] - 240) > 30 or (
                baseline and max(abs(q[3]), abs(q[4])) > 6):
            return 1e9
        return _edge_cost(unpack(q), data)

    start = np.array([f0, cx0, cy0, 0.0, 0.0][: 5 if baseline else 3])
    simplex = np.vstack([start, start + np.diag([5.0, 3.0, 3.0, -2.0, -2.0][: len(start)])])
    res = minimize(cost, start, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": 0.02, "fatol": 1e-5,
                            "maxiter": 2000})
    return unpack(res.x), float(res.fun)
