"""Benchmark: recall of true 2D-3D matches at each query stage (shortlist, coarse tree,
forest p > 0.5, two-way best, pose inliers).

    .venv/bin/python bench/bench_recall.py MAP_DIR [MAP_DIR ...] --scene SCENE \
        [--split query] [--every 1] [--out bench/results/recall.json]

True matches of a query image are built exactly like the training positives, with the
query's ground-truth pose: 3D keypoints projected into the image, Depth Block Filtering
against the scene's cloud, one-to-one pairing with the query's SIFT keypoints within
alpha px (at the resolution the preset localizes at). Caveat on 7-Scenes: the ground-truth
colour poses carry a ~1 deg registration bias (docs/decisions/0019), several pixels, comparable to
alpha, so many "true" pairs are not the same image feature and recall is understated for
every preset alike. A stage's recall is the fraction of true matches that survive it;
precision is the fraction of its surviving pairs that are true matches. The paper preset has
no shortlist (recall 1 by construction).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from common import add_scene_args, scene_images

from core.io.scenes import load_image
from core.map.mapio import Map, load_map
from core.matching.trainingset import pairs_for_image
from core.pose.estimate import estimate_pose
from core.query.config import map_config
from core.query.localize import Matches, match_image

STAGES = ("shortlist", "coarse", "forest", "two_way", "inliers")


def stage_pairs(m: Map, mt: Matches) -> dict[str, np.ndarray]:
    """Pair keys i2 * N3 + i3 surviving each stage: the matching stages as
    core.query.localize recorded them (``Matches.stages``), then the pose stage's inliers."""
    n3 = m.n_keypoints
    out = {name: i2 * n3 + i3 for name, (i2, i3) in mt.stages.items()}
    est = estimate_pose(mt.points2d, mt.points3d, mt.camera, map_config(m.meta["config"])["pose"],
                        prior=mt.probability) if len(mt.points2d) >= 4 else None
    keys = mt.index2d * n3 + mt.index3d
    out["inliers"] = keys[est.inliers] if est is not None else np.zeros(0, np.int64)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("maps", nargs="+")
    add_scene_args(ap)
    ap.add_argument("--out", default="bench/results/recall.json")
    a = ap.parse_args()
    scene, queries = scene_images(a)
    cloud = scene.load_cloud().xyz
    results: dict[str, dict] = {"scene": a.scene, "queries": len(queries), "maps": {}}
    for md in a.maps:
        m = load_map(md)
        cfg = map_config(m.meta["config"])
        n_true, hit = 0, {s: 0 for s in STAGES}
        n_pairs = {s: 0 for s in STAGES}
        for im in queries:
            mt = match_image(m, load_image(im.path), im.camera)
            if mt.features is None:  # fewer than 4 keypoints: no stage ran
                continue
            # true matches at the resolution the preset localizes at (mt.camera)
            truth = pairs_for_image(mt.camera, im.cam_from_world, cloud, m.xyz,
                                    mt.features.keypoints, cfg["trainingset"])
            true_keys = truth.kp2d * m.n_keypoints + truth.kp3d
            n_true += len(true_keys)
            for s, keys in stage_pairs(m, mt).items():
                hit[s] += int(np.isin(true_keys, keys).sum())
                n_pairs[s] += len(keys)
        res = {s: {"recall": hit[s] / max(n_true, 1),
                   "precision": hit[s] / max(n_pairs[s], 1),
                   "pairs_per_query": n_pairs[s] / len(queries)} for s in hit if n_pairs[s]}
        results["maps"][m.map_id] = {"preset": m.meta.get("preset"),
                                     "true_matches_per_query": n_true / len(queries),
                                     "stages": res}
        print(f"{m.map_id} ({m.meta.get('preset')}): {n_true / len(queries):.0f} true matches "
              "per query")
        for s, r in res.items():
            print(f"  {s:<10} recall {r['recall']:6.3f}  precision {r['precision']:6.3f}  "
                  f"pairs/query {r['pairs_per_query']:10.0f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(results, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
