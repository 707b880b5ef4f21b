"""A histogram-binned classification tree for the coarse stage (``matcher.coarse.builder:
"binned"``, beyond the paper; the paper preset keeps scikit-learn's exact tree).

The exact tree (DecisionTreeClassifier) sorts every feature's values at every node: on the
7-Scenes every-5th scene's 160k rows x 160 features, 1,023 splits take 26 s on one core. This
tree grows the same way (best first, ``max_splits`` splits, class-weighted Gini gain) but
chooses each split among at most 255 thresholds per feature: the training rows' quantiles.
It is grown by scikit-learn's histogram gradient boosting with one iteration: at the first
iteration every row's hessian is the same up to its weight, so the gain
G_L^2 / H_L + G_R^2 / H_R of a split is the weighted variance reduction of the label, i.e.
the weighted Gini gain. The features are binned here (unweighted quantiles of a row subsample):
scikit-learn's own binner takes weighted percentiles in a Python loop when weights are given
(~0.5 s per feature on 200k rows). The fitted tree is stored like an exact one (thresholds in
feature units, leaves holding the class-weighted positive fraction of their training rows), so
maps, the product traversal and the compiled evaluator do not know the difference.

Deterministic: the subsample and the tree depend on the seed and the rows only (the histograms
are summed per feature, so the thread count does not change them).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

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
        from sklearn.ensemble import HistGradientBoostingClassifier
        from threadpoolctl import threadpool_limits

        X = np.asarray(X, np.float32)
        y = np.asarray(y).astype(np.int8)
        edges = bin_edges(X, np.random.default_rng(self.seed))
        codes = bin_codes(X, edges)
        hgb = HistGradientBoostingClassifier(
            max_iter=1, learning_rate=1.0, max_leaf_nodes=self.max_splits + 1, max_depth=None,
            min_samples_leaf=1, l2_regularization=0.0, max_bins=N_BINS, early_stopping=False,
            class_weight={0: 1.0, 1: self.positive_weight}, random_state=self.seed)
        with threadpool_limits(limits=self.n_threads, user_api="openmp"):
            hgb.fit(codes, y)
        nodes = _predictor_nodes(hgb)
        inner = ~nodes["is_leaf"].astype(bool)
        feat = np.where(inner, nodes["feature_idx"].astype(np.int64), 0)
        left = np.where(inner, nodes["left"].astype(np.int64), -1)
        right = np.where(inner, nodes["right"].astype(np.int64), -1)
        # code <= t  iff  code <= floor(t)  iff  x <= edges[floor(t)]
        thr = np.full(len(nodes), -2.0)
        for i in np.flatnonzero(inner):
            e = edges[feat[i]]
            k = int(np.floor(nodes["num_threshold"][i]))
            thr[i] = float(e[k]) if k < len(e) else np.inf
        gain = np.where(inner, nodes["gain"].astype(np.float64), -np.inf)
        tree = NodeArrays(left, right, feat, thr, np.zeros((len(nodes), 1, 2)),
                          int(nodes["depth"].max()), gain)
        leaf = _apply(tree, X)
        w = np.where(y == 1, self.positive_weight, 1.0)
        value = np.zeros((len(nodes), 1, 2))
        value[:, 0, 0] = np.bincount(leaf, w * (y == 0), minlength=len(nodes))
        value[:, 0, 1] = np.bincount(leaf, w * (y == 1), minlength=len(nodes))
        for i in np.flatnonzero(inner)[::-1]:  # children come after their parent
            value[i] = value[left[i]] + value[right[i]]
        self.tree_ = NodeArrays(left, right, feat, thr, value, tree.max_depth, gain)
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
        cut = replace(t, children_left=np.where(rank < max_splits, t.children_left, -1))
        v = t.value[_apply(cut, np.asarray(X, np.float32)), 0, :]
        return v[:, 1] / np.maximum(v.sum(axis=1), 1e-300)

    def _fitted(self) -> NodeArrays:
        if self.tree_ is None:
            raise RuntimeError("BinnedTreeClassifier is not fitted")
        return self.tree_

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(M, 2) class probabilities of rows X (M, F)."""
        t = self._fitted()
        v = t.value[_apply(t, np.asarray(X, np.float32)), 0, :]
        return v / np.maximum(v.sum(axis=1, keepdims=True), 1e-300)

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(M,) labels: 1 where the positive probability exceeds 0.5."""
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int64)


def _predictor_nodes(hgb: Any) -> np.ndarray:
    """The one tree of a fitted one-iteration HistGradientBoostingClassifier (its node
    records); raises RuntimeError when scikit-learn no longer stores it so."""
    try:
        nodes = hgb._predictors[0][0].nodes
        for field in ("feature_idx", "num_threshold", "left", "right", "is_leaf", "depth",
                      "gain"):
            _ = nodes[field]
    except (AttributeError, IndexError, KeyError, ValueError) as e:
        raise RuntimeError("scikit-learn's histogram gradient boosting no longer stores its "
                           "trees as expected: use matcher.coarse.builder 'exact'") from e
    return nodes


def _apply(tree: NodeArrays, X: np.ndarray) -> np.ndarray:
    """(M,) leaf node of each row of X (M, F) float32."""
    node = np.zeros(len(X), np.int64)
    rows = np.arange(len(X))
    left, right, feat, thr = tree.children_left, tree.children_right, tree.feature, tree.threshold
    while rows.size:
        nd = node[rows]
        inner = left[nd] >= 0
        rows, nd = rows[inner], nd[inner]
        go_left = X[rows, feat[nd]] <= thr[nd]
        node[rows] = np.where(go_left, left[nd], right[nd])
    return node
