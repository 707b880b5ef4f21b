"""The Descriptor-Matcher's estimators and their fitting tasks, shared by the grid search
(core.matching.matcher) and the successive halving (core.matching.search): a spec names one
coarse tree or one forest (or a task's share of its trees); ``make_estimator`` builds it
(scikit-learn's exact learners or scanloc's binned ones), ``grid_task`` / ``fit_task`` fit it
in a worker, ``fbeta`` scores it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np


def fbeta(y: np.ndarray, pred: np.ndarray, beta: float) -> tuple[float, float, float]:
    """(F-beta, precision, recall) of boolean predictions ``pred`` (M,) against labels y (M,)."""
    tp = float(np.sum(pred & (y == 1)))
    prec = tp / max(float(pred.sum()), 1.0)
    rec = tp / max(float((y == 1).sum()), 1.0)
    b2 = beta * beta
    f = (1 + b2) * prec * rec / max(b2 * prec + rec, 1e-12)
    return f, prec, rec


# The final forest is fitted in tasks of this many trees (the last may have fewer): trees
# [a, b) of the forest are those RandomForestClassifier(n_estimators=b, random_state=seed)
# adds to a warm start of a trees, which are the forest's own trees a..b-1 (scikit-learn's
# warm start draws the earlier trees' seeds first). So the trees are the forest's, the same
# whether the tasks run in one process or on a cluster, and whatever this number.
TREES_PER_TASK = 4


def make_estimator(spec: tuple[Any, ...], cfg: Mapping[str, Any], n_jobs: int | None,
               dim2d: int = 0) -> Any:
    """A fresh scikit-learn estimator: ("tree", max_splits, positive_weight, seed) or
    ("forest", n_trees, max_splits, positive_weight, seed[, first tree of the task]), on rows
    whose first ``dim2d`` columns are the image descriptor's."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

    if spec[0] == "tree":
        _, splits, w, seed = spec
        if cfg["coarse"].get("builder", "exact") == "binned":
            from core.matching.binned import BinnedTreeClassifier

            # one OpenMP thread in a worker (n_jobs 1), all cores in this process
            return BinnedTreeClassifier(int(splits), float(w), seed,
                                        n_threads=1 if n_jobs == 1 else None)
        return DecisionTreeClassifier(criterion="gini", max_leaf_nodes=int(splits) + 1,
                                      class_weight={0: 1.0, 1: float(w)}, random_state=seed)
    nt, splits, w, seed = spec[1:5]
    fc = cfg["fine"]
    if fc.get("builder", "exact") == "binned":
        from core.matching.binnedforest import BinnedForestClassifier

        return BinnedForestClassifier(
            int(nt), int(splits), float(w), fc["max_features"], int(fc["min_samples_leaf"]),
            seed, first=int(spec[5]) if len(spec) > 5 else 0,
            n_threads=1 if n_jobs == 1 else (os.cpu_count() or 1),
            bins=tuple(fc["bins"]), dim2d=dim2d)
    return RandomForestClassifier(
        n_estimators=int(nt), criterion="gini", max_leaf_nodes=int(splits) + 1,
        class_weight={0: 1.0, 1: float(w)}, max_features=fc["max_features"],
        min_samples_leaf=int(fc["min_samples_leaf"]), n_jobs=n_jobs, random_state=seed)


def grid_task(spec: tuple[Any, ...], X_tr: np.ndarray, y_tr: np.ndarray, X_va: np.ndarray,
               y_va: np.ndarray, cfg: Mapping[str, Any], n_jobs: int | None, dim2d: int = 0
               ) -> tuple[float, float, float]:
    """One grid point: fit on the training part, (F-beta, precision, recall) on the
    validation part (F2 for the coarse tree, F0.5 for the forest)."""
    m = make_estimator(spec, cfg, n_jobs, dim2d).fit(X_tr, y_tr)
    if spec[0] == "tree":
        return fbeta(y_va, m.predict(X_va) == 1, 2.0)
    return fbeta(y_va, m.predict_proba(X_va)[:, 1] > 0.5, 0.5)


def fit_task(spec: tuple[Any, ...], X: np.ndarray, y: np.ndarray, cfg: Mapping[str, Any],
              n_jobs: int | None, binning: Any = None, dim2d: int = 0) -> list[Any]:
    """The fitted trees of one final-fit task: the coarse tree, or trees [a, b) of the forest
    for spec ("forest", b, max_splits, positive_weight, seed, a) (TREES_PER_TASK).
    ``binning``: X's core.matching.binnedforest.Binning for a binned forest (computed once
    for all tasks)."""
    m = make_estimator(spec, cfg, n_jobs, dim2d)
    if spec[0] == "tree":
        return [m.fit(X, y)]
    from core.matching.binnedforest import BinnedForestClassifier

    if isinstance(m, BinnedForestClassifier):  # its first tree is in the estimator already
        return list(m.fit(X, y, binning).estimators_)
    first = int(spec[5]) if len(spec) > 5 else 0
    if first:
        m.set_params(warm_start=True)
        m.estimators_ = [None] * first  # stands for the trees before: only their count is read
    m.fit(X, y)
    return list(m.estimators_[first:])


def forest_specs(n_trees: int, splits: int, w: float, seed: int) -> list[tuple[Any, ...]]:
    """The final forest's tasks (TREES_PER_TASK trees each, the last the rest)."""
    return [("forest", min(a + TREES_PER_TASK, n_trees), splits, w, seed, a)
            for a in range(0, n_trees, TREES_PER_TASK)]
