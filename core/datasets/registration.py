"""Colour-to-depth registration of Kinect RGB-D frames (7-Scenes).

Colour and depth are not registered. The colour camera is modelled as a pinhole
(fx, fy, cx, cy) rigidly mounted beside the depth camera: ``x_colour = R x_depth + t``
(``rotation`` the rotation vector of R, radians; ``t = (tx, ty, tz)`` metres; depth camera
axes). A depth pixel (u, v) at depth z is the point ``z ((u - 320) / 585, (v - 240) / 585, 1)``
of the depth camera, which lands at ``(fx X / Z + cx, fy Y / Z + cy)`` of its colour-camera
coordinates (X, Y, Z). ``measure_color_registration`` fits these parameters by aligning depth
discontinuities with colour-image edges (truncated chamfer distance to Canny edges): a coarse
grid over (cx, cy), Nelder-Mead over the pinhole and (tx, ty), then over all nine parameters.

Measured on redkitchen (36 frames, 0-699 every 20th; held out: the 32 frames 10-692 every
22nd): the rigid model fits fx = fy = 530.0, cx = 317.9, cy = 234.8 px, t = (-2.4, +0.4, +1.0)
cm, rotation (-0.19, +0.20, +0.43) deg about the depth camera's x, y, z axes (z: a roll about
the optical axis), held-out edge distance 1.96 px. The translation-only model (R = I, tz = 0:
fx = fy = 526.2, cx = 321.9, cy = 235.7 px, (tx, ty) = (-2.9, +0.8) cm) leaves 2.14 px: it
cannot express the roll, which moves the image corners by ~2.5 px. The roll is stable across
frame sets (0.43-0.47 deg fitted on 16 frames of 0-549 or of 150-699, both 1.97 px held out);
pitch and yaw trade against the principal point (0.1 deg of yaw moves the image like ~0.9 px
of cx) and tz against the focal length, so those come out within ~0.4 deg and ~1 cm of each
other from set to set: the fit pins down their combination (the pixel mapping), weakly the
parts (only the image's perspective separates them). The parallax-free model of the
dataset's README (t = 0, R = I) and the other fits, measured: docs/decisions/0019.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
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
    """Colour camera in the depth camera's frame: pinhole (px), translation (tx, ty, tz)
    metres and ``rotation`` (rotation vector, radians) with ``x_colour = R x_depth + t``."""

    fx: float
    fy: float
    cx: float
    cy: float
    tx: float = 0.0
    ty: float = 0.0
    tz: float = 0.0
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def R(self) -> np.ndarray:
        """(3, 3) colour_from_depth rotation."""
        return cv2.Rodrigues(np.asarray(self.rotation, np.float64).reshape(3, 1))[0]

    @property
    def t(self) -> np.ndarray:
        """(3,) metres: the depth camera's origin in colour-camera coordinates."""
        return np.array([self.tx, self.ty, self.tz], np.float64)

    @property
    def rigid(self) -> bool:
        """Whether the model has a rotation or tz (beyond the translation-only model)."""
        return self.tz != 0.0 or any(r != 0.0 for r in self.rotation)

    def camera(self, width: int = WIDTH, height: int = HEIGHT) -> Camera:
        return Camera(self.fx, self.fy, self.cx, self.cy, width, height)

    def color_pose(self, depth_pose: Pose) -> Pose:
        """cam_from_world of the colour camera from the depth camera's."""
        R = self.R
        return Pose(R @ depth_pose.R, R @ depth_pose.t + self.t)

    def depth_pose(self, color_pose: Pose) -> Pose:
        """cam_from_world of the depth camera from the colour camera's (color_pose inverse)."""
        R = self.R
        return Pose(R.T @ color_pose.R, R.T @ (color_pose.t - self.t))

    def map_rays(self, xn: np.ndarray, yn: np.ndarray, z: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised depth rays (xn, yn) at depth z m (same shapes, z > 0) -> colour pixels
        (u_c, v_c), in the inputs' float dtype. Points behind the colour camera give NaN."""
        dt = np.result_type(xn, yn, z)
        if not self.rigid:  # the translation-only model, as written before rotations
            return (self.fx * (xn + dt.type(self.tx) / z) + self.cx,
                    self.fy * (yn + dt.type(self.ty) / z) + self.cy)
        R, t = self.R.astype(dt), self.t.astype(dt)
        X, Y = xn * z, yn * z
        xc = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * z + t[0]
        yc = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * z + t[1]
        zc = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * z + t[2]
        zc = np.where(zc > 0, zc, dt.type(np.nan))
        return self.fx * xc / zc + self.cx, self.fy * yc / zc + self.cy

    def color_pixels(self, u: np.ndarray, v: np.ndarray, z: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Depth pixels (u, v) px at depth z m (same shapes) -> colour pixels (u_c, v_c)."""
        return self.map_rays((u - DEPTH_CX) / DEPTH_F, (v - DEPTH_CY) / DEPTH_F, z)


#: Measured on redkitchen (see module docstring); used when measurement is off or fails.
DEFAULT_REGISTRATION = ColorRegistration(530.05, 530.05, 317.86, 234.82, -0.0238, 0.0041, 0.0101,
                                         (-0.003336, 0.003546, 0.007521))
#: The translation-only model fitted on the same frames (R = I, tz = 0).
DEFAULT_REGISTRATION_TRANSLATION = ColorRegistration(526.2, 526.2, 321.9, 235.7, -0.029, 0.008)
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


def _nelder_mead(cost: Callable[[np.ndarray], float], start: np.ndarray, steps: np.ndarray
                 ) -> tuple[np.ndarray, float]:
    """(minimiser, its cost) from ``start`` with an initial simplex of ``steps``."""
    simplex = np.vstack([start, start + np.diag(steps)])
    res = minimize(cost, start, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": 0.02, "fatol": 1e-5,
                            "maxiter": 4000})
    return np.asarray(res.x), float(res.fun)


def measure_color_registration(frames: Iterable[tuple[np.ndarray, np.ndarray]],
                               baseline: bool = True, rigid: bool = True
                               ) -> tuple[ColorRegistration, float]:
    """Fit the colour registration on ``frames``; returns (registration, mean edge px).

    ``frames``: (colour (480, 640, 3) uint8 BGR, depth (480, 640) metres, 0 = invalid)
    pairs, e.g. from ``sevenscenes.read_frame`` (an iterator is consumed one frame at a time).
    ``baseline`` False: the parallax-free pinhole (t = 0, R = I); else the pinhole with
    (tx, ty), then with ``rigid`` the full transform (rotation, tz) from there. Raises
    InvalidInputError on other shapes or if the frames have too few depth discontinuities
    (< 500).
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

    # q: f, cx, cy px; tx, ty, tz cm; rotation vector in 0.1 deg (steps of similar effect)
    def unpack(q: np.ndarray) -> ColorRegistration:
        p = np.r_[q, np.zeros(9 - len(q))]  # the parameters a shorter fit leaves at 0
        f, cx, cy, tx, ty, tz = p[:6].tolist()
        rx, ry, rz = np.radians(p[6:] / 10.0).tolist()
        return ColorRegistration(f, f, cx, cy, tx / 100.0, ty / 100.0, tz / 100.0, (rx, ry, rz))

    def cost(q: np.ndarray) -> float:
        # plausible bounds: f 490-560 px, centre within 30 px, translation within 6 cm,
        # rotation within 3 deg per axis
        if abs(q[0] - 525) > 35 or abs(q[1] - 320) > 30 or abs(q[2] - 240) > 30 or (
                np.any(np.abs(q[3:6]) > 6)) or np.any(np.abs(q[6:9]) > 30):
            return 1e9
        return _edge_cost(unpack(q), data)

    n = 5 if baseline else 3
    q, c = _nelder_mead(cost, np.array([f0, cx0, cy0, 0.0, 0.0][:n]),
                        np.array([5.0, 3.0, 3.0, -2.0, -2.0][:n]))
    if baseline and rigid:
        q, c = _nelder_mead(cost, np.r_[q, np.zeros(4)],
                            np.array([2.0, 1.5, 1.5, 0.5, 0.5, 1.0, 2.0, 2.0, 2.0]))
    return unpack(q), c
