"""Pose prior: where the camera roughly is, e.g. from an AR session or a previous fix.

A ``PosePrior`` bounds the camera of a query (``cam_from_world``, see ``core.geometry``) by any
of: a ball (``position``, ``radius_m``, metres, map frame) holding the camera centre; a rotation
(``rotation_wxyz``, the unit quaternion of R) within ``rotation_tolerance_deg``; a gravity
direction measured in the camera (``gravity_cam``, e.g. a phone accelerometer) and known in the
map (``gravity_world``), which R must map onto each other within ``gravity_tolerance_deg`` (it
bounds roll and pitch, not yaw). ``point_mask`` keeps the map points such a camera could see
(candidate filtering), ``admits`` the pose hypotheses inside the prior (``core.pose.estimate``);
a prior that contradicts the image thus gives no pose rather than a forced one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeGuard, cast

import numpy as np

from core.errors import InvalidInputError
from core.geometry import Pose, check_array, matrix_from_quat_wxyz

KEYS = ("position", "radius_m", "rotation_wxyz", "rotation_tolerance_deg", "gravity_cam",
        "gravity_world", "gravity_tolerance_deg")
# also accepted by from_mapping: the pose in the form every answer gives it
INPUT_KEYS = (*KEYS, "world_from_cam")
_LENGTHS = {"position": 3, "rotation_wxyz": 4, "gravity_cam": 3, "gravity_world": 3}
_MIN_NORM = 1e-12  # shorter quaternions / gravity vectors have no direction


def _error(key: str, message: str) -> InvalidInputError:
    return InvalidInputError(f"prior.{key} {message}", field=f"prior.{key}")


def _from_world_from_cam(value: object, given: Mapping[str, Any]) -> dict[str, Any]:
    """``{"position": [x, y, z], "quaternion_xyzw": [x, y, z, w]}`` (either or both; the
    camera in the map frame, as the answer's ``world_from_cam``) as ``position`` and
    ``rotation_wxyz`` (cam_from_world: the conjugate quaternion)."""
    key = "world_from_cam"
    if not isinstance(value, Mapping) or not value:
        raise _error(key, 'must be an object {"position": [x, y, z], "quaternion_xyzw": '
                          "[x, y, z, w]} (either or both), as the answer's world_from_cam")
    unknown = sorted(str(k) for k in value if k not in ("position", "quaternion_xyzw"))
    if unknown:
        raise _error(f"{key}.{unknown[0]}", "is not a key; known: ['position', "
                                            "'quaternion_xyzw']")
    out: dict[str, Any] = {}
    for inner, outer in (("position", "position"), ("quaternion_xyzw", "rotation_wxyz")):
        if value.get(inner) is None:
            continue
        if given.get(outer) is not None:
            raise _error(key, f"and prior.{outer} name the same thing: give one of them")
        v = value[inner]
        n = 3 if inner == "position" else 4
        if not (isinstance(v, list | tuple) and len(v) == n and all(_is_number(x) for x in v)):
            raise _error(f"{key}.{inner}", f"must be a list of {n} numbers")
        out[outer] = list(v) if inner == "position" else [v[3], -v[0], -v[1], -v[2]]
    return out


def _is_number(v: object) -> TypeGuard[float]:
    """A real number (Python or NumPy int / float), not a bool."""
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(
        v, bool | np.bool_)


# the largest coordinate or radius a prior may name, metres: beyond any site (a UTM northing is
# < 1e7 m), and small enough that distances and projections stay finite
MAX_COORD_M = 1e8


def _as_float(v: float) -> float:
    """float(v); inf for an integer too large for a float (JSON allows any length)."""
    try:
        return float(v)
    except OverflowError:
        return math.inf


def _vector(key: str, value: object) -> np.ndarray | None:
    """``value`` as a read-only float64 (n,) array (unit length except ``position``), or raise."""
    if value is None:
        return None
    n = _LENGTHS[key]
    if isinstance(value, np.ndarray):
        ok = value.dtype.kind in "iuf" and value.shape == (n,)
    else:
        ok = isinstance(value, list | tuple) and len(value) == n and all(map(_is_number, value))
    if not ok:
        raise _error(key, f"must be a list of {n} numbers, got {_short(value)}")
    if isinstance(value, np.ndarray):
        arr = np.array(value, dtype=np.float64)
    else:
        arr = np.array([_as_float(v) for v in cast("list[float]", value)], dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise _error(key, f"must be finite (no NaN or infinity), got {arr.tolist()}")
    if key == "position" and not np.all(np.abs(arr) <= MAX_COORD_M):
        raise _error(key, f"must lie within {MAX_COORD_M:g} m of the map's origin, got "
                          f"{arr.tolist()}")
    if key != "position":
        norm = float(np.linalg.norm(arr))
        if not norm > _MIN_NORM:
            raise _error(key, f"must have a non-zero length (it is normalised), got {arr.tolist()}")
        arr /= norm
    arr.setflags(write=False)
    return arr


def _short(value: object) -> str:
    """repr of a value in an error message, cut to 60 characters (an integer of 400 digits)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _scalar(key: str, value: object, upper: float) -> float:
    """``value`` as a finite float in (0, upper], or raise."""
    if not _is_number(value) or not math.isfinite(_as_float(value)):
        raise _error(key, f"must be a finite number, got {_short(value)}")
    v = float(value)
    if not 0.0 < v <= upper:
        raise _error(key, f"must be in (0, {upper:g}], got {v:g}" if math.isfinite(upper)
                     else f"must be positive, got {v:g}")
    return v


def _angle_deg(cos: np.ndarray) -> np.ndarray:
    """Angles (degrees) of cosines; NaN stays NaN (compares False)."""
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass(frozen=True)
class PosePrior:
    """Bounds on a query camera ``cam_from_world`` (x_cam = R x_world + t, metres).

    ``position`` (3,) m in the map frame and ``radius_m`` (m, > 0): the camera centre
    ``c = -R^T t`` is within ``radius_m`` of ``position`` (both or neither).
    ``rotation_wxyz`` (4,): unit quaternion (w, x, y, z) of R; the rotation angle between R and it
    is at most ``rotation_tolerance_deg`` (degrees, in (0, 180]).
    ``gravity_cam`` (3,) and ``gravity_world`` (3,): one direction (gravity) in the camera and
    in the map frame (both or neither); the angle between ``R @ gravity_world`` and
    ``gravity_cam`` is at most ``gravity_tolerance_deg`` (degrees, in (0, 180]).
    Quaternion and gravity vectors are normalised; arrays are read-only. At least one of
    position, rotation and gravity is given. Raises ``InvalidInputError`` (``field`` =
    ``"prior.<key>"``) on a bad value.
    """

    position: np.ndarray | None = None
    radius_m: float | None = None
    rotation_wxyz: np.ndarray | None = None
    rotation_tolerance_deg: float = 20.0
    gravity_cam: np.ndarray | None = None
    gravity_world: np.ndarray | None = None
    gravity_tolerance_deg: float = 10.0

    def __post_init__(self) -> None:
        for key in _LENGTHS:
            object.__setattr__(self, key, _vector(key, getattr(self, key)))
        if self.radius_m is not None:
            object.__setattr__(self, "radius_m", _scalar("radius_m", self.radius_m, MAX_COORD_M))
        for key in ("rotation_tolerance_deg", "gravity_tolerance_deg"):
            object.__setattr__(self, key, _scalar(key, getattr(self, key), 180.0))
        for a, b in (("position", "radius_m"), ("radius_m", "position"),
                     ("gravity_cam", "gravity_world"), ("gravity_world", "gravity_cam")):
            if getattr(self, a) is not None and getattr(self, b) is None:
                raise _error(b, f"is required with prior.{a} (give both or neither)")
        if self.position is None and self.rotation_wxyz is None and self.gravity_cam is None:
            raise InvalidInputError(
                "prior needs at least one of position (with radius_m), rotation_wxyz or "
                "gravity_cam (with gravity_world)", field="prior")

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> PosePrior:
        """Parse a JSON-like object with the keys ``KEYS`` (vectors as lists of numbers). A key
        set to None counts as absent (tolerances then take their defaults). Unknown keys and
        bad values raise ``InvalidInputError`` with ``field="prior.<key>"``."""
        if not isinstance(d, Mapping):
            raise InvalidInputError(f"prior must be an object with keys {list(KEYS)}, "
                                    f"got {type(d).__name__}", field="prior")
        unknown = sorted(str(k) for k in d if k not in INPUT_KEYS)
        if unknown:
            raise _error(unknown[0], f"is not a prior key; known: {list(INPUT_KEYS)}")
        fields = {str(k): v for k, v in d.items() if v is not None}
        if "world_from_cam" in fields:
            fields |= _from_world_from_cam(fields.pop("world_from_cam"), fields)
        return cls(**fields)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict with the keys ``KEYS`` (None for absent values)."""
        out: dict[str, Any] = {}
        for key in KEYS:
            v = getattr(self, key)
            out[key] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @property
    def rotation_matrix(self) -> np.ndarray | None:
        """(3, 3) prior R (cam_from_world), or None."""
        return None if self.rotation_wxyz is None else matrix_from_quat_wxyz(self.rotation_wxyz)

    def admits(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(M,) bool: which poses R (M, 3, 3), t (M, 3) (cam_from_world, metres) satisfy every
        bound of the prior. Non-finite poses are not admitted."""
        R = check_array("R", R, (None, 3, 3), finite=False)
        t = check_array("t", t, (len(R), 3), finite=False)
        ok = np.ones(len(R), bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            if self.position is not None and self.radius_m is not None:
                c = -np.einsum("mji,mj->mi", R, t)  # camera centre -R^T t
                ok &= np.linalg.norm(c - self.position, axis=1) <= self.radius_m
            R0 = self.rotation_matrix
            if R0 is not None:
                cos = (np.einsum("ij,mij->m", R0, R) - 1.0) / 2.0  # (trace(R0^T R) - 1) / 2
                ok &= _angle_deg(cos) <= self.rotation_tolerance_deg
            if self.gravity_cam is not None and self.gravity_world is not None:
                g = R @ self.gravity_world
                cos = (g @ self.gravity_cam) / np.linalg.norm(g, axis=1)
                ok &= _angle_deg(cos) <= self.gravity_tolerance_deg
        return ok

    def admits_pose(self, pose: Pose) -> bool:
        """Whether one ``cam_from_world`` pose satisfies the prior."""
        return bool(self.admits(np.asarray(pose.R)[None], np.asarray(pose.t)[None])[0])

    def point_mask(self, xyz: np.ndarray, max_distance_m: float, half_fov_deg: float
                   ) -> np.ndarray:
        """(N,) bool: map points ``xyz`` (N, 3) m that a camera admitted by the prior could see,
        at most ``max_distance_m`` (m, > 0, may be inf) from the camera and within
        ``half_fov_deg`` (degrees, in (0, 180]) of its optical axis.

        Without a position all points are kept. With one, points farther than
        ``radius_m + max_distance_m`` from it are dropped; with a rotation too, so are points
        whose direction from the position makes an angle with the prior optical axis (third row
        of R: the camera z axis in the world) above ``half_fov_deg + rotation_tolerance_deg +
        asin(min(1, radius_m / distance))``. Points within ``radius_m`` are always kept. The
        test is conservative: no point visible to an admitted camera is dropped.
        """
        X = check_array("xyz", xyz, (None, 3))
        if not (_is_number(max_distance_m) and max_distance_m > 0):
            raise InvalidInputError(f"max_distance_m must be a positive number, "
                                    f"got {max_distance_m!r}", field="max_distance_m")
        if not (_is_number(half_fov_deg) and 0 < half_fov_deg <= 180):
            raise InvalidInputError(f"half_fov_deg must be in (0, 180], got {half_fov_deg!r}",
                                    field="half_fov_deg")
        if self.position is None or self.radius_m is None:
            return np.ones(len(X), bool)
        r = self.radius_m
        v = X - self.position
        d = np.linalg.norm(v, axis=1)
        keep = d <= r + float(max_distance_m)
        R0 = self.rotation_matrix
        if R0 is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                angle = _angle_deg((v @ R0[2]) / d)
                slack = np.degrees(np.arcsin(np.minimum(1.0, r / d)))
            bound = float(half_fov_deg) + self.rotation_tolerance_deg + slack
            keep &= (d <= r) | (angle <= bound)
        return keep
