"""Frames, cameras and poses.

Convention everywhere: ``cam_from_world`` maps a world point X (metres) to camera
coordinates x_cam = R @ X + t with OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InvalidInputError


def check_array(name: str, a: object, shape: tuple[int | None, ...],
                finite: bool = True) -> np.ndarray:
    """Return ``a`` as a float64 array of the given shape (None = any size), or raise."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, arr.shape, strict=True)):
        raise InvalidInputError(f"{name} must have shape {shape}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite")
    return arr


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to a 3x3 matrix, via SVD with det = +1."""
    R = check_array("R", R, (3, 3))
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix."""
    R = project_to_so3(R)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    return -qa if qa[0] < 0 else qa


def matrix_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    w, x, y, z = check_array("q", q, (4,)) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels; pixel centres at integer coordinates (OpenCV)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals):
            raise InvalidInputError("camera intrinsics must be finite")
        if self.fx <= 0 or self.fy <= 0:
            raise InvalidInputError("focal lengths fx, fy must be positive")
        if self.width <= 0 or self.height <= 0:
            raise InvalidInputError("image width and height must be positive")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> Camera:
        K = check_array("K", K, (3, 3))
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                   int(width), int(height))


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``cam_from_world``: x_cam = R @ x_world + t (metres)."""

    R: np.ndarray  # (3, 3) rotation
    t: np.ndarray  # (3,) translation, metres

    @classmethod
    def from_Rt(cls, R: object, t: object) -> Pose:
        return cls(check_array("R", R, (3, 3)), check_array("t", t, (3,)))

    @classmethod
    def from_world_from_cam(cls, T: np.ndarray) -> Pose:
        """From a 4x4 camera-to-world matrix (e.g. 7-Scenes pose.txt)."""
        T = check_array("T", T, (4, 4))
        R_wc = T[:3, :3]
        R = R_wc.T
        return cls(R, -R @ T[:3, 3])

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, metres (exact also for a slightly
        non-orthonormal R, as in raw ground truth: solves R c = -t)."""
        return -np.linalg.solve(self.R, self.t)

    @property
    def quat_wxyz(self) -> np.ndarray:
        return quat_wxyz_from_matrix(self.R)

    def inverse_matrix(self) -> np.ndarray:
        """(4, 4) world_from_cam."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = self.center
        return T

    def matrix(self) -> np.ndarray:
        """(4, 4) cam_from_world."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def transform(self, X: np.ndarray) -> np.ndarray:
        """World points (N, 3) to camera coordinates (N, 3)."""
        return np.asarray(X) @ self.R.T + self.t

    def orthonormalized(self) -> Pose:
        """Same pose with R projected to SO(3) (camera centre kept)."""
        R = project_to_so3(self.R)
        return Pose(R, -R @ self.center)


def project(K: np.ndarray, pose: Pose, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) -> pixels (N, 2) and depths (N,) in metres."""
    Xc = pose.transform(X)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z
