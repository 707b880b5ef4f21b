"""Shared pieces of the bench scripts: choosing a scene's images, and the accuracy triple.

The scripts run as ``python bench/NAME.py``, so this module is imported as ``common``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from core.io.scenes import Scene, SceneImage, read_scene
from core.metrics import observed_percentile


def add_scene_args(ap: argparse.ArgumentParser, every: bool = True) -> None:
    """``--scene`` (required), ``--split`` (default query) and, with ``every``, ``--every``."""
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="query")
    if every:
        ap.add_argument("--every", type=int, default=1, help="use every n-th image of the split")


def scene_images(a: argparse.Namespace) -> tuple[Scene, list[SceneImage]]:
    """The scene of ``a.scene`` and every ``a.every``-th image of its ``a.split``; exits with a
    message when the split is empty."""
    scene = read_scene(a.scene)
    images = scene.split(a.split)[:: max(1, int(getattr(a, "every", 1)))]
    if not images:
        sys.exit(f"the scene has no images in split {a.split!r}")
    return scene, images


def metrics(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Errors (..., Q) -> (..., 3): median position m, median rotation deg, fraction within
    5 cm and 5 deg; the definitions of core.metrics.summarize (median = an observed error)."""
    ok = (pos <= 0.05) & (rot <= 5.0)
    med = [observed_percentile(v, 50, axis=-1) for v in (pos, rot)]
    return np.stack([*med, ok.mean(axis=-1)], -1)
