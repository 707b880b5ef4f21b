"""The Descriptor-Matcher's cheaper hyper-parameter search (``matcher.search = "halving"``):
successive halving over the same grid, on the same 8:2 split as the grid search
(core.matching.matcher), scored the same way (coarse tree by F2, forest by F0.5 on the
validation part). Two savings:

1. Tree reuse. scikit-learn grows a tree with ``max_leaf_nodes`` best first and numbers its
   nodes in the order they are created (the children of the k-th split are nodes 2k + 1 and
   2k + 2), so the tree with K leaves is the first 2K - 1 nodes of a larger tree grown with
   the same seed on the same rows (the nodes beyond cut off, their parents leaves); and a
   forest's first n trees are the forest of n trees with that seed. One fit per positive
   weight (a "family") at its largest max_splits and n_trees scores every grid point of that
   weight, exactly as fitting each point would (``check_prefix`` guards the numbering).
   The binned coarse tree (core.matching.binned) is numbered depth first; it is cut by its
   split order, replayed from the stored gains, with the same effect.
2. Successive halving over the weights. With sizes free, a rung fits each remaining family
   once and scores it by its best point; rung r of R trains on the first
   n_max / eta^(R - 1 - r) rows of the grid's training part (nested, at least ``min_rows``)
   and keeps the best ceil(k / eta) of k families, until one is left; the last rung, on all
   n_max rows (the grid's training size), picks that family's best size, with the grid's
   scores. So the search picks what the grid picks whenever the grid's best weight ranks
   first on the smaller rungs. Fast preset: 3 coarse weights x 3 sizes and 2 forest weights
   x 2 sizes are 5 fits on 1/3 of the rows and 2 on all of them, instead of 13 on all.

In this process the fits of a rung run on up to ``n_jobs`` threads at once (a coarse tree
fits on one core; scikit-learn's tree builder releases the GIL), in workers one a task; the
result is the same either way. Deterministic: seeds from the config, ties by grid order.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from core.matching.estimators import fbeta, make_estimator


def n_rungs(k: int, eta: int) -> int:
    """Rungs that take k points down to one, keeping ceil(k / eta) per rung."""
    r = 0
    while k > 1:
        k, r = math.ceil(k / eta), r + 1
    return r


def rung_rows(n_max: int, rungs: int, eta: int, min_rows: int) -> list[int]:
    """Training rows of each rung: n_max / eta^(rungs - 1 - r), at least min(min_rows, n_max)."""
    return [max(min(min_rows, n_max), n_max // eta ** (rungs - 1 - r)) for r in range(rungs)]


def check_prefix(est: Any) -> None:
    """The best-first numbering that tree reuse relies on: the k-th split (in the order the
    builder made them) created nodes 2k + 1 and 2k + 2 (raises RuntimeError otherwise)."""
    t = est.tree_
    inner = np.flatnonzero(t.children_left >= 0)
    left = np.sort(t.children_left[inner])
    if not (np.array_equal(left, 2 * np.arange(len(inner)) + 1)
            and np.array_equal(t.children_right[inner], t.children_left[inner] + 1)):
        raise RuntimeError("scikit-learn no longer numbers tree nodes best first: "
                           "use matcher.search 'grid'")


def pruned_proba(est: Any, X: np.ndarray, max_splits: int) -> np.ndarray:
    """Positive-class probability (M,) of rows X (M, F) float32 in ``est``'s tree cut to its
    first ``max_splits`` splits: what a tree fitted with max_leaf_nodes = max_splits + 1
    (same seed, same rows) predicts."""
    from core.matching.trees import descend

    t = est.tree_
    left = t.children_left
    v = t.value[:, 0, :].astype(np.float64)
    classes = list(est.classes_)
    pos = v[:, classes.index(1)] if 1 in classes else np.zeros(len(v))
    pos = pos / np.maximum(v.sum(axis=1), 1e-300)
    inner = (left >= 0) & (left < 2 * int(max_splits) + 1)
    return pos[descend(left, t.children_right, t.feature, t.threshold, inner, X)]


def _family_task(item: tuple[tuple[Any, ...], list[tuple[int, int]]], X: np.ndarray,
                 y: np.ndarray, X_va: np.ndarray, y_va: np.ndarray, cfg: Mapping[str, Any],
                 n_jobs: int | None, dim2d: int = 0) -> list[tuple[float, float, float]]:
    """One family: fit ``spec`` (the largest tree / forest of one positive weight) on X, y;
    (F-beta, precision, recall) on the validation rows of each (n_trees, max_splits) point,
    from the fitted trees cut to that size (F2 for the coarse tree, F0.5 for the forest)."""
    spec, points = item
    from core.matching.binned import BinnedTreeClassifier

    m = make_estimator(spec, cfg, n_jobs, dim2d).fit(X, y)
    if isinstance(m, BinnedTreeClassifier):
        # numbered depth first, cut by the replayed split order (core.matching.binned)
        return [fbeta(y_va, m.pruned_proba(X_va, splits) > 0.5, 2.0) for _, splits in points]
    trees = [m] if spec[0] == "tree" else list(m.estimators_)
    for est in trees:
        check_prefix(est)
    beta = 2.0 if spec[0] == "tree" else 0.5
    cum: dict[int, np.ndarray] = {}  # max_splits -> (T + 1, M) running sums over trees
    out = []
    for nt, splits in points:
        if splits not in cum:
            probs = [pruned_proba(e, X_va, splits) for e in trees]
            cum[splits] = np.concatenate([np.zeros((1, len(X_va))),
                                          np.cumsum(probs, axis=0)])
        out.append(fbeta(y_va, cum[splits][nt] / nt > 0.5, beta))
    return out


Point = tuple[int, int, float]  # (n_trees (1 for the coarse tree), max_splits, positive_weight)


def _family(stage: str, points: Sequence[Point], w: float, seed: int
            ) -> tuple[tuple[Any, ...], list[tuple[int, int]]]:
    """The family of weight ``w``: (the spec of its largest tree / forest, its points'
    (n_trees, max_splits) in grid order)."""
    mine = [p for p in points if p[2] == w]
    nt, splits = max(p[0] for p in mine), max(p[1] for p in mine)
    spec = ("tree", splits, w, seed) if stage == "coarse" else ("forest", nt, splits, w, seed)
    return spec, [(p[0], p[1]) for p in mine]


def halving_search(X: np.ndarray, y: np.ndarray, tr: np.ndarray, va: np.ndarray,
                   grid_c: Sequence[tuple[int, float]], grid_f: Sequence[Point],
                   cfg: Mapping[str, Any], par: Any, n_jobs: int | None,
                   say: Callable[[str, float], None], dim2d: int = 0
                   ) -> tuple[list[dict[str, Any]], list[dict[str, Any]], dict[str, Any],
                              dict[str, Any]]:
    """Successive halving (module docstring) of the coarse grid ``grid_c`` (max_splits,
    positive_weight) and the fine grid ``grid_f`` (n_trees, max_splits, positive_weight) on
    the training rows ``tr`` (a random order) and validation rows ``va`` of X (M, F) float32,
    y (M,), whose first ``dim2d`` columns are the image descriptor's. A one-point grid is not
    searched. ``par``: a core.parallel.Parallel.

    Sizes come free with tree reuse, so the rungs eliminate positive weights (families): a
    family's score is its best point's; after E = n_rungs(families, eta) smaller rungs one
    family is left, and a last rung on all of ``tr`` picks its best size.

    Returns (coarse results, fine results, best coarse, best fine): one record per point and
    rung (with its rung and rows), the best as the grid search reports them."""
    eta, min_rows = int(cfg["halving"]["eta"]), int(cfg["halving"]["min_rows"])
    seed = int(cfg["seed"])
    points: dict[str, list[Point]] = {
        "coarse": [(1, int(s), float(w)) for s, w in grid_c] if len(grid_c) > 1 else [],
        "fine": [(int(n), int(s), float(w)) for n, s, w in grid_f] if len(grid_f) > 1 else []}
    alive = {k: list(dict.fromkeys(p[2] for p in v)) for k, v in points.items()}  # weights
    need = {k: n_rungs(len(alive[k]), eta) + 1 if points[k] else 0 for k in points}
    R = max(need.values())
    rows = rung_rows(len(tr), R, eta, min_rows) if R else []
    threads = (os.cpu_count() or 1) if n_jobs == -1 else max(1, int(n_jobs or 1))
    results: dict[str, list[dict[str, Any]]] = {"coarse": [], "fine": []}
    best: dict[str, dict[str, Any]] = {}
    X_va, y_va = X[va], y[va]
    for r, n in enumerate(rows):
        say(f"matcher: halving rung {r + 1}/{R}", r / R)
        stages = [k for k in ("coarse", "fine") if need[k] and r >= R - need[k]]
        items = [(k, _family(k, points[k], w, seed)) for k in stages for w in alive[k]]
        part = tr[:n]
        shared = {"X": X[part], "y": y[part], "X_va": X_va, "y_va": y_va, "cfg": cfg,
                  "n_jobs": n_jobs, "dim2d": dim2d}
        got = par.map(_family_task, [fam for _, fam in items], shared, threads=threads)
        del shared
        fam_score: dict[tuple[str, float], float] = {}
        for (k, (spec, pts)), fs in zip(items, got, strict=True):
            w = float(spec[-2])
            for (nt, splits), (f, pr, rc) in zip(pts, fs, strict=True):
                rec = {"rung": r, "rows": n, "max_splits": splits, "positive_weight": w,
                       "f2" if k == "coarse" else "f05": f, "precision": pr, "recall": rc}
                results[k].append(rec if k == "coarse" else {"n_trees": nt} | rec)
                if f > fam_score.get((k, w), -1.0):  # the first of equal scores stays
                    fam_score[(k, w)] = f
                    if r == R - 1:
                        best[k] = results[k][-1]
        for k in stages:
            order = np.argsort([-fam_score[(k, w)] for w in alive[k]], kind="stable")
            alive[k] = [alive[k][i] for i in order[:math.ceil(len(order) / eta)]]
    for k, grid in (("coarse", [(1, *g) for g in grid_c]), ("fine", list(grid_f))):
        if k not in best:
            g = grid[0]
            best[k] = ({"n_trees": g[0]} if k == "fine" else {}) | {"max_splits": g[1],
                                                                    "positive_weight": g[2]}
    return results["coarse"], results["fine"], best["coarse"], best["fine"]
