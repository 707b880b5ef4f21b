"""Evaluation: localize every image of a scene split and summarise (paper protocol)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.errors import InvalidInputError, SceneFormatError
from core.geometry import Pose, quat_wxyz_from_matrix
from core.io.scenes import SceneImage, load_image, read_scene
from core.map.mapio import Map
from core.metrics import pose_errors, summarize
from core.pose.prior import PosePrior
from core.query.localize import localize_image
from core.query.result import IntrinsicsMode


def evaluate(m: Map, scene_dir: str | Path, split: str = "query",
             overrides: Mapping[str, Any] | None = None,
             progress: Callable[[str, float], None] | None = None, every: int = 1,
             reference: str = "dataset", prior_ball: tuple[float, ...] | None = None,
             intrinsics: IntrinsicsMode = "exact") -> dict[str, Any]:
    """Localize every ``every``-th image of the split. Returns {"summary": ...,
    "queries": [...]}; latency is in-process, decode included. ``reference``: the poses
    scored against, the dataset's (``cam_from_world``) or a named reference of every image
    (e.g. ``map_icp``: the frame's depth aligned to the cloud, core.datasets.reference).
    ``prior_ball`` (radius m, offset m): each query gets a position prior of that radius
    centred that far from its reference camera centre (a direction drawn per query, seeded
    by its index), as an AR session's or a previous fix's estimate would be; a third value
    adds an orientation prior of that tolerance (deg), the reference rotation turned by half
    the tolerance about a random axis. ``intrinsics``: the mode the queries' (dataset)
    intrinsics are sent with (core.query.localize)."""
    images, origin = _split(scene_dir, split, every, reference)
    records, pos, rot, lat, ok = [], [], [], [], []
    for i, im in enumerate(images):
        if progress:
            progress(f"localizing {im.file}", i / len(images))
        t0 = time.perf_counter()
        img = load_image(im.path)
        gt = truth_pose(im, reference, origin)
        prior = None if prior_ball is None else _ball(gt, i, *prior_ball)
        res = localize_image(m, img, im.camera, overrides, prior, intrinsics=intrinsics)
        ms = (time.perf_counter() - t0) * 1e3
        dp, dr = pose_errors(gt, res.cam_from_world if res.success else None)
        rec = {"file": im.file, "position_error_m": dp, "rotation_error_deg": dr,
               "latency_ms": ms} | res.to_dict()
        records.append(rec)
        pos.append(dp)
        rot.append(dr)
        lat.append(ms)
        ok.append(res.success)
    return {"summary": summarize(pos, rot, lat, ok), "queries": records}


def _split(scene_dir: str | Path, split: str, every: int, reference: str
           ) -> tuple[list[SceneImage], np.ndarray]:
    """Every ``every``-th image of the split, each with a ``reference`` pose, and the scene's
    origin (their poses are in the scene's local frame, scan frame minus origin)."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise InvalidInputError(f"every must be a positive integer, got {every!r}")
    scene = read_scene(scene_dir)
    images = scene.split(split)[::every]
    if not images:
        raise SceneFormatError(f"the scene has no images in split {split!r}")
    lacking = [im.file for im in images if im.reference(reference) is None]
    if lacking:
        raise SceneFormatError(f"{len(lacking)} images have no {reference!r} reference pose, "
                               f"e.g. {lacking[0]}")
    return images, scene.origin


def truth_pose(im: SceneImage, reference: str, origin: np.ndarray) -> Pose:
    """The image's reference cam_from_world in the scan's own frame (localize_image's)."""
    gt = im.reference(reference)
    if gt is None:  # checked by _split
        raise SceneFormatError(f"{im.file} has no {reference!r} reference pose")
    return Pose(gt.R, gt.t - gt.R @ origin) if np.any(origin) else gt


def score_poses(poses: Mapping[str, Pose], scene_dir: str | Path, split: str = "query",
                reference: str = "dataset", every: int = 1) -> dict[str, Any]:
    """Score given cam_from_world poses (the scan's own frame) by image name (e.g. a pose file of
    ``scanloc localize-batch``, core.query.batch.read_poses) against the split's reference poses,
    as ``evaluate`` does; an image without a pose counts as not localized (no latency)."""
    images, origin = _split(scene_dir, split, every, reference)
    unknown = sorted(set(poses) - {im.file for im in read_scene(scene_dir).images})
    records, pos, rot, ok = [], [], [], []
    for im in images:
        gt = truth_pose(im, reference, origin)
        est = poses.get(im.file)
        dp, dr = pose_errors(gt, est)
        records.append({"file": im.file, "position_error_m": dp, "rotation_error_deg": dr,
                        "success": est is not None})
        pos.append(dp)
        rot.append(dr)
        ok.append(est is not None)
    summary = summarize(pos, rot, [], ok) | {"poses_not_in_scene": len(unknown)}
    return {"summary": summary, "queries": records}


def _ball(gt: Pose, seed: int, radius_m: float, offset_m: float,
          tolerance_deg: float | None = None) -> PosePrior:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    centre = gt.orthonormalized().center + offset_m * d / np.linalg.norm(d)
    doc: dict[str, Any] = {"position": centre.tolist(), "radius_m": radius_m}
    if tolerance_deg is not None:
        axis = rng.normal(size=3)
        rvec = axis / np.linalg.norm(axis) * np.radians(tolerance_deg / 2)
        R = cv2.Rodrigues(rvec)[0] @ gt.orthonormalized().R
        doc |= {"rotation_wxyz": quat_wxyz_from_matrix(R).tolist(),
                "rotation_tolerance_deg": tolerance_deg}
    return PosePrior.from_mapping(doc)
