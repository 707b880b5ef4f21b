"""A histogram-binned random forest for the fine stage (``matcher.fine.builder: "binned"``,
beyond the paper; the paper preset keeps scikit-learn's exact forest).

scikit-learn's RandomForestClassifier sorts the node's values of every feature it tries at
every node; on the 7-Scenes every-5th scene's 202k rows x 160 features a forest of 30 trees
with up to 8,192 leaves takes ~28 s on two cores, and a map build fits four of them (two
search rungs, the final fit, the calibration's fold matcher). This forest grows each tree the
same way (a bootstrap sample, best first, ``max_splits`` splits, class-weighted Gini gain,
``max_features`` features drawn per node) but chooses each split among at most 255
thresholds per feature (``matcher.fine.bins``: codes per feature of the image descriptor's
columns and of the scan descriptor's, 256 each by default), the training rows' quantiles, from
a histogram of the node's codes (core.matching.forestkernel, compiled). Trees are stored like
exact ones (thresholds in feature units, leaves the class-weighted positive fraction of their
in-bag rows), so maps, the search's tree reuse and the compiled evaluator are unchanged.

Deterministic: tree t's bootstrap sample and feature draws come from the generator seeded
(seed, t) alone, so a forest is the same whichever task, process or thread grows which tree.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.errors import InvalidInputError
from core.matching.binned import NodeArrays
from core.matching.defaults import MAX_BINS

N_BINS = 256          # codes per feature at most by default (uint8; up to 65,536: uint16)
BIN_ROWS = 100_000    # rows the thresholds are taken from (subsampled, seeded)
TIE = 1e-7            # values closer than this are one value (scikit-learn's FEATURE_THRESHOLD)


def split_edges(values: np.ndarray, n_bins: int = N_BINS) -> np.ndarray:
    """The increasing float32 thresholds (<= n_bins - 1) of one feature's ``values`` (n,):
    midpoints of gaps between consecutive distinct values wider than TIE (scikit-learn's
    exact tree neither splits closer values: on L2-normalised SIFT a value such as 1/512
    comes in thousands of copies a few 1e-8 apart), the gaps nearest to the n_bins quantiles."""
    s = np.sort(np.asarray(values, np.float32))
    p = np.flatnonzero(np.diff(s.astype(np.float64)) > TIE)  # a gap between s[p], s[p + 1]
    if len(p) > n_bins - 1:
        target = np.linspace(0, len(s), n_bins + 1)[1:-1]  # rows left of each quantile
        hi = np.clip(np.searchsorted(p + 1, target), 0, len(p) - 1)
        lo = np.maximum(hi - 1, 0)
        pick = np.where(np.abs(p[lo] + 1 - target) < np.abs(p[hi] + 1 - target), lo, hi)
        p = p[np.unique(pick)]
    left, right = s[p], s[p + 1]
    mid = ((left.astype(np.float64) + right) / 2).astype(np.float32)
    return np.where(mid >= right, left, mid)  # float32 rounding: never the right value


def column_bins(n_features: int, dim2d: int, bins: int | Sequence[int]) -> np.ndarray:
    """(n_features,) int64 codes per feature: ``bins`` for every column, or (codes of the first
    ``dim2d`` columns, codes of the rest)."""
    if isinstance(bins, int | np.integer):
        out = np.full(n_features, int(bins), np.int64)
    else:
        b2, b3 = (int(b) for b in bins)
        out = np.where(np.arange(n_features) < dim2d, b2, b3).astype(np.int64)
    if len(out) and (out.min() < 2 or out.max() > MAX_BINS):
        raise InvalidInputError(f"codes per feature must be in [2, {MAX_BINS}], got {bins!r}")
    return out


@dataclass(frozen=True)
class Binning:
    """Quantile thresholds of a training set and its rows' codes. edges: per feature, the
    increasing float32 thresholds; codes: (M, F) uint8, or uint16 where a feature has more
    than 256 codes (code <= k iff x <= edges[k])."""

    edges: list[np.ndarray]
    codes: np.ndarray

    def flat_edges(self) -> tuple[np.ndarray, np.ndarray]:
        """All features' thresholds in one float32 array and where each feature's start."""
        sizes = np.array([len(e) for e in self.edges], np.int64)
        first = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        flat = np.concatenate(self.edges) if len(self.edges) else np.zeros(0, np.float32)
        return flat.astype(np.float32), first

    @classmethod
    def of(cls, X: np.ndarray, seed: int, max_rows: int = BIN_ROWS,
           n_bins: np.ndarray | None = None) -> Binning:
        """The binning of rows X (M, F) float32: ``split_edges`` of each feature over at most
        ``max_rows`` rows (a subsample seeded ``seed``), into ``n_bins`` (F,) codes per feature
        (default N_BINS each)."""
        X = np.asarray(X, np.float32)
        nb = np.full(X.shape[1], N_BINS, np.int64) if n_bins is None else np.asarray(n_bins)
        dtype = np.uint8 if nb.size == 0 or nb.max() <= 256 else np.uint16
        rows = X
        if len(X) > max_rows:
            pick = np.random.default_rng(seed).choice(len(X), max_rows, replace=False)
            rows = X[np.sort(pick)]
        edges, codes = [], np.empty(X.shape, dtype, order="F")
        for f0 in range(0, X.shape[1], 16):  # 16 columns at a time made contiguous
            sub = np.asfortranarray(rows[:, f0:f0 + 16])
            block = np.asfortranarray(X[:, f0:f0 + 16])
            for j in range(block.shape[1]):
                e = split_edges(sub[:, j], int(nb[f0 + j]))
                edges.append(e)
                codes[:, f0 + j] = np.searchsorted(e, block[:, j], side="left")
        return cls(edges, codes)


@dataclass(frozen=True)
class BinnedTree:
    """One fitted tree: ``tree_`` in scikit-learn's layout (what TreeEnsemble.from_sklearn and
    core.matching.search read) and ``classes_``."""

    tree_: NodeArrays
    classes_: np.ndarray


def n_features_per_split(max_features: Any, n_features: int) -> int:
    """scikit-learn's reading of ``max_features`` ("sqrt", "log2", None, an int or a fraction)."""
    if max_features is None:
        return n_features
    if max_features == "sqrt":
        return max(1, int(np.sqrt(n_features)))
    if max_features == "log2":
        return max(1, int(np.log2(n_features)))
    if isinstance(max_features, bool) or not isinstance(max_features, int | float):
        raise InvalidInputError(f"matcher.fine.max_features must be 'sqrt', 'log2', null, an "
                                f"integer or a fraction, got {max_features!r}")
    if isinstance(max_features, int):
        return max(1, min(n_features, max_features))
    return max(1, int(float(max_features) * n_features))


class BinnedForestClassifier:
    """Trees ``first`` .. ``n_estimators`` - 1 of a binned random forest (module docstring)
    with ``max_splits`` splits each and class weights {0: 1, 1: positive_weight}; the
    scikit-learn estimator surface the matcher uses (fit, predict_proba, estimators_,
    classes_). Trees are grown on ``n_threads`` threads (the compiled growth releases the GIL).
    ``bins``: codes per feature, one count or (the first ``dim2d`` columns', the rest's)."""

    def __init__(self, n_estimators: int, max_splits: int, positive_weight: float,
                 max_features: Any, min_samples_leaf: int, seed: int, first: int = 0,
                 n_threads: int = 1, bootstrap: bool = True,
                 bins: int | Sequence[int] = N_BINS, dim2d: int = 0) -> None:
        self.bins = bins if isinstance(bins, int) else tuple(int(b) for b in bins)
        self.dim2d = int(dim2d)
        self.bootstrap = bool(bootstrap)
        self.n_estimators = int(n_estimators)
        self.max_splits = int(max_splits)
        self.positive_weight = float(positive_weight)
        self.max_features = max_features
        self.min_samples_leaf = int(min_samples_leaf)
        self.seed = int(seed)
        self.first = int(first)
        self.n_threads = max(1, int(n_threads))
        self.classes_ = np.array([0, 1])
        self.estimators_: list[BinnedTree] = []

    def fit(self, X: np.ndarray, y: np.ndarray, binning: Binning | None = None
            ) -> BinnedForestClassifier:
        """X: (M, F) float32 rows; y: (M,) labels in {0, 1}; ``binning``: X's binning when
        already computed (``Binning.of(X, seed, n_bins=...)``: the same forest, without
        binning again)."""
        b = binning or Binning.of(X, self.seed,
                                  n_bins=column_bins(np.shape(X)[1], self.dim2d, self.bins))
        y = np.asarray(y).astype(np.int8)
        n_bins = np.array([len(e) + 1 for e in b.edges], np.int64)
        k = n_features_per_split(self.max_features, b.codes.shape[1])
        ts = range(self.first, self.n_estimators)
        if self.n_threads > 1 and len(ts) > 1:
            with ThreadPoolExecutor(self.n_threads) as pool:
                self.estimators_ = list(pool.map(lambda t: self._tree(t, b, y, n_bins, k), ts))
        else:
            self.estimators_ = [self._tree(t, b, y, n_bins, k) for t in ts]
        return self

    def _tree(self, t: int, b: Binning, y: np.ndarray, n_bins: np.ndarray, k: int
              ) -> BinnedTree:
        from core.matching.forestkernel import grow

        rng = np.random.default_rng([self.seed, t])
        m = len(y)
        cw = np.where(y == 1, self.positive_weight, 1.0)
        if self.bootstrap:  # as scikit-learn (>= 1.6): rows drawn in proportion to their
            # class weight, the tree weighted by the draws' counts only
            count = np.bincount(rng.choice(m, m, p=cw / cw.sum()), minlength=m).astype(float)
            w1, w0 = count * (y == 1), count * (y == 0)
        else:
            w1, w0 = cw * (y == 1), cw * (y == 0)
        rows = np.flatnonzero(w0 + w1)
        left, right, feat, code, code_r, W0, W1, gain, depth = grow(
            b.codes, w0, w1, rows, n_bins, self.max_splits + 1, k, self.min_samples_leaf,
            int(rng.integers(0, 2**63 - 1)))
        inner = left >= 0
        thr = np.full(len(left), -2.0)
        # the middle of the node's gap: between the edges above its last code on the left
        # and below its first code on the right (the partition of the rows is the same)
        flat, first = b.flat_edges()
        at = first[feat[inner]]
        lo, hi = flat[at + code[inner]], flat[at + code_r[inner] - 1]
        mid = ((lo.astype(np.float64) + hi.astype(np.float64)) / 2).astype(np.float32)
        thr[inner] = np.minimum(np.maximum(mid, lo), hi).astype(np.float64)
        value = np.stack([W0, W1], axis=1)[:, None, :]
        return BinnedTree(NodeArrays(left, right, np.where(inner, feat, -2), thr, value,
                                     int(depth), gain), self.classes_)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(M, 2) mean over trees of the leaves' class fractions, rows X (M, F)."""
        from core.matching.trees import descend

        X = np.asarray(X, np.float32)
        p = np.zeros(len(X))
        for est in self.estimators_:
            t = est.tree_
            v = t.value[descend(t.children_left, t.children_right, t.feature, t.threshold,
                                t.children_left >= 0, X), 0, :]
            p += v[:, 1] / np.maximum(v.sum(axis=1), 1e-300)
        p /= max(len(self.estimators_), 1)
        return np.stack([1.0 - p, p], axis=1)


def trees_of(forests: Sequence[BinnedForestClassifier]) -> list[BinnedTree]:
    """The trees of forests fitted in slices, in order."""
    return [t for f in forests for t in f.estimators_]
