"""Do the training poses agree with the cloud? A cheap check before any expensive stage.

Each training photo is compared with the cloud rendered at the view's pose: the cloud's
points (a fixed random subset) are projected with a z-buffer into a small image
(``agreement_size``) and the colour normalised cross-correlation with the photo, resampled to
that size, is the view's *agreement* (1 = the same picture, about 0 for an unrelated pose).
A scene whose poses are written camera-to-world (world_from_cam) where cameras.json wants
cam_from_world agrees at the inverse poses instead: that is named as such. Views that agree
too little (a wrong pose, another scene's photo) are named; ``views.allow_weak`` builds the
map without them (listed in map.json ``views.weak``).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.errors import SceneFormatError
from core.geometry import Camera
from core.io.clouds import PointCloud
from core.io.scenes import SceneImage

GREY_SHARE = 0.99  # a cloud with r = g = b on this share of its points has no colour
NAMED = 8          # weak views named in an error at most
PROBE = 16         # views scored first, and at their inverse when they agree little


@dataclass(frozen=True)
class ViewAgreement:
    """``agreement``: colour NCC of the photo and the rendered cloud (nan when the rendering
    covers too little of the image); ``coverage``: share of the small image the rendering
    covers, 0..1."""

    file: str
    agreement: float
    coverage: float


@dataclass(frozen=True)
class ViewCheck:
    """Every training view's agreement; ``weak``: the files of the views below the
    thresholds; ``coloured``: False when the cloud has no colour (only coverage counted)."""

    views: tuple[ViewAgreement, ...]
    weak: tuple[str, ...]
    coloured: bool

    def to_dict(self) -> dict[str, Any]:
        a = np.array([v.agreement for v in self.views], float)
        ok = a[np.isfinite(a)]
        return {"n_views": len(self.views), "weak": list(self.weak),
                "coloured": self.coloured,
                "median_agreement": float(np.median(ok)) if ok.size else None}


def _render(xyz: np.ndarray, rgb: np.ndarray, R: np.ndarray, t: np.ndarray, cam: Camera,
            size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float32 colours of the nearest point per pixel, nan where none lands.
    ``xyz`` (3, N) float32 m (coordinate rows), ``rgb`` (N, 3) float32, R (3, 3), t (3,)
    cam_from_world."""
    w, h = size
    R, t = np.asarray(R, np.float32), np.asarray(t, np.float32)
    x, y, z = (R[i, 0] * xyz[0] + R[i, 1] * xyz[1] + R[i, 2] * xyz[2] + t[i] for i in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (np.float32(cam.fx) * x / z + np.float32(cam.cx + 0.5)) * np.float32(w / cam.width)
        v = (np.float32(cam.fy) * y / z + np.float32(cam.cy + 0.5)) * np.float32(h / cam.height)
    keep = np.flatnonzero((z > 0.05) & (u >= 0) & (u < w) & (v >= 0) & (v < h))
    z = z[keep]
    order = keep[np.argsort(-z)]  # far first: the nearest point is written last
    img = np.full((h, w, 3), np.nan, np.float32)
    img[v[order].astype(np.int64), u[order].astype(np.int64)] = rgb[order]
    return img


def _halved(img: np.ndarray) -> np.ndarray:
    """(H // 2, W // 2, 3): the mean of each 2x2 block's covered pixels (nan where none)."""
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    blocks = img[:h, :w].reshape(h // 2, 2, w // 2, 2, 3)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan blocks stay nan
        return np.nanmean(blocks, axis=(1, 3))


def _agreement(rendered: np.ndarray, photo: np.ndarray, min_coverage: float
               ) -> tuple[float, float]:
    covered = np.isfinite(rendered[..., 0])
    coverage = float(covered.mean())
    if coverage < min_coverage:
        return float("nan"), coverage
    x = rendered[covered] - rendered[covered].mean(0)
    y = photo[covered] - photo[covered].mean(0)
    d = float(np.sqrt((x * x).sum() * (y * y).sum()))
    return (float((x * y).sum() / d) if d > 0 else 0.0), coverage


def _photo(im: SceneImage, size: tuple[int, int], grey: bool) -> np.ndarray:
    img = cv2.imread(str(im.path), cv2.IMREAD_COLOR)
    if img is None:
        raise SceneFormatError(f"training image {im.file} cannot be decoded")
    small = cv2.resize(img, size, interpolation=cv2.INTER_AREA)[:, :, ::-1].astype(np.float32)
    return np.repeat(small.mean(2, keepdims=True), 3, 2) if grey else small


def check_views(cloud: PointCloud, train: Sequence[SceneImage], cfg: Mapping[str, Any]
                ) -> ViewCheck:
    """Score every training view (config section ``views``); raise SceneFormatError when
    most views agree better at the inverse pose (the world_from_cam convention), when most
    agree with nothing, or (unless ``allow_weak``) when some views are weak, naming them."""
    size = (int(cfg["agreement_size"][0]), int(cfg["agreement_size"][1]))
    rng = np.random.default_rng(0)
    n = min(len(cloud), int(cfg["max_points"]))
    idx = np.sort(rng.choice(len(cloud), n, replace=False)) if n < len(cloud) else np.arange(n)
    xyz = np.ascontiguousarray(cloud.xyz[idx].T, dtype=np.float32)
    rgb8 = cloud.rgb[idx]
    grey = bool(np.mean((rgb8[:, 0] == rgb8[:, 1]) & (rgb8[:, 1] == rgb8[:, 2])) >= GREY_SHARE)
    rgb = rgb8.astype(np.float32)
    min_a, min_c = float(cfg["min_agreement"]), float(cfg["min_coverage"])
    photos: dict[int, np.ndarray] = {}

    def score(i: int, inverse: bool = False) -> ViewAgreement:
        im = train[i]
        if i not in photos:
            photos[i] = _photo(im, size, grey)
        R, t = im.cam_from_world.R, im.cam_from_world.t
        if inverse:
            R, t = R.T, -R.T @ t
        rendered = _render(xyz, rgb, R, t, im.camera, size)
        a, c = _agreement(rendered, photos[i], min_c)
        # a coarse cloud's colours are smooth: compare at half the size too, the better one
        a2, _ = _agreement(_halved(rendered), _halved(photos[i]), min_c)
        best = max(a, a2) if np.isfinite(a2) else a
        return ViewAgreement(im.file, best, c)

    def is_weak(v: ViewAgreement) -> bool:
        return v.coverage < min_c or (not grey and not v.agreement >= min_a)

    # a probe of evenly spaced views first: a wrong scene is named within seconds
    probe = sorted({int(i) for i in np.linspace(0, len(train) - 1, min(len(train), PROBE))})
    scored = {i: score(i) for i in probe}
    fwd = np.array([_value(scored[i]) for i in probe])
    n_weak = sum(is_weak(scored[i]) for i in probe)
    if probe and (n_weak * 2 >= len(probe) or float(np.median(fwd)) < 0.3):
        inv = np.array([_value(score(i, inverse=True)) for i in probe])
        _inverted_or_wrong(fwd, inv, n_weak, wrong=n_weak * 2 >= len(probe))
    views = [scored[i] if i in scored else score(i) for i in range(len(train))]
    weak = tuple(v.file for v in views if is_weak(v))
    result = ViewCheck(tuple(views), weak, not grey)
    if weak and not cfg["allow_weak"]:
        scores = {v.file: v for v in views}
        listed = ", ".join(f"{f} ({_words(scores[f], min_c)})" for f in weak[:NAMED])
        more = f" and {len(weak) - NAMED} more" if len(weak) > NAMED else ""
        raise SceneFormatError(
            f"{len(weak)} of {len(views)} training views do not agree with the cloud at their "
            f"pose: {listed}{more}. Check these images' R and t (cam_from_world) or drop them "
            "from cameras.json; build-map --allow-weak-views (config views.allow_weak) builds "
            "the map without them", weak_views=list(weak[:50]))
    return result


def _words(v: ViewAgreement, min_coverage: float) -> str:
    if v.coverage < min_coverage or not np.isfinite(v.agreement):
        return f"sees {100 * v.coverage:.0f} % of its image filled by the cloud"
    return f"agreement {v.agreement:.2f}"


def _value(v: ViewAgreement) -> float:
    return v.agreement if np.isfinite(v.agreement) else -1.0


def _inverted_or_wrong(fwd: np.ndarray, inv: np.ndarray, n_weak: int, wrong: bool) -> None:
    """The probed views agree little as written (``fwd``: their agreements, -1 for none;
    ``inv``: at the inverse poses). Raise when they agree at their inverses (the
    world_from_cam convention); with ``wrong`` (half or more are weak: the whole scene is
    wrong) raise anyway, saying so."""
    n = len(fwd)
    if float(np.median(inv)) >= 0.4 and float(np.median(inv)) > float(np.median(fwd)) + 0.2:
        raise SceneFormatError(
            f"the training poses look inverted: {int(np.sum(inv > fwd))} of {n} views "
            "checked agree with the cloud at the inverse of their pose (median agreement "
            f"{np.median(inv):.2f} vs {np.median(fwd):.2f} as written). cameras.json wants "
            "cam_from_world (x_cam = R x_world + t); these look like world_from_cam "
            "(camera-to-world): write R^T and -R^T t", convention="world_from_cam")
    if wrong:
        raise SceneFormatError(
            f"{n_weak} of {n} training views checked do not agree with the cloud at their "
            f"pose (median agreement {np.median(fwd):.2f}; correct poses score 0.5-0.9): the "
            "poses are not in the cloud's frame (another frame, scale or axis order?) or the "
            "cloud is not the one the photos were posed in")
