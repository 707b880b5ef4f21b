"""A histogram-binned classification tree for the coarse stage (``matcher.coarse.builder:
"binned"``, beyond the paper; the paper preset keeps scikit-learn's exact tree).

The exact tree (DecisionTreeClassifier) sorts every feature's values at every node: on the
7-Scenes every-5th scene's 160k rows x 160 features, 1,023 splits take 26 s on one core. This
tree grows the same way (best first, ``max_splits`` splits, class-weighted Gini gain) but
chooses each split among at most 255 thresholds per feature: the training rows' quantiles.
It is grown by the tree grower of scikit-learn's histogram gradient boosting at the first
iteration of the log-loss: there every row's hessian is the same up to its weight, so the gain
G_L^2 / H_L + G_R^2 / H_R of a split is the weighted variance reduction of the label, i.e.
the weighted Gini gain. The features are binned here (unweighted quantiles of a row subsample)
and handed to the grower as codes: the estimator around it would copy the rows to float64
twice and take weighted percentiles in a Python loop (~0.5 s per feature on 200k rows). The
grower is private API of scikit-learn, guarded (a RuntimeError names the exact builder). The
fitted tree is stored like an exact one (thresholds in
feature units, leaves holding the class-weighted positive fraction of their training rows), so
maps, the product traversal and the compiled evaluator do not know the difference.

Deterministic: the subsample and the tree depend on the seed and the rows only (the histograms
are summed per feature, so the thread count does not change them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from core.matching.trees import descend

N_BINS = 255          # thresholds per feature at most (codes 0..254, one bin is sklearn's NaN)
BIN_ROWS = 100_000    # rows the quantiles are taken from (subsampled, seeded)


@dataclass(frozen=True)
class NodeArrays:
    """A fitted tree in scikit-learn's ``tree_`` layout (what TreeEnsemble.from_sklearn
    reads). children_*: (n,) int64, -1 at leaves; feature: (n,) int64; threshold: (n,)
    float64 (go left when x <= threshold); value: (n, 1, 2) class-weighted (negative,
    positive) row counts."""

    children_left: np.ndarray
    children_right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    value: np.ndarray
    max_depth: int
    gain: np.ndarray  # (n,) the split's gain at inner nodes (what the builder ordered them by)

    @property
    def node_count(self) -> int:
        return len(self.children_left)


def bin_edges(X: np.ndarray, rng: np.random.Generator, n_bins: int = N_BINS,
              max_rows: int = BIN_ROWS) -> list[np.ndarray]:
    """Per feature, the increasing distinct thresholds (<= n_bins - 1, float32) that cut its
    values into at most n_bins quantile bins (of at most ``max_rows`` rows of X (M, F))."""
    rows = X if len(X) <= max_rows else X[np.sort(rng.choice(len(X), max_rows, replace=False))]
    q = np.quantile(rows, np.linspace(0.0, 1.0, n_bins + 1)[1:-1], axis=0, method="lower")
    return [np.unique(q[:, f]).astype(np.float32) for f in range(X.shape[1])]


def bin_codes(X: np.ndarray, edges: list[np.ndarray]) -> np.ndarray:
    """(M, F) uint8 codes: code = number of edges below x, so code <= k iff x <= edges[k]."""
    out = np.empty(X.shape, np.uint8, order="F")
    for f0 in range(0, X.shape[1], 16):  # 16 columns at a time made contiguous
        block = np.asfortranarray(X[:, f0:f0 + 16])
        for j, e in enumerate(edges[f0:f0 + 16]):
            out[:, f0 + j] = np.searchsorted(e, block[:, j], side="left")
    return out


class BinnedTreeClassifier:
    """Best-first tree with ``max_splits`` splits, class weights {0: 1, 1: positive_weight},
    on binned features (module docstring); the scikit-learn estimator surface the matcher
    uses (fit, predict, predict_proba, tree_, classes_)."""

    def __init__(self, max_splits: int, positive_weight: float, seed: int,
                 n_threads: int | None = None) -> None:
        self.max_splits = int(max_splits)
        self.positive_weight = float(positive_weight)
        self.seed = int(seed)
        self.n_threads = n_threads
        self.classes_ = np.array([0, 1])
        self.tree_: NodeArrays | None = None

    def fit(self, X: np.ndarray, y: np.ndarray) -> BinnedTreeClassifier:
        """X: (M, F) float32 rows; y: (M,) labels in {0, 1}."""
        X = np.asarray(X, np.float32)
        y = np.asarray(y).astype(np.int8)
        edges = bin_edges(X, np.random.default_rng(self.seed))
        w = np.where(y == 1, self.positive_weight, 1.0)
        left, right, feat, code, gain, depth = _grow(bin_codes(X, edges), y, w, edges,
                                                     self.max_splits + 1, self.n_threads)
        inner = left >= 0
        # code <= k  iff  x <= edges[k]
        thr = np.full(len(left), -2.0)
        thr[inner] = [float(edges[f][k]) if k < len(edges[f]) else np.inf
                      for f, k in zip(feat[inner], code[inner], strict=True)]
        leaf = descend(left, right, feat, thr, inner, X)
        value = np.zeros((len(left), 1, 2))
        value[:, 0, 0] = np.bincount(leaf, w * (y == 0), minlength=len(left))
        value[:, 0, 1] = np.bincount(leaf, w * (y == 1), minlength=len(left))
        for i in np.flatnonzero(inner)[::-1]:  # children come after their parent
            value[i] = value[left[i]] + value[right[i]]
        self.tree_ = NodeArrays(left, right, feat, thr, value, depth, gain)
        return self

    def split_order(self) -> np.ndarray:
        """Inner node ids in the order the builder split them: best first, the leaf of
        largest gain next (scikit-learn's grower pops its heap so), replayed from the gains."""
        import heapq

        t = self._fitted()
        order: list[int] = []
        heap = [(-t.gain[0], 0)] if t.children_left[0] >= 0 else []
        while heap:
            _, i = heapq.heappop(heap)
            order.append(i)
            for c in (int(t.children_left[i]), int(t.children_right[i])):
                if t.children_left[c] >= 0:
                    heapq.heappush(heap, (-t.gain[c], c))
        return np.asarray(order, np.int64)

    def pruned_proba(self, X: np.ndarray, max_splits: int) -> np.ndarray:
        """Positive-class probability (M,) of rows X (M, F) in this tree cut to its first
        ``max_splits`` splits (``split_order``): the tree this builder grows with that many
        (same rows and seed), its leaves the class-weighted positive fraction."""
        t = self._fitted()
        rank = np.full(t.node_count, np.iinfo(np.int64).max)
        order = self.split_order()
        rank[order] = np.arange(len(order))
        inner = (t.children_left >= 0) & (rank < max_splits)
        v = t.value[descend(t.children_left, t.children_right, t.feature, t.threshold, inner,
                            np.asarray(X, np.float32)), 0, :]
        return v[:, 1] / np.maximum(v.sum(axis=1), 1e-300)

    def _fitted(self) -> NodeArrays:
        if self.tree_ is None:
            raise RuntimeError("BinnedTreeClassifier is not fitted")
        return self.tree_

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(M, 2) class probabilities of rows X (M, F)."""
        t = self._fitted()
        v = t.value[descend(t.children_left, t.children_right, t.feature, t.threshold,
                            t.children_left >= 0, np.asarray(X, np.float32)), 0, :]
        return v / np.maximum(v.sum(axis=1, keepdims=True), 1e-300)

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(M,) labels: 1 where the positive probability exceeds 0.5."""
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int64)


def _grow(codes: np.ndarray, y: np.ndarray, w: np.ndarray, edges: list[np.ndarray],
          max_leaf_nodes: int, n_threads: int | None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Grow the tree on codes (M, F) uint8 (Fortran order) with scikit-learn's histogram
    tree grower at the first iteration of the log-loss from the weighted prior p0 (gradient
    w (p0 - y), hessian w p0 (1 - p0): gains are weighted Gini gains). Returns, per node in
    preorder (children after their parent): left, right (-1 at leaves), feature, the last
    code that goes left, the split's gain (-inf at leaves), and the tree's depth. Raises
    RuntimeError when scikit-learn's grower is no longer as expected."""
    try:
        from sklearn.ensemble._hist_gradient_boosting.grower import TreeGrower
    except ImportError as e:  # a private module: guard its use
        raise RuntimeError(_MOVED) from e
    p0 = float(np.sum(w * y) / np.sum(w))
    grower = TreeGrower(
        np.asfortranarray(codes), (w * (p0 - y)).astype(np.float32),
        (w * p0 * (1.0 - p0)).astype(np.float32), max_leaf_nodes=max_leaf_nodes,
        min_samples_leaf=1, l2_regularization=0.0, n_bins=N_BINS + 1,
        n_bins_non_missing=np.array([len(e) + 1 for e in edges], np.uint32),
        has_missing_values=False, n_threads=n_threads)
    grower.grow()
    rows: list[list[Any]] = []
    stack: list[tuple[Any, int, int, int]] = [(grower.root, -1, 0, 0)]  # node, parent, side
    while stack:
        node, parent, side, depth = stack.pop()
        i = len(rows)
        if parent >= 0:
            rows[parent][side] = i
        if node.is_leaf:
            rows.append([-1, -1, 0, 0, -np.inf, depth])
            continue
        try:
            info = node.split_info
            rows.append([-1, -1, int(info.feature_idx), int(info.bin_idx), float(info.gain),
                         depth])
            kids = (node.left_child, node.right_child)
        except AttributeError as e:
            raise RuntimeError(_MOVED) from e
        stack.append((kids[1], i, 1, depth + 1))  # the left child is visited first
        stack.append((kids[0], i, 0, depth + 1))
    a = np.array([r[:4] for r in rows], np.int64)
    gain = np.array([r[4] for r in rows], np.float64)
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3], gain, int(max(r[5] for r in rows))


_MOVED = ("scikit-learn's histogram tree grower is no longer as expected: use "
          "matcher.coarse.builder 'exact'")
