"""A large site as sub-maps: ``split_scene`` cuts one scene directory into overlapping blocks,
each an ordinary scene directory (docs/SCENE_FORMAT.md) that ``scanloc build-map`` turns into
an ordinary map; ``site.json`` beside them records every block's bounds (docs/scale.md).

Blocks tile the two axes along which the cloud is widest (the floor plan, for a building:
its height is the smallest extent), in squares of ``block_m`` metres; every height belongs to
every block. A block's *core* is its square (half-open, so each point and each camera centre
lies in exactly one core); its *bounds* are the core grown by ``overlap_m`` on each side.
A sub-scene holds the cloud's points within its bounds and the training images whose camera
centre lies within them, so a camera near a seam is in at least one sub-map that sees both
sides; each query image goes to the one block whose core holds its centre (every query is
evaluated once). Blocks with fewer than ``min_train`` training images are left out (their
queries too) and reported. Images are symlinks to the original files; the cloud is a binary
PLY of the block's points, in the scene's file frame (cameras.json keeps its ``origin``).

At query time ``POST /localize`` takes the candidate sub-maps as repeated ``map_id`` (at most
8) and a ``prior`` routes the query to those it reaches (core.query.localize.prior_reaches).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import InvalidInputError
from core.geometry import Pose
from core.io.clouds import PointCloud
from core.io.scenes import atomic_write_text, image_record, read_scene, write_cameras, write_cloud

SITE_FORMAT = "scanloc-site"
SITE_VERSION = 1
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,40}\Z")  # leaves room for "-12-34" in a map id


@dataclass(frozen=True)
class Block:
    """One sub-scene: ``name`` (a valid map id), ``core`` and ``bounds`` (2, 3) [min, max]
    metres in the scene's local frame (the height axis unbounded: -inf, inf), counts of its
    cloud points and train / query images."""

    name: str
    core: np.ndarray
    bounds: np.ndarray
    n_points: int
    n_train: int
    n_query: int

    def to_dict(self) -> dict[str, Any]:
        def box(b: np.ndarray) -> list[list[float | None]]:
            return [[float(v) if math.isfinite(v) else None for v in row] for row in b]

        return {"name": self.name, "core": box(self.core), "bounds": box(self.bounds),
                "n_points": self.n_points, "n_train": self.n_train, "n_query": self.n_query}


@dataclass(frozen=True)
class SitePlan:
    """What ``split_scene`` wrote: the ``blocks`` (one sub-scene each, under ``out_dir``),
    the plan axes (two indices into x, y, z) and the blocks ``skipped`` for too few training
    images (name, train images)."""

    out_dir: Path
    axes: tuple[int, int]
    blocks: tuple[Block, ...]
    skipped: tuple[tuple[str, int], ...]


def _check(block_m: float, overlap_m: float, min_train: int, prefix: str) -> None:
    for key, v, lo in (("block_m", block_m, 0.0), ("overlap_m", overlap_m, -1.0)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or not v > lo:
            raise InvalidInputError(f"{key} must be a finite number of metres "
                                    f"{'> 0' if lo == 0 else '>= 0'}, got {v!r}", field=key)
    if isinstance(min_train, bool) or not isinstance(min_train, int) or min_train < 1:
        raise InvalidInputError(f"min_train must be an integer >= 1, got {min_train!r}",
                                field="min_train")
    if not NAME_RE.fullmatch(prefix):
        raise InvalidInputError(f"prefix must match {NAME_RE.pattern} (sub-scene names are "
                                f"map ids), got {prefix!r}", field="prefix")


def _centres(poses: list[Pose]) -> np.ndarray:
    return np.array([-p.R.T @ p.t for p in poses]).reshape(-1, 3)


def split_scene(scene_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                block_m: float, overlap_m: float = 2.0, min_train: int = 10,
                prefix: str = "block") -> SitePlan:
    """Split the scene at ``scene_dir`` into sub-scenes ``out_dir/PREFIX-I-J`` (module
    docstring) and write ``out_dir/site.json``. ``block_m`` (> 0) and ``overlap_m`` (>= 0)
    are metres. ``out_dir`` must not exist or be empty. Raises InvalidInputError on bad
    arguments, SceneFormatError on a bad scene."""
    _check(block_m, overlap_m, min_train, prefix)
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InvalidInputError(f"{out} exists and is not an empty directory", field="out_dir")
    scene = read_scene(scene_dir)
    cloud = scene.load_cloud()
    if len(cloud.xyz) == 0:
        raise InvalidInputError("the scene's cloud has no points", field="scene")
    lo_all, hi_all = cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)
    order = np.argsort(-(hi_all - lo_all), kind="stable")
    axes = (int(min(order[:2])), int(max(order[:2])))
    ax = list(axes)
    n_blocks = [max(1, math.ceil((hi_all[a] - lo_all[a]) / block_m)) for a in ax]
    train, query = scene.split("train"), scene.split("query")
    c_train = _centres([im.cam_from_world for im in train])
    c_query = _centres([im.cam_from_world for im in query])

    def cell(xy: np.ndarray, k: int) -> np.ndarray:  # block index along plan axis k
        return np.clip(np.floor((xy - lo_all[ax[k]]) / block_m), 0, n_blocks[k] - 1)

    out.mkdir(parents=True, exist_ok=True)
    blocks, skipped = [], []
    for i in range(n_blocks[0]):
        for j in range(n_blocks[1]):
            name = f"{prefix}-{i}-{j}"
            core = np.array([[-np.inf] * 3, [np.inf] * 3])
            for k, b in enumerate((i, j)):
                core[0, ax[k]] = lo_all[ax[k]] + b * block_m
                core[1, ax[k]] = lo_all[ax[k]] + (b + 1) * block_m
            bounds = core + np.array([[-overlap_m], [overlap_m]])

            def inside(p: np.ndarray, box: np.ndarray = bounds) -> np.ndarray:
                return np.all((p >= box[0]) & (p <= box[1]), axis=1)

            tr = np.flatnonzero(inside(c_train)) if len(c_train) else np.zeros(0, np.int64)
            q = (np.flatnonzero((cell(c_query[:, ax[0]], 0) == i) &
                                (cell(c_query[:, ax[1]], 1) == j))
                 if len(c_query) else np.zeros(0, np.int64))
            if len(tr) < min_train:
                skipped.append((name, len(tr)))
                continue
            pts = inside(cloud.xyz)
            root = out / name
            (root / "images").mkdir(parents=True)
            recs: list[dict[str, object]] = []
            for split, ims in (("train", [train[t] for t in tr]), ("query", [query[t] for t in q])):
                for im in ims:
                    file = f"images/{len(recs):05d}-{im.path.name}"
                    os.symlink(im.path.resolve(), root / file)
                    p = im.cam_from_world  # local frame -> file frame: t = t' - R @ origin
                    recs.append(image_record(file, split, im.camera,
                                             Pose(p.R, p.t - p.R @ scene.origin)))
            write_cloud(root / "cloud.ply", PointCloud(cloud.xyz[pts], cloud.rgb[pts],
                                                       cloud.origin))
            write_cameras(root, recs, origin=scene.origin)
            blocks.append(Block(name, core, bounds, int(pts.sum()), len(tr), len(q)))
    plan = SitePlan(out, axes, tuple(blocks), tuple(skipped))
    atomic_write_text(out / "site.json", json.dumps({
        "format": SITE_FORMAT, "format_version": SITE_VERSION,
        "scene": str(Path(scene_dir).resolve()), "block_m": float(block_m),
        "overlap_m": float(overlap_m), "axes": list(axes), "origin": scene.origin.tolist(),
        "frame": "the scene's local frame (file frame - origin), metres",
        "blocks": [b.to_dict() for b in blocks],
        "skipped": [{"name": n, "n_train": t} for n, t in skipped]}, indent=1) + "\n")
    return plan
