"""The cloud a map's pictures are drawn from (core.eval.visualize, ``scanloc visualize``).

A map stores only 3D keypoints; to show what a query sees, the map build also writes
``preview.npz`` (core.map.mapio): the scene's cloud thinned to one point per PREVIEW_VOXEL_M
voxel and at most PREVIEW_MAX_POINTS points, xyz float32 + rgb uint8 (~15 bytes a point). It is
read on demand (``load_preview``), never by ``load_map``, so serving a map costs no memory for it.

``map_cloud`` finds the cloud of any map: an explicit cloud file when given; else its preview;
else (maps built before previews existed) the scene cloud named in map.json (``scene.path``),
thinned the same way; else a SceneFormatError saying what to pass.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from core.errors import SceneFormatError
from core.io.clouds import PointCloud, read_cloud, voxel_thin
from core.io.defaults import MAX_POINTS

PREVIEW_VOXEL_M = 0.02  # metres: one point per voxel of this size
PREVIEW_MAX_POINTS = 1_500_000  # ~22 MB on disk at most; a random subset beyond


def make_preview(cloud: PointCloud, already_thinned_m: float | None = None) -> PointCloud:
    """``cloud`` thinned to one point per PREVIEW_VOXEL_M voxel (mean position and colour,
    core.io.clouds.voxel_thin) unless it was thinned at ``already_thinned_m`` >= that on
    load, then capped at PREVIEW_MAX_POINTS by a seeded random subset (same cloud, same
    preview); xyz (P, 3) float32 metres in the cloud's frame, its ``origin`` kept."""
    xyz, rgb = cloud.xyz, cloud.rgb
    if already_thinned_m is None or already_thinned_m < PREVIEW_VOXEL_M:
        xyz, rgb = voxel_thin(xyz, rgb, PREVIEW_VOXEL_M)
    if len(xyz) > PREVIEW_MAX_POINTS:
        keep = np.sort(np.random.default_rng(0).choice(len(xyz), PREVIEW_MAX_POINTS,
                                                        replace=False))
        xyz, rgb = xyz[keep], rgb[keep]
    return PointCloud(np.ascontiguousarray(xyz, np.float32), np.ascontiguousarray(rgb),
                      np.asarray(cloud.origin, np.float64).copy())


def map_cloud(map_dir: str | os.PathLike[str], cloud_path: str | os.PathLike[str] | None = None
              ) -> PointCloud:
    """The cloud to draw a map's queries from, in the map's frame (``origin`` = the map's):
    ``cloud_path`` when given (a cloud file in the scan's frame, e.g. a denser one); else the
    map's preview.npz; else (maps built before previews) the cloud of the scene the map was
    built from (map.json ``scene.path``) when it is still there. Cloud files are thinned by
    ``make_preview``. Raises MapNotFoundError / MapFormatError for a bad map, SceneFormatError
    for an unreadable cloud or when there is none to use."""
    from core.map.mapio import load_preview, meta_origin, read_meta

    meta = read_meta(Path(map_dir))
    if cloud_path is None:
        preview = load_preview(map_dir)
        if preview is not None:
            return preview
        scene = meta.get("scene")
        scene_dir = scene.get("path") if isinstance(scene, dict) else None
        cloud_path = _scene_cloud(Path(scene_dir)) if isinstance(scene_dir, str) else None
        if cloud_path is None:
            raise SceneFormatError(
                f"map {Path(map_dir).name} holds no preview cloud (built before previews) and "
                f"the scene it was built from ({scene_dir or 'not recorded'}) has no cloud "
                "here: pass the scene's cloud file (scanloc visualize --cloud PATH), or "
                "rebuild the map")
    cloud = read_cloud(Path(cloud_path), origin=meta_origin(meta), voxel_size=PREVIEW_VOXEL_M,
                       max_points=MAX_POINTS)
    return make_preview(cloud, PREVIEW_VOXEL_M)


def _scene_cloud(root: Path) -> Path | None:
    """The cloud file of scene directory ``root`` (core.io.scenes.find_cloud), None if none."""
    from core.io.scenes import find_cloud

    if not root.is_dir():
        return None
    path = find_cloud(root)
    return path if path.is_file() else None
