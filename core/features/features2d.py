"""2D keypoints and descriptors: OpenCV SIFT, optionally RootSIFT."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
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


class FeatureCache:
    """One query image's features, shared by its localizations in several maps
    (core.query.multimap): ``get`` computes them once per features2d config and query scale, so a
    map built with other SIFT options still gets its own. One cache per query image; not for
    use from several threads at once."""

    def __init__(self) -> None:
        self._got: dict[str, Features2D] = {}

    def get(self, config: Mapping[str, Any], scale: object,
            compute: Callable[[], Features2D]) -> Features2D:
        key = json.dumps([config, scale], sort_keys=True, default=str)
        if key not in self._got:
            self._got[key] = compute()
        return self._got[key]

    def __len__(self) -> int:
        return len(self._got)
