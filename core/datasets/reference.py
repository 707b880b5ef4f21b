"""Map-consistent reference poses: each frame's own depth aligned to the scene's cloud by ICP.

A dataset's reference poses (7-Scenes: KinectFusion tracking) drift along the sequence, so a
query frame's reference pose can disagree with the cloud fused from the training frames by
centimetres. Here each frame's depth image is back-projected (depth camera intrinsics),
placed in the world by the dataset's depth pose, and aligned to the scene's cloud by
point-to-plane ICP (open3d; correspondences within 5 cm, then 2 cm). A frame gets no
reference when ICP matched less than MIN_FITNESS of its points (poor overlap with the cloud,
where ICP can slide) or moved it more than MAX_CORRECTION_M. The corrected depth
pose is carried to the colour camera with the scene's own colour-from-depth transform
(recovered per image from the written colour pose and the dataset's depth pose), so the
colour-depth registration stays as imported.

The result is stored beside the dataset's pose in cameras.json, as an extra key readers may
ignore (SCENE_FORMAT.md):

    "references": {"map_icp": {"R": [...], "t": [...], "fitness": f, "rmse_m": r}}

``core.eval.evaluate`` scores against it with ``reference="map_icp"``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from core.datasets.sevenscenes import DEPTH_CX, DEPTH_CY, DEPTH_F, read_frame, read_pose
from core.errors import SceneFormatError
from core.geometry import Pose
from core.io.scenes import atomic_write_text, find_cloud, read_cloud

NAME = "map_icp"
ICP_DISTANCES_M = (0.05, 0.02)  # coarse then fine correspondence distance
MIN_FITNESS = 0.5  # fraction of the frame's points with a correspondence, at least
MAX_CORRECTION_M = 0.10  # a larger move is an ICP failure (sliding, poor overlap), not drift


def depth_points(z: np.ndarray, step: int = 2) -> np.ndarray:
    """Depth image (H, W) metres (0 = none) -> points (N, 3) in the depth camera's axes."""
    v, u = np.mgrid[0:z.shape[0]:step, 0:z.shape[1]:step]
    d = z[::step, ::step]
    ok = d > 0
    x = (u[ok] - DEPTH_CX) / DEPTH_F * d[ok]
    y = (v[ok] - DEPTH_CY) / DEPTH_F * d[ok]
    return np.column_stack([x, y, d[ok]]).astype(np.float64)


def icp_align(target, points_cam: np.ndarray, depth_pose: Pose) -> tuple[Pose, float, float]:
    """Depth pose (cam_from_world) aligned so that ``points_cam`` (N, 3) fit ``target`` (an
    open3d PointCloud with normals). Returns (pose, fitness, inlier RMSE m)."""
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_cam))
    src = src.voxel_down_sample(0.01)
    T = depth_pose.inverse_matrix()  # world_from_cam: the source's initial placement
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    fitness, rmse = 0.0, float("inf")
    for dist in ICP_DISTANCES_M:
        result = o3d.pipelines.registration.registration_icp(
            src, target, dist, T, est,
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50))
        T = np.asarray(result.transformation)
        fitness, rmse = float(result.fitness), float(result.inlier_rmse)
    R_wc = T[:3, :3]
    R = R_wc.T
    return Pose(R, -R @ T[:3, 3]).orthonormalized(), fitness, rmse


def add_icp_references(scene_dir: Path, src: Path, split: str = "query",
                       progress: Callable[[str, float], None] | None = None
                       ) -> dict[str, float]:
    """Add ``references.map_icp`` to the ``split`` images of an imported 7-Scenes scene
    (records carry their ``frame`` number, and their ``sequence`` folder when imported from
    the sequence layout; ``src`` is the dataset folder). Frames whose ICP
    fitness is below MIN_FITNESS get no reference. Returns summary statistics (how far the
    references moved the camera centres, metres)."""
    import open3d as o3d

    scene_dir, src = Path(scene_dir), Path(src)
    doc = json.loads((scene_dir / "cameras.json").read_text())
    recs = [r for r in doc["images"] if r.get("split") == split]
    if any("frame" not in r for r in recs):
        raise SceneFormatError("images lack their 'frame' number: not a 7-Scenes import")
    # the scene's cloud in any format, in the file's (world) frame like cameras.json's poses
    cloud = read_cloud(find_cloud(scene_dir), origin=np.zeros(3))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    moved, skipped = [], 0
    for k, rec in enumerate(recs):
        n = int(rec["frame"])
        folder = src / str(rec.get("sequence", ""))  # the sequence layout: SRC/seq-XX
        depth_pose = read_pose(folder, n)
        colour = Pose(np.asarray(rec["R"], float), np.asarray(rec["t"], float))
        colour_from_depth = colour.matrix() @ depth_pose.inverse_matrix()
        _, z = read_frame(folder, n)
        pose, fitness, rmse = icp_align(target, depth_points(z), depth_pose)
        if fitness < MIN_FITNESS \
                or np.linalg.norm(pose.center - depth_pose.center) > MAX_CORRECTION_M:
            skipped += 1
            rec.pop("references", None)
            continue
        T = colour_from_depth @ pose.matrix()
        ref = Pose(T[:3, :3], T[:3, 3]).orthonormalized()
        rec.setdefault("references", {})[NAME] = {
            "R": ref.R.tolist(), "t": ref.t.tolist(), "fitness": fitness, "rmse_m": rmse}
        moved.append(float(np.linalg.norm(ref.center - colour.center)))
        if progress:
            progress("icp references", (k + 1) / len(recs))
    atomic_write_text(scene_dir / "cameras.json", json.dumps(doc, indent=1))
    mv = np.array(moved) if moved else np.zeros(1)
    return {"frames": float(len(moved)), "skipped": float(skipped),
            "moved_median_m": float(np.median(mv)), "moved_max_m": float(np.max(mv))}
