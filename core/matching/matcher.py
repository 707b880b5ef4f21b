"""The Descriptor-Matcher (paper, Sec. 3.3): a binary classifier of concatenated
(2D descriptor, 3D descriptor) rows. Coarse stage: one classification tree; fine stage: a
random forest; both Gini (the coarse tree exact, as scikit-learn grows it, or with
``coarse.builder: "binned"`` over quantile thresholds: core.matching.binned).
Hyper-parameters (class weight = classification cost, maximum splits = max leaf nodes - 1,
number of trees) are chosen by grid search on an 8:2 split:
the coarse tree by F2 (it is a recall-oriented filter), the forest by F0.5 (tuned for
precision, as the paper's fine matcher). The final fit uses all data. ``search: "halving"``
searches the same grid on the same split with fewer fits (core.matching.search: one tree or
forest per positive weight scores every size, weights eliminated on a third of the rows).

Stored as plain arrays (core.matching.trees.TreeEnsemble, .npz loaded with allow_pickle=False):
loading a map never unpickles code, unlike joblib/pickle of the sklearn objects.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.config import merge_config
from core.errors import InvalidInputError
from core.matching import search
from core.matching.defaults import MATCHER as DEFAULT_CONFIG
from core.matching.defaults import MATCHER_CUT, check_matcher_config
from core.matching.estimators import (
    fit_task,
    forest_specs,
    grid_task,
)
from core.matching.trees import TreeEnsemble
from core.parallel import Parallel


@dataclass(frozen=True)
class DescriptorMatcher:
    """Two-stage matcher over rows [desc2d (dim2d), desc3d (dim3d)]."""

    coarse: TreeEnsemble
    fine: TreeEnsemble
    dim2d: int
    dim3d: int
    report: dict[str, Any]

    def arrays(self) -> dict[str, np.ndarray]:
        out = self.coarse.arrays("coarse") | self.fine.arrays("fine")
        out["dims"] = np.array([self.dim2d, self.dim3d], np.int64)
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], report: dict[str, Any]) -> DescriptorMatcher:
        coarse, fine = TreeEnsemble.from_arrays(a, "coarse"), TreeEnsemble.from_arrays(a, "fine")
        d2, d3 = (int(v) for v in a["dims"])
        return cls(coarse, fine, d2, d3, report)

    def match_all(self, desc2d: np.ndarray, desc3d: np.ndarray) -> Scored:
        """Paper mode: coarse tree over the full N2 x N3 product, forest on survivors."""
        i2, i3 = self.coarse.product_positive(desc2d, desc3d)
        return self._forest(desc2d, desc3d, i2, i3)

    def match_candidates(self, desc2d: np.ndarray, desc3d: np.ndarray, i2: np.ndarray,
                         i3: np.ndarray, use_coarse: bool = True) -> Scored:
        """Both stages on given candidate pairs only (the fast preset's shortlist)."""
        if use_coarse and len(i2):
            c = self.coarse.predict_pairs(desc2d, desc3d, i2, i3) > MATCHER_CUT
            i2, i3 = i2[c], i3[c]
        return self._forest(desc2d, desc3d, i2, i3)

    def _forest(self, desc2d: np.ndarray, desc3d: np.ndarray, i2: np.ndarray, i3: np.ndarray
                ) -> Scored:
        p = self.fine.predict_pairs(desc2d, desc3d, i2, i3, cut=MATCHER_CUT)
        keep = p > MATCHER_CUT
        return Scored(i2[keep], i3[keep], p[keep], i2, i3)


@dataclass(frozen=True)
class Scored:
    """The Descriptor-Matcher's verdict on a query: pairs (``i2`` into the query's keypoints,
    ``i3`` into the map's 3D keypoints) with forest probability ``p`` > 0.5, and the pairs the
    coarse stage passed to the forest (``coarse_i2``, ``coarse_i3``)."""

    i2: np.ndarray
    i3: np.ndarray
    p: np.ndarray
    coarse_i2: np.ndarray
    coarse_i3: np.ndarray

    @property
    def num_scored(self) -> int:
        """Pairs the forest scored."""
        return len(self.coarse_i2)


def two_way_best(i2: np.ndarray, i3: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Indices of pairs that are the most confident for both their 2D and their 3D point
    (paper, Sec. 3.4); ties are broken by pair order."""
    if len(p) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((np.arange(len(p)), -p))
    _, first2 = np.unique(i2[order], return_index=True)
    best2 = np.zeros(len(p), bool)
    best2[order[first2]] = True
    _, first3 = np.unique(i3[order], return_index=True)
    best3 = np.zeros(len(p), bool)
    best3[order[first3]] = True
    return np.flatnonzero(best2 & best3)


def _subsample(n: int, cap: int, y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if n <= cap:
        return np.arange(n)
    idx = []
    for c in (0, 1):
        ci = np.flatnonzero(y == c)
        idx.append(rng.choice(ci, size=max(1, int(cap * len(ci) / n)), replace=False))
    return np.sort(np.concatenate(idx))


# share of a halving search's matcher training its rungs take (the rest: the final fit), for
# its progress; measured on a fresh 7-Scenes dev build: 0.63
HALVING_SHARE = 0.6


def train_matcher(X: np.ndarray, y: np.ndarray, dim2d: int,
                  config: Mapping[str, Any] | None = None,
                  progress: Callable[[str, float], None] | None = None,
                  par: Parallel | None = None) -> DescriptorMatcher:
    """Grid search on an 8:2 split, then final fit of both stages on all data. ``par``
    runs the grid points and the final fit's tasks (default: in this process); the matcher
    is the same whichever runs them.

    X: (M, dim2d + dim3d) float32 rows; y: (M,) labels in {0, 1}."""
    cfg = merge_config(DEFAULT_CONFIG, config, "matcher")
    check_matcher_config(cfg)
    X = np.asarray(X, np.float32)
    y = np.asarray(y).astype(np.int8)
    if X.ndim != 2 or len(X) != len(y) or not 0 < dim2d < X.shape[1]:
        raise InvalidInputError("X must be (M, dim2d + dim3d) with one label per row")
    if y.min() == y.max():
        raise InvalidInputError("training pairs need both positives and negatives")
    par = par or Parallel()
    rng = np.random.default_rng(int(cfg["seed"]))
    say = progress or (lambda stage, frac: None)
    t0 = time.perf_counter()

    g = _subsample(len(X), int(cfg["grid_max_samples"]), y, rng)
    perm = rng.permutation(g)
    n_val = max(1, int(len(perm) * float(cfg["val_fraction"])))
    va, tr = perm[:n_val], perm[n_val:]
    seed = int(cfg["seed"])
    # scikit-learn's own threads in this process; one thread per task in a worker
    n_jobs = int(cfg["n_jobs"]) if par.in_process else 1

    grid_c = list(itertools.product(cfg["coarse"]["max_splits"], cfg["coarse"]["positive_weight"]))
    grid_f = list(itertools.product(cfg["fine"]["n_trees"], cfg["fine"]["max_splits"],
                                    cfg["fine"]["positive_weight"]))
    # a one-point grid has nothing to choose: no validation fit (the calibration's fold matcher)
    specs = ([("tree", s, w, seed) for s, w in grid_c] if len(grid_c) > 1 else []) + \
        ([("forest", nt, s, w, seed) for nt, s, w in grid_f] if len(grid_f) > 1 else [])
    if cfg["search"] == "halving":  # the same grid, searched by core.matching.search
        specs = []
    total = len(specs) + 2
    results_c, results_f = [], []
    if specs:
        say("matcher: grid", 0.0)
        shared = {"X_tr": X[tr], "y_tr": y[tr], "X_va": X[va], "y_va": y[va], "cfg": cfg,
                  "n_jobs": n_jobs, "dim2d": dim2d}
        for step, (spec, (f, pr, rc)) in enumerate(zip(
                specs, par.imap(grid_task, specs, shared), strict=True)):
            say("matcher: grid", (step + 1) / total)
            if spec[0] == "tree":
                results_c.append({"max_splits": spec[1], "positive_weight": spec[2], "f2": f,
                                  "precision": pr, "recall": rc})
            else:
                results_f.append({"n_trees": spec[1], "max_splits": spec[2],
                                  "positive_weight": spec[3], "f05": f, "precision": pr,
                                  "recall": rc})
        del shared
    best_c = (max(results_c, key=lambda r: r["f2"]) if results_c else
              {"max_splits": grid_c[0][0], "positive_weight": grid_c[0][1]})
    best_f = (max(results_f, key=lambda r: r["f05"]) if results_f else
              {"n_trees": grid_f[0][0], "max_splits": grid_f[0][1],
               "positive_weight": grid_f[0][2]})
    halving = cfg["search"] == "halving"
    if halving:  # its rungs: the first HALVING_SHARE of the stage's progress
        results_c, results_f, best_c, best_f = search.halving_search(
            X, y, tr, va, grid_c, grid_f, cfg, par, n_jobs,
            lambda s, f: say(s, HALVING_SHARE * f), dim2d)
    search_seconds = time.perf_counter() - t0

    fit = _subsample(len(X), int(cfg["fit_max_samples"]), y, rng)
    say("matcher: final fit", HALVING_SHARE if halving else len(specs) / total)
    final = [("tree", best_c["max_splits"], best_c["positive_weight"], seed),
             *forest_specs(int(best_f["n_trees"]), best_f["max_splits"],
                           best_f["positive_weight"], seed)]
    full = len(fit) == len(X)  # every row, in order: no copy
    X_fit, y_fit = (X, y) if full else (X[fit], y[fit])
    binning = None
    if cfg["fine"].get("builder", "exact") == "binned":
        from core.matching.binnedforest import Binning, column_bins

        # once, for every slice of the forest
        binning = Binning.of(X_fit, seed, n_bins=column_bins(X.shape[1], dim2d,
                                                              cfg["fine"]["bins"]))
    # in this process the coarse tree (one core) fits beside the forest's slices (each on
    # n_jobs threads), so no core idles while it runs; the trees are the same either way
    trees = par.map(fit_task, final, {"X": X_fit, "y": y_fit, "cfg": cfg, "n_jobs": n_jobs,
                                       "binning": binning, "dim2d": dim2d},
                    threads=2 if par.in_process else 1)
    report = {
        "n_rows": len(X), "n_positive": int(y.sum()), "n_fit_rows": len(fit),
        "grid_rows": len(g), "coarse_grid": results_c, "fine_grid": results_f,
        "coarse": best_c, "fine": best_f, "train_seconds": time.perf_counter() - t0,
        "search": cfg["search"], "search_seconds": search_seconds,
    }
    say("matcher: done", 1.0)
    return DescriptorMatcher(TreeEnsemble.from_sklearn(trees[0], X.shape[1]),
                             TreeEnsemble.from_sklearn([t for ts in trees[1:] for t in ts],
                                                       X.shape[1]),
                             dim2d, X.shape[1] - dim2d, report)
