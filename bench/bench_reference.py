"""Benchmark: how consistent are a scene's reference poses with the map built from it?

    .venv/bin/python bench/bench_reference.py MAP_DIR --scene SCENE \
        [--split query] [--every 1] [--out bench/results/reference.json]

Each image of the split is localized; its pose inliers (query keypoint <-> 3D keypoint) are
then reprojected with the image's *reference* pose from cameras.json. On the map's own
training images (``--split train``) the mean signed residual (observed minus projected, px)
is close to zero by construction: the 3D keypoints were paired with those images under
those poses. On held-out queries a mean offset of several pixels, growing towards near
points, says the reference poses of the queries disagree with the map itself (tracking
drift, colour-depth registration): an error floor that no localizer using this map can get
under, shared by every preset. Reported per image: median |residual| under the reference
and under the estimated pose; overall: mean signed residual, in camera-depth bins.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from common import add_scene_args, scene_images

from core.geometry import project
from core.io.scenes import load_image
from core.map.mapio import load_map
from core.query.localize import localize_image

DEPTH_BINS_M = ((0.0, 1.5), (1.5, 2.5), (2.5, 100.0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("map")
    add_scene_args(ap)
    ap.add_argument("--out", default="bench/results/reference.json")
    a = ap.parse_args()
    _, images = scene_images(a)
    m = load_map(a.map)
    per_image, signed, depth = [], [], []
    for im in images:
        r = localize_image(m, load_image(im.path), im.camera)
        if not r.success or r.cam_from_world is None:
            per_image.append({"file": im.file, "success": False})
            continue
        uv_ref, z = project(im.camera.K, im.cam_from_world, r.inlier_points3d)
        uv_est, _ = project(im.camera.K, r.cam_from_world, r.inlier_points3d)
        d = r.inlier_points2d - uv_ref
        signed.append(d)
        depth.append(z)
        per_image.append({
            "file": im.file, "success": True, "inliers": int(r.num_inliers),
            "median_residual_reference_px": float(np.median(np.linalg.norm(d, axis=1))),
            "median_residual_estimate_px": float(np.median(
                np.linalg.norm(r.inlier_points2d - uv_est, axis=1))),
            "mean_signed_reference_px": d.mean(axis=0).tolist()})
    if not signed:
        sys.exit("no image was localized")
    d_all, z_all = np.concatenate(signed), np.concatenate(depth)
    ok = [p for p in per_image if p["success"]]
    bins = []
    for lo, hi in DEPTH_BINS_M:
        s = (z_all >= lo) & (z_all < hi)
        bins.append({"depth_m": [lo, hi], "n": int(s.sum()),
                     "mean_signed_px": d_all[s].mean(axis=0).tolist() if s.any() else None})
    summary = {
        "images": len(images), "localized": len(ok), "inliers": len(d_all),
        "mean_signed_reference_px": d_all.mean(axis=0).tolist(),
        "median_residual_reference_px": float(np.median([p["median_residual_reference_px"]
                                                         for p in ok])),
        "median_residual_estimate_px": float(np.median([p["median_residual_estimate_px"]
                                                        for p in ok])),
        "by_depth": bins}
    print(f"{a.split}: {len(ok)}/{len(images)} localized, {len(d_all)} inliers")
    ref, est = summary["median_residual_reference_px"], summary["median_residual_estimate_px"]
    print(f"  median |residual| per image: reference pose {ref:.2f} px, estimate {est:.2f} px")
    du, dv = summary["mean_signed_reference_px"]
    print(f"  mean signed residual under the reference pose: ({du:+.2f}, {dv:+.2f}) px")
    for b in bins:
        if b["mean_signed_px"] is not None:
            print(f"    depth {b['depth_m'][0]:.1f}-{b['depth_m'][1]:.1f} m (n={b['n']}):"
                  f" ({b['mean_signed_px'][0]:+.2f}, {b['mean_signed_px'][1]:+.2f}) px")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"map": a.map, "scene": a.scene, "split": a.split,
                               "summary": summary, "images": per_image}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
