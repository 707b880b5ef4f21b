"""2D keypoints and descriptors: OpenCV SIFT, optionally RootSIFT."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.config import merge_config
from core.errors import InvalidInputError
from core.features.defaults import FEATURES2D as DEFAULT_CONFIG


@dataclass(frozen=True)
class Features2D:
    """Keypoints of one image.

    keypoints: (N, 2) float64 pixel coordinates (x right, y down; OpenCV centres).
    descriptors: (N, 128) float32, unit L2 norm.
    scales: (N,) float32 keypoint size in pixels. angles: (N,) float32 degrees.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scales: np.ndarray
    angles: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def to_gray(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise InvalidInputError("image must be a uint8 numpy array")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    raise InvalidInputError(f"image must be (H, W) or (H, W, 3), got {image.shape}")


def extract_2d(image: np.ndarray, config: Mapping[str, Any] | None = None) -> Features2D:
    """SIFT on a (H, W, 3) BGR or (H, W) grey uint8 image."""
    cfg = merge_config(DEFAULT_CONFIG, config, "features2d")
    gray = to_gray(image)
    sift = cv2.SIFT_create(  # type: ignore[attr-defined]
        nfeatures=int(cfg["max_keypoints"]), nOctaveLayers=int(cfg["n_octave_layers"]),
        contrastThreshold=float(cfg["contrast_threshold"]),
        edgeThreshold=float(cfg["edge_threshold"]), sigma=float(cfg["sigma"]),
    )
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return Features2D(np.zeros((0, 2)), np.zeros((0, 128), np.float32),
                          np.zeros(0, np.float32), np.zeros(0, np.float32))
    desc = desc.astype(np.float32)
    if cfg["root_sift"]:
        desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        desc = np.sqrt(desc)
    else:
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    return Features2D(
        xy, desc, np.array([k.size for k in kps], np.float32),
        np.array([k.angle for k in kps], np.float32),
    )


def _rescaled(f: Features2D, rx: float, ry: float) -> Features2D:
    """``f`` as extracted from the image resampled by (rx, ry) (OpenCV pixel centres)."""
    xy = (f.keypoints + 0.5) * np.array([rx, ry]) - 0.5
    return Features2D(xy, f.descriptors, (f.scales * np.float32(np.sqrt(rx * ry))).astype(
        np.float32), f.angles)


class FeatureCache:
    """One query image's features, shared by its localizations in several maps
    (core.query.multimap): ``get`` computes them once per features2d config and query size,
    so a map built with other SIFT options still gets its own. Maps whose query sizes are
    within ``SHARE_TOLERANCE`` of one computed already (their training cameras a few per
    mille apart: the 7-Scenes maps of one kitchen asked for 512, 514 and 513 px) share it,
    its keypoints and scales rescaled to their size. One cache per query image, used by one
    thread (the maps are localized in turn: docs/decisions/0025)."""

    SHARE_TOLERANCE = 0.02

    def __init__(self) -> None:
        self._got: dict[str, list[tuple[tuple[int, int], Features2D]]] = {}

    def get(self, config: Mapping[str, Any], size: Sequence[int],
            compute: Callable[[], Features2D]) -> Features2D:
        """The features of the query at ``size`` (width, height px) under ``config``."""
        entries = self._got.setdefault(json.dumps(config, sort_keys=True, default=str), [])
        w, h = int(size[0]), int(size[1])
        for (cw, ch), f in entries:
            if (cw, ch) == (w, h):
                return f
        for (cw, ch), f in entries:
            if max(abs(w / cw - 1), abs(h / ch - 1)) <= self.SHARE_TOLERANCE:
                return _rescaled(f, w / cw, h / ch)
        f = compute()
        entries.append(((w, h), f))
        return f

    def __len__(self) -> int:
        return sum(len(v) for v in self._got.values())
