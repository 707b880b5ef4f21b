"""Query camera intrinsics: OpenCV lens distortion and intrinsics from a JPEG's EXIF.

Distortion: OpenCV's coefficients (k1, k2, p1, p2[, k3]) of the radial-tangential model,
which act on normalised image coordinates ((x - cx) / fx, (y - cy) / fy): they are the same
for any downscaled copy of the image whose K is scaled with it. ``undistort_pixels`` maps
distorted pixels to the pixels an ideal pinhole camera with the same K would see.

EXIF focal length (``exif_focal``), in this order:

- ``exif_35mm``: FocalLengthIn35mmFilm (millimetres) over the 36 mm width of the 35 mm frame
  times the long side of the displayed image, f_px = f35 / 36 * max(w, h). Exact for a 3:2
  sensor; makers (phones in particular) match the 35 mm equivalent by the diagonal of a
  frame of another aspect ratio, so for a 4:3 photo this f_px is about 4 % short of the
  diagonal-matched focal length: an approximation, send fx, fy when they are known.
- ``exif_focal_plane``: FocalLength (millimetres) times FocalPlaneXResolution (pixels per
  FocalPlaneResolutionUnit, converted to pixels per millimetre), scaled by the stored image's
  width over PixelXDimension when that differs (a resized copy).

Square pixels (fx = fy) are assumed for both; cx, cy default to the image centre
((w - 1) / 2, (h - 1) / 2), pixel centres at integers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np

from core.errors import InvalidInputError
from core.geometry import Camera
from core.io.exif import ExifCamera

Source = Literal["request", "exif_35mm", "exif_focal_plane", "guess"]
Mode = Literal["exact", "approximate", "unknown"]
MODES: tuple[Mode, ...] = ("exact", "approximate", "unknown")
# the focal length guessed for a photo that comes with none (intrinsics "unknown"): a phone's
# main camera, about 64 degrees across the longer side; only the scale the photo is matched at
# depends on it, the focal length itself is estimated with the pose
GUESS_F_OVER_SIDE = 0.8
# a focal length (px) outside these multiples of the image's longer side is refused: fields of
# view across the longer side from ~174 deg (0.05) down to ~1.1 deg (50), beyond any phone,
# webcam or survey camera; and fx / fy (pixel aspect) within FOCAL_ASPECT of 1
FOCAL_OVER_SIDE = (0.05, 50.0)
FOCAL_ASPECT = 2.0
# an EXIF focal length whose horizontal field of view (long side) is outside 1-170 degrees
# is not believed
_MIN_F_OVER_SIDE = 0.5 / math.tan(math.radians(85.0))
_MAX_F_OVER_SIDE = 0.5 / math.tan(math.radians(0.5))
NO_INTRINSICS_MESSAGE = (
    "fx and fy are missing and the image has no usable EXIF focal length "
    "(FocalLengthIn35mmFilm, or FocalLength with FocalPlaneXResolution): send fx and fy "
    "(focal lengths, pixels of the displayed image) and optionally cx, cy (principal point, "
    "pixels; default the image centre)")


def check_mode(mode: object) -> Mode:
    """``mode`` as an intrinsics mode (``MODES``); InvalidInputError (field 'intrinsics')."""
    if mode not in MODES:
        raise InvalidInputError(f"intrinsics must be one of {', '.join(MODES)}, got {mode!r}",
                                field="intrinsics")
    return mode


def check_distortion(dist: object) -> np.ndarray | None:
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) as a float64 (4,) or (5,) array;
    None stays None (no distortion). Raises InvalidInputError (field 'dist') otherwise."""
    if dist is None:
        return None
    try:
        d = np.asarray(dist, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InvalidInputError(f"dist must be 4 or 5 numbers (k1, k2, p1, p2[, k3]): {e}",
                                field="dist") from e
    if d.ndim != 1 or d.shape[0] not in (4, 5):
        raise InvalidInputError(
            f"dist must be 4 or 5 numbers (k1, k2, p1, p2[, k3]), got shape {d.shape}",
            field="dist")
    if not np.all(np.isfinite(d)):
        raise InvalidInputError("dist must be finite numbers", field="dist")
    return d


def parse_distortion(text: str | None) -> np.ndarray | None:
    """'k1,k2,p1,p2[,k3]' (commas and/or spaces) as ``check_distortion``'s array; None or an
    empty string: None. Raises InvalidInputError (field 'dist')."""
    if text is None or not text.strip():
        return None
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        values = [float(p) for p in parts]
    except ValueError as e:
        raise InvalidInputError(
            f"dist must be 4 or 5 comma-separated numbers k1,k2,p1,p2[,k3], got {text!r}",
            field="dist") from e
    return check_distortion(values)


def undistort_pixels(xy: np.ndarray, camera: Camera, dist: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) -> the ideal pinhole pixels (N, 2) under the same K
    (OpenCV's iterative inverse of the distortion model; NaN where it does not converge to a
    finite point)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return xy.copy()
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
    # iterate to convergence (the default is a fixed 5 iterations, short in the corners)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    out = cv2.undistortPoints(xy.reshape(-1, 1, 2), K, dist, None, None, K, criteria)
    und = np.asarray(out, dtype=np.float64).reshape(-1, 2)
    und[~np.all(np.isfinite(und), axis=1)] = np.nan
    return und


@dataclass(frozen=True)
class Intrinsics:
    """The intrinsics a query was localized with: ``camera`` (pixels of the displayed image),
    where fx, fy came from (``source``) and the distortion coefficients (None = pinhole)."""

    camera: Camera
    source: Source
    distortion: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        c = self.camera
        return {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "source": self.source,
                "dist": None if self.distortion is None else self.distortion.tolist()}


def exif_focal(exif: ExifCamera, width: int, height: int) -> tuple[float, Source] | None:
    """(focal length in pixels of the displayed ``width`` x ``height`` image, source) from
    EXIF tags, or None when they give none (or an implausible one)."""
    side = max(width, height)
    found: list[tuple[float, Source]] = []
    if exif.focal_length_35mm is not None:
        found.append((exif.focal_length_35mm / 36.0 * side, "exif_35mm"))
    mm_per_unit = exif.focal_plane_mm_per_unit
    if exif.focal_length_mm is not None and exif.focal_plane_x_res is not None and mm_per_unit:
        stored_w = height if exif.orientation in (5, 6, 7, 8) else width
        scale = stored_w / exif.pixel_x_dimension if exif.pixel_x_dimension else 1.0
        found.append((exif.focal_length_mm * exif.focal_plane_x_res / mm_per_unit * scale,
                      "exif_focal_plane"))
    for f, source in found:
        if math.isfinite(f) and _MIN_F_OVER_SIDE * side <= f <= _MAX_F_OVER_SIDE * side:
            return f, source
    return None


def check_pairs(fx: float | None, fy: float | None, cx: float | None,
                cy: float | None) -> None:
    """fx and fy come together or not at all, and so do cx and cy; InvalidInputError with
    ``field`` = the missing one otherwise."""
    for a, b, na, nb in ((fx, fy, "fx", "fy"), (cx, cy, "cx", "cy")):
        if (a is None) != (b is None):
            given, missing = (na, nb) if b is None else (nb, na)
            raise InvalidInputError(
                f"{missing} is missing: {given} was given, send {na} and {nb} together"
                + (" (or neither, for the JPEG's EXIF focal length)" if na == "fx" else
                   " (or neither, for the image centre)"), field=missing)


def check_focal(fx: float, fy: float, width: int, height: int) -> None:
    """InvalidInputError (field 'fx') unless fx, fy (px) are plausible for a ``width`` x
    ``height`` image: each within ``FOCAL_OVER_SIDE`` times its longer side, fx / fy within
    ``FOCAL_ASPECT`` of 1."""
    side = max(width, height)
    lo, hi = FOCAL_OVER_SIDE[0] * side, FOCAL_OVER_SIDE[1] * side
    for name, f in (("fx", fx), ("fy", fy)):
        if not (math.isfinite(f) and lo <= f <= hi):
            raise InvalidInputError(
                f"{name} = {f:g} px is not a focal length of a {width} x {height} image: it "
                f"must be within [{lo:g}, {hi:g}] px ({FOCAL_OVER_SIDE[0]:g} to "
                f"{FOCAL_OVER_SIDE[1]:g} times the longer side; fx, fy are in pixels of the "
                "image as sent)", field=name)
    if not 1.0 / FOCAL_ASPECT <= fx / fy <= FOCAL_ASPECT:
        raise InvalidInputError(f"fx / fy = {fx / fy:.3g}: pixels that far from square are "
                                f"not a camera (fx and fy within a factor {FOCAL_ASPECT:g})",
                                field="fy")


def displayed_size(width: int, height: int, exif: ExifCamera) -> tuple[int, int]:
    """The displayed size of a JPEG whose stored pixels are ``width`` x ``height``: EXIF
    orientations 5-8 turn the image by 90 degrees (decoders apply the orientation)."""
    return (height, width) if exif.orientation in (5, 6, 7, 8) else (width, height)


def resolve_intrinsics(width: int, height: int, fx: float | None = None,
                       fy: float | None = None, cx: float | None = None,
                       cy: float | None = None, exif: ExifCamera | None = None,
                       distortion: Sequence[float] | np.ndarray | None = None) -> Intrinsics:
    """The query camera of a displayed ``width`` x ``height`` image: fx, fy (pixels) from the
    caller, else from ``exif`` (``exif_focal``); cx, cy from the caller, else the centre.

    Raises InvalidInputError with ``field``: fx without fy (or cx without cy), or neither fx,
    fy nor an EXIF focal length (field 'fx', ``NO_INTRINSICS_MESSAGE``)."""
    if (fx is None or fy is None) and (exif is None or exif_focal(exif, width, height) is None):
        check_pairs(fx, fy, cx, cy)
        raise InvalidInputError(NO_INTRINSICS_MESSAGE, field="fx")
    return resolve_query_camera(width, height, fx, fy, cx, cy, exif, distortion)[0]


def resolve_query_camera(width: int, height: int, fx: float | None = None,
                         fy: float | None = None, cx: float | None = None,
                         cy: float | None = None, exif: ExifCamera | None = None,
                         distortion: Sequence[float] | np.ndarray | None = None,
                         mode: Mode | None = None) -> tuple[Intrinsics, Mode]:
    """``resolve_intrinsics`` and how far to trust the result: ``mode`` as given, else
    "exact" for the caller's fx, fy, "approximate" for an EXIF focal length and "unknown"
    when there is neither, with a guessed focal length (``GUESS_F_OVER_SIDE`` times the
    longer side, source "guess"). InvalidInputError (field 'fx') for "exact" or
    "approximate" without a focal length or for an implausible one (``check_focal``), (field
    'intrinsics') for an unknown mode."""
    if mode is not None:
        check_mode(mode)
    check_pairs(fx, fy, cx, cy)
    dist = check_distortion(distortion)
    source: Source = "request"
    if fx is None or fy is None:
        found = None if exif is None else exif_focal(exif, width, height)
        if found is None and mode in ("exact", "approximate"):
            raise InvalidInputError(
                NO_INTRINSICS_MESSAGE + f"; or send intrinsics=unknown (not {mode}) to have "
                "the focal length estimated with the pose", field="fx")
        guess: tuple[float, Source] = (GUESS_F_OVER_SIDE * max(width, height), "guess")
        fx = fy = (found or guess)[0]
        source = (found or guess)[1]
    if mode is None:
        mode = "exact" if source == "request" else "unknown" if source == "guess" \
            else "approximate"
    if source == "request":
        check_focal(float(fx), float(fy), width, height)
    if cx is None or cy is None:
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    return Intrinsics(Camera(float(fx), float(fy), float(cx), float(cy), width, height),
                      source, dist), mode
