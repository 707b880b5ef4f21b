"""Frames, cameras, poses and the pinhole projection.

Convention everywhere: ``cam_from_world`` maps a world point X (metres) to camera
coordinates x_cam = R @ X + t with OpenCV camera axes (x right, y down, z forward).

Projection (the one copy every module uses): a camera point (x, y, z) is *in front* when
z > MIN_DEPTH and then lands at pixel (fx x / z + cx, fy y / z + cy); a point not in front
has no pixel, its uv is NaN (so it fails every in-image or error test). ``to_camera`` /
``to_world`` change frames, ``project_points`` projects camera points, ``project`` world
points under one pose, ``project_hypotheses`` world points under M poses at once (MLESAC).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InvalidInputError

MIN_DEPTH = 1e-6  # metres; a camera point with z <= MIN_DEPTH is not in front of the camera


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
        """World points (N, 3) to camera coordinates (N, 3) (``to_camera``)."""
        return to_camera(self.R, self.t, X)

    def orthonormalized(self) -> Pose:
        """Same pose with R projected to SO(3) (camera centre kept)."""
        R = project_to_so3(self.R)
        return Pose(R, -R @ self.center)


def view_distance(pose: Pose, centers: np.ndarray, axes: np.ndarray,
                  angle_weight_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """How far the camera of ``pose`` is from cameras with ``centers`` (N, 3) m and unit optical
    ``axes`` (N, 3), world frame: (distance (N,) = centre distance in m + ``angle_weight_m`` m
    per radian between the optical axes, that angle (N,) rad)."""
    ang = np.arccos(np.clip(axes @ pose.R[2], -1.0, 1.0))
    return np.linalg.norm(centers - pose.center, axis=1) + angle_weight_m * ang, ang


def to_camera(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """World points X (N, 3) m -> camera points (N, 3) m: ``R X + t`` row-wise, R (3, 3), t (3,)."""
    return np.asarray(X) @ R.T + t


def to_world(R: np.ndarray, t: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    """Camera points Xc (N, 3) m -> world points (N, 3) m: ``R^T (Xc - t)`` row-wise (the
    inverse of ``to_camera``; exact for an orthonormal R)."""
    return (np.asarray(Xc) - t) @ R


def project_points(camera: Camera | np.ndarray, Xc: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinhole projection of camera points Xc (N, 3) m; ``camera`` a Camera or its K (3, 3).

    Returns ``(uv, z, in_front)``: pixels uv (N, 2) = (fx x / z + cx, fy y / z + cy), depths
    z (N,) m (a view of Xc), in_front (N,) bool = z > MIN_DEPTH. Rows not in front have
    uv = NaN (no pixel)."""
    if isinstance(camera, Camera):
        f, c = (camera.fx, camera.fy), (camera.cx, camera.cy)
    else:
        f, c = (camera[0, 0], camera[1, 1]), (camera[0, 2], camera[1, 2])
    Xc = np.asarray(Xc)
    z = Xc[:, 2]
    in_front = z > MIN_DEPTH
    zs = np.where(in_front, z, np.nan)
    uv = np.empty((len(Xc), 2))
    for j in (0, 1):  # column by column: ~3x faster than broadcasting over the (N, 2) view
        col = uv[:, j]
        np.divide(Xc[:, j], zs, out=col)
        col *= f[j]
        col += c[j]
    return uv, z, in_front


def project(K: np.ndarray, pose: Pose, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points X (N, 3) m under ``pose`` -> pixels (N, 2) (NaN where not in front, see
    ``project_points``) and depths (N,) m."""
    uv, z, _ = project_points(K, pose.transform(X))
    return uv, z


def project_hypotheses(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points X (N, 3) m under M poses R (M, 3, 3), t (M, 3) at once (MLESAC scoring).

    Returns ``(u, v, z, in_front)``, each (M, N): pixel coordinates (px; NaN where not in
    front), depths (m) and in_front = z > MIN_DEPTH, as ``project_points`` per pose. Computed
    as K [R | t] applied to homogeneous points (three BLAS products, one per row), so values
    may differ from ``project`` in the last bits; u and v stay separate arrays (no stacking
    in the hot loop)."""
    P = K @ np.concatenate([R, t[:, :, None]], axis=2)  # (M, 3, 4) = K [R | t]
    Xh = np.ascontiguousarray(np.column_stack([X, np.ones(len(X))]).T)  # (4, N)
    z = P[:, 2] @ Xh  # (M, N) camera depth (third row of K is [0, 0, 1])
    in_front = z > MIN_DEPTH
    zi = 1.0 / np.where(in_front, z, np.nan)
    u = P[:, 0] @ Xh
    u *= zi
    v = P[:, 1] @ Xh
    v *= zi
    return u, v, z, in_front
