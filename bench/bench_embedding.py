"""Benchmark: a common linear embedding of SIFT and RIFT as the candidate shortlist.

    .venv/bin/python bench/bench_embedding.py MAP_DIR --work-dir WORK_DIR --scene SCENE \
        [--split query] [--out bench/results/embedding.json]

An alternative to the fast preset's shortlist (the index of the training images' SIFT
descriptors): fit a linear map between the two descriptor spaces on the training positives
kept in the map build's work directory (``WORK_DIR/pairs/*.npz``), embed the query's SIFT and
the map's RIFT descriptors, and take each query keypoint's k nearest 3D keypoints (exact
search). Two embeddings: CCA (``--components`` dims) and ridge regression SIFT -> RIFT.
Reported: recall of true matches (built like the training positives under the reference
pose, as in ``bench_recall.py``) at k = 8, 32, 128, next to the map's own shortlist at k = 8.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from sklearn.cross_decomposition import CCA

from core.features.features2d import extract_2d
from core.io.scenes import load_image, read_scene
from core.map.mapio import load_map
from core.matching.trainingset import pairs_for_image
from core.query.config import map_config
from core.query.localize import scale_query

KS = (8, 32, 128)


def knn_pairs(query: np.ndarray, base: np.ndarray, k: int) -> set[tuple[int, int]]:
    """(query index, base index) of each query row's k nearest base rows (squared L2)."""
    d = (query**2).sum(1)[:, None] - 2.0 * query @ base.T + (base**2).sum(1)[None]
    nn = np.argpartition(d, min(k, base.shape[0] - 1), axis=1)[:, :k]
    return {(i, int(j)) for i in range(len(nn)) for j in nn[i]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("map")
    ap.add_argument("--work-dir", required=True)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="query")
    ap.add_argument("--components", type=int, default=24)
    ap.add_argument("--fit-pairs", type=int, default=60000, help="training pairs to fit on")
    ap.add_argument("--out", default="bench/results/embedding.json")
    a = ap.parse_args()
    files = sorted((Path(a.work_dir) / "pairs").glob("*.npz"))
    if not files:
        sys.exit(f"no training pairs in {a.work_dir}/pairs (the map build's work directory)")
    m = load_map(a.map)
    if m.candidates is None:
        sys.exit(f"{a.map} has no candidate index (build it with the fast preset)")
    cfg = map_config(m.meta["config"])
    x2, k3 = [], []
    for f in files:
        with np.load(f) as z:
            x2.append(z["desc2d"])
            k3.append(z["kp3d"])
    X = np.concatenate(x2).astype(np.float64)
    Y = m.descriptors[np.concatenate(k3)].astype(np.float64)
    pick = np.random.default_rng(0).choice(len(X), min(a.fit_pairs, len(X)), replace=False)
    mx, sx, my, sy = X.mean(0), X.std(0) + 1e-6, Y.mean(0), Y.std(0) + 1e-6
    Xs, Ys = (X[pick] - mx) / sx, (Y[pick] - my) / sy
    ridge = np.linalg.solve(Xs.T @ Xs + 10.0 * np.eye(X.shape[1]), Xs.T @ Ys)
    cca = CCA(n_components=a.components, max_iter=500).fit(Xs, Ys)
    map_rift = (m.descriptors - my) / sy
    _, map_cca = cca.transform(np.zeros((len(map_rift), X.shape[1])), map_rift)
    scene = read_scene(a.scene)
    cloud = scene.load_cloud().xyz
    hits: dict[str, int] = {}
    n_true = 0
    for im in scene.split(a.split):
        image, cam = scale_query(load_image(im.path), im.camera,
                                 int(cfg["localize"]["max_image_side"]))
        f2d = extract_2d(image, cfg["features2d"])
        truth = pairs_for_image(cam, im.cam_from_world, cloud, m.xyz, f2d.keypoints,
                                cfg["trainingset"])
        true_pairs = list(zip(truth.kp2d.tolist(), truth.kp3d.tolist(), strict=True))
        n_true += len(true_pairs)
        c2, c3 = m.candidates.search(f2d.descriptors, 8, int(cfg["candidates"]["ef_search"]))
        short = set(zip(c2.tolist(), c3.tolist(), strict=True))
        q = (f2d.descriptors - mx) / sx
        sets = {"shortlist k=8": short}
        for name, emb_q, emb_map in (("cca", cca.transform(q), map_cca),
                                     ("ridge", q @ ridge, map_rift)):
            for k in KS:
                sets[f"{name} k={k}"] = knn_pairs(emb_q, emb_map, k)
            sets[f"shortlist k=8 + {name} k=32"] = short | sets[f"{name} k=32"]
        for name, s in sets.items():
            hits[name] = hits.get(name, 0) + sum(p in s for p in true_pairs)
    recall = {name: h / max(n_true, 1) for name, h in hits.items()}
    print(f"{n_true} true matches over the {a.split} images")
    for name, r in recall.items():
        print(f"  {name:<28} recall {r:.3f}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"map": a.map, "scene": a.scene, "true_matches": n_true,
                               "recall": recall}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
