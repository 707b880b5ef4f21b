"""Pictures of one localization (the paper's Fig. 1c): what the query sees of the map.

One PNG, three panels of the photo's size (downscaled to a longer side of ``max_side``):

    photo | the cloud rendered from the estimated pose | the photo with the inliers
    with the photo's intrinsics                         (green) and the reprojections of their
                                                        3D points (red), joined by lines

and a caption strip under them (success, inliers / matches, confidence). A result without a
pose gives the photo alone, captioned with the reason. The render z-buffers the cloud's points
as square splats whose size follows the depth (a point stands for ``point_size_m`` of
surface), so it shows the cloud as the camera would, occlusions included.

cv2 + numpy only (no matplotlib): the service draws these pictures too (POST /localize with
render=true). The cloud comes from core.map.preview.map_cloud (a map's preview.npz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from core.errors import InvalidInputError
from core.geometry import Camera, Pose, project_points
from core.io.clouds import PointCloud

if TYPE_CHECKING:
    from core.query.localize import LocalizationResult

NEAR_M = 0.02  # metres: points closer to the camera are not drawn
MAX_SPLAT_PX = 8  # splat half-size limit, pixels (at most 17 x 17 pixels per point)
FILL_PX = 3  # empty pixels within this many pixels of drawn ones take the nearest's depth
EMPTY_BGR = (48, 40, 40)  # render pixels no point covers
INLIER_BGR, REPROJ_BGR, LINE_BGR = (60, 220, 60), (40, 40, 240), (0, 215, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class RenderedView:
    """A localization picture. ``image``: the picture, (H', W', 3) BGR uint8 (``png`` and
    ``jpeg()`` encode it when asked); ``depth``: (h, w) float32 metres of the rendered panel,
    the depth along the camera's z axis of the nearest point drawn at each pixel, NaN where
    none is (all NaN without a pose); ``camera``: the panels' intrinsics (the query's, scaled
    to ``max_side``; the query's own when the photo is no larger), which ``depth``'s pixels
    follow."""

    image: np.ndarray
    depth: np.ndarray
    camera: Camera

    @property
    def png(self) -> bytes:
        return encode_png(self.image)

    def jpeg(self, quality: int = 85) -> bytes:
        return encode_jpeg(self.image, quality)


def encode_png(image: np.ndarray) -> bytes:
    """(H, W[, 3]) uint8 image (BGR) -> PNG bytes."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise InvalidInputError("a picture must be a (H, W[, 3]) uint8 array")
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise InvalidInputError(f"cannot encode a {image.shape} picture as PNG")
    return buf.tobytes()


def encode_jpeg(image: np.ndarray, quality: int = 85) -> bytes:
    """(H, W[, 3]) uint8 image (BGR) -> JPEG bytes of ``quality`` (1-100)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise InvalidInputError("a picture must be a (H, W[, 3]) uint8 array")
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise InvalidInputError(f"cannot encode a {image.shape} picture as JPEG")
    return buf.tobytes()


def render_points(cloud: PointCloud, cam_from_map: Pose, camera: Camera,
                  point_size_m: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffered splat rendering of ``cloud`` (xyz (N, 3) m, rgb (N, 3) uint8) seen by
    ``camera`` at ``cam_from_map`` (x_cam = R x + t in the cloud's own frame, OpenCV axes).

    Each point in front (z > NEAR_M) covers the (2r+1)^2 pixels around its rounded projection,
    r = round(fx * point_size_m / (2 z)) clipped to [0, MAX_SPLAT_PX]; each pixel keeps the
    nearest. Then gaps (a voxel-thinned cloud misses a point here and there) are closed:
    ``FILL_PX`` times, each empty pixel takes the depth and colour of its nearest 8-neighbour.
    Returns depth (h, w) float32 metres (NaN: no point) and colour (h, w, 3) BGR uint8
    (EMPTY_BGR where no point)."""
    if not (math.isfinite(point_size_m) and point_size_m > 0):
        raise InvalidInputError(f"point size must be a positive number of metres, "
                                f"got {point_size_m!r}")
    w, h = camera.width, camera.height
    xyz = np.asarray(cloud.xyz, np.float32)
    Xc = xyz @ np.asarray(cam_from_map.R, np.float32).T + np.asarray(cam_from_map.t, np.float32)
    front = Xc[:, 2] > NEAR_M
    Xc, rgb = Xc[front], np.asarray(cloud.rgb)[front]
    uv, z, _ = project_points(camera, Xc)
    r = np.clip(np.floor(camera.fx * point_size_m / (2.0 * z) + 0.5), 0, MAX_SPLAT_PX)
    u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    near = (u + r >= 0) & (u - r < w) & (v + r >= 0) & (v - r < h)
    order = np.argsort(-r[near], kind="stable")  # largest splats first: offsets take prefixes
    u, v, r = u[near][order].astype(np.int64), v[near][order].astype(np.int64), \
        r[near][order].astype(np.int64)
    z, bgr = z[near][order].astype(np.float32), rgb[near][order][:, ::-1]
    # n_ge[c]: how many points have a splat of half-size >= c (the first n_ge[c], by order)
    n_ge = np.searchsorted(-r, -np.arange(MAX_SPLAT_PX + 1), side="right")
    zbuf = np.full(h * w, np.inf, np.float32)
    offsets = [(dx, dy, n_ge[max(abs(dx), abs(dy))])
               for dy in range(-MAX_SPLAT_PX, MAX_SPLAT_PX + 1)
               for dx in range(-MAX_SPLAT_PX, MAX_SPLAT_PX + 1)]
    offsets = [o for o in offsets if o[2] > 0]

    def pixels(dx: int, dy: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        uu, vv = u[:n] + dx, v[:n] + dy
        ok = np.flatnonzero((uu >= 0) & (uu < w) & (vv >= 0) & (vv < h))
        return vv[ok] * w + uu[ok], ok

    for dx, dy, n in offsets:
        flat, ok = pixels(dx, dy, n)
        np.minimum.at(zbuf, flat, z[ok])
    colour = np.empty((h * w, 3), np.uint8)
    colour[:] = EMPTY_BGR
    for dx, dy, n in offsets:  # each pixel takes the colour of a point at its depth
        flat, ok = pixels(dx, dy, n)
        win = z[ok] == zbuf[flat]
        colour[flat[win]] = bgr[ok[win]]
    zimg, cimg = _fill_gaps(zbuf.reshape(h, w), colour.reshape(h, w, 3), FILL_PX)
    cimg[~np.isfinite(zimg)] = EMPTY_BGR
    return np.where(np.isfinite(zimg), zimg, np.float32(np.nan)).astype(np.float32), cimg


def _fill_gaps(z: np.ndarray, colour: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` rounds of: each empty pixel (z = inf) of z (h, w) takes the depth and colour
    of its nearest 8-neighbour (pixels drawn before the round only)."""
    h, w = z.shape
    for _ in range(steps):
        pad = np.pad(z, 1, constant_values=np.inf)
        cpad = np.pad(colour, ((1, 1), (1, 1), (0, 0)))
        best, src = z.copy(), colour.copy()
        empty = ~np.isfinite(z)
        if not empty.any():
            break
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                nz = pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                take = empty & (nz < best)
                best[take] = nz[take]
                src[take] = cpad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w][take]
        z, colour = best, src
    return z, colour


def render_localization(cloud: PointCloud, image: np.ndarray, camera: Camera,
                        result: LocalizationResult, *, distortion: np.ndarray | None = None,
                        max_side: int = 640, point_size_m: float = 0.02) -> RenderedView:
    """The picture of ``result`` (core.query.localize.localize_image of ``image`` with ``camera``).

    ``cloud``: the map's cloud in the map's frame with the map's ``origin``
    (core.map.preview.map_cloud); ``result``'s pose and inliers are in the scan's frame
    (map frame + origin), as localize_image answers. ``image`` (H, W[, 3]) uint8 BGR, the
    photo as localized; ``distortion`` the coefficients it was localized with (the photo is
    undistorted for the picture, as its inliers were). ``max_side``: panels larger than this
    (pixels, longer side) are downscaled. ``point_size_m``: the surface one cloud point
    stands for (core.map.preview.PREVIEW_VOXEL_M for a preview)."""
    from core.query.localize import scale_query

    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3) \
            or (image.ndim == 3 and image.shape[2] != 3):
        raise InvalidInputError("image must be a (H, W[, 3]) uint8 array")
    if (image.shape[1], image.shape[0]) != (camera.width, camera.height):
        raise InvalidInputError(f"camera size {camera.width}x{camera.height} differs from the "
                                f"image {image.shape[1]}x{image.shape[0]}")
    if isinstance(max_side, bool) or not isinstance(max_side, int) or max_side < 16:
        raise InvalidInputError(f"max_side must be an integer >= 16 pixels, got {max_side!r}")
    photo = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
    if distortion is not None and np.any(distortion):
        photo = cv2.undistort(photo, camera.K, np.asarray(distortion, np.float64))
    photo, panel = scale_query(photo, camera, max_side)
    pose, reason = result.cam_from_world, result.reason
    if pose is not None and not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t))):
        pose, reason = None, "the pose is not finite"
    if pose is None or not result.success:
        lines = [f"no pose: {reason or 'not localized'}",
                 f"{result.num_keypoints} keypoints, {result.num_matches} matches, "
                 f"{result.num_inliers} inliers, confidence {_conf(result.confidence):.2f}"]
        picture = _stack([_label(photo, "photo")], lines)
        return RenderedView(picture, np.full(photo.shape[:2], np.nan, np.float32), panel)
    origin = np.asarray(cloud.origin, np.float64)
    cam_from_map = Pose(pose.R, pose.t + pose.R @ origin)  # x_cam = R (x_map + origin) + t
    depth, colour = render_points(cloud, cam_from_map, panel, point_size_m)
    overlay = _overlay(photo, panel, camera, pose, result)
    n_in = 0 if result.inlier_points2d is None else len(result.inlier_points2d)
    lines = [f"localized: {n_in} inliers of {result.num_matches} matches, confidence "
             f"{_conf(result.confidence):.2f} ({result.confidence_model})"
             + (", refined" if result.refined else "")]
    picture = _stack([_label(photo, "photo"),
                      _label(colour, "cloud from the estimated pose"),
                      _label(overlay, "inliers (green), reprojected 3D points (red)")], lines)
    return RenderedView(picture, depth, panel)


def _conf(c: float) -> float:
    return min(1.0, max(0.0, c)) if math.isfinite(c) else 0.0


def _overlay(photo: np.ndarray, panel: Camera, camera: Camera, pose: Pose,
             result: LocalizationResult) -> np.ndarray:
    """The photo, dimmed, with each inlier (green) joined to its 3D point's reprojection (red)."""
    out = (photo.astype(np.float32) * 0.6).astype(np.uint8)
    p2, p3 = result.inlier_points2d, result.inlier_points3d
    if p2 is None or p3 is None or len(p2) == 0 or len(p2) != len(p3):
        return out
    s = panel.fx / camera.fx
    a = (np.asarray(p2, np.float64) + 0.5) * s - 0.5  # input pixels -> panel pixels
    b, _, front = project_points(panel, pose.transform(np.asarray(p3, np.float64)))
    ok = front & np.all(np.isfinite(a), axis=1) & np.all(np.abs(b) < 1e6, axis=1)
    r = max(2, round(panel.width / 320))
    fa, fb = np.rint(a[ok] * 16).astype(np.int64), np.rint(b[ok] * 16).astype(np.int64)
    for (x0, y0), (x1, y1) in zip(fa.tolist(), fb.tolist(), strict=True):  # 4 bits subpixel
        cv2.line(out, (x0, y0), (x1, y1), LINE_BGR, 1, cv2.LINE_AA, shift=4)
    for x, y in fa.tolist():
        cv2.circle(out, (x, y), r * 16, INLIER_BGR, 1, cv2.LINE_AA, shift=4)
    for x, y in fb.tolist():
        cv2.circle(out, (x, y), max(1, r - 1) * 16, REPROJ_BGR, -1, cv2.LINE_AA, shift=4)
    return out


def _font_scale(width: int) -> float:
    return max(0.35, min(1.0, width / 1400))


def _label(panel: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``panel`` with ``text`` on a dark box at its top left."""
    out = panel.copy()
    scale = _font_scale(out.shape[1])
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    pad = max(2, th // 3)
    cv2.rectangle(out, (0, 0), (tw + 2 * pad, th + base + 2 * pad), (0, 0, 0), -1)
    cv2.putText(out, text, (pad, pad + th), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _wrap(text: str, width: int, scale: float) -> list[str]:
    """``text`` broken at spaces into lines at most ``width`` pixels wide (a longer word
    keeps a line of its own)."""
    lines: list[str] = []
    for word in text.split(" "):
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(trial, _FONT, scale, 1)[0][0] <= width:
            lines[-1] = trial
        else:
            lines.append(word)
    return lines


def _stack(panels: list[np.ndarray], caption: list[str]) -> np.ndarray:
    """Panels side by side over a caption strip of ``caption`` (wrapped to the width)."""
    row = np.hstack(panels)
    scale = _font_scale(panels[0].shape[1])
    (_, th), base = cv2.getTextSize("Ag", _FONT, scale, 1)
    pad, line_h = max(3, th // 2), th + base + max(3, th // 2)
    lines = [ln for text in caption for ln in _wrap(text, row.shape[1] - 2 * pad, scale)]
    strip = np.full((len(lines) * line_h + pad, row.shape[1], 3), 24, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(strip, text, (pad, pad + th + i * line_h), _FONT, scale, (235, 235, 235), 1,
                    cv2.LINE_AA)
    return np.vstack([row, strip])
