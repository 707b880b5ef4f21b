"""Decision trees as plain arrays: a vectorised evaluator and the exact N2 x N3 product
traversal of the coarse tree. Trained with scikit-learn, stored as .npz (no pickle).

A tree node tests ``x[feature] <= threshold`` (go left) exactly as scikit-learn does on
float32 input; leaves hold the positive-class probability.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from core.errors import InvalidInputError, MapFormatError


@dataclass(frozen=True)
class TreeEnsemble:
    """T trees packed into flat node arrays (global node ids).

    left, right: (M,) int32 children; a leaf points to itself. feature: (M,) int32.
    threshold: (M,) float32. proba: (M,) float32 positive-class probability (leaves).
    roots: (T,) int32. depth: number of steps that reaches a leaf from every root.
    """

    left: np.ndarray
    right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    proba: np.ndarray
    roots: np.ndarray
    depth: int
    n_features: int

    @property
    def n_trees(self) -> int:
        return len(self.roots)

    @property
    def n_nodes(self) -> int:
        return len(self.left)

    @classmethod
    def from_sklearn(cls, estimators: Sequence[object], n_features: int) -> TreeEnsemble:
        lefts, rights, feats, thrs, probs, roots = [], [], [], [], [], []
        offset, depth = 0, 0
        for est in estimators:
            t = est.tree_  # type: ignore[attr-defined]
            n = t.node_count
            ids = np.arange(n)
            leaf = t.children_left < 0
            left = np.where(leaf, ids, t.children_left) + offset
            right = np.where(leaf, ids, t.children_right) + offset
            v = t.value[:, 0, :].astype(np.float64)
            classes = list(est.classes_)  # type: ignore[attr-defined]
            pos = v[:, classes.index(1)] if 1 in classes else np.zeros(n)
            lefts.append(left)
            rights.append(right)
            feats.append(np.where(leaf, 0, t.feature))
            thrs.append(np.where(leaf, np.inf, t.threshold))
            probs.append(pos / np.maximum(v.sum(axis=1), 1e-12))
            roots.append(offset)
            offset += n
            depth = max(depth, int(t.max_depth))
        return cls(
            np.concatenate(lefts).astype(np.int32), np.concatenate(rights).astype(np.int32),
            np.concatenate(feats).astype(np.int32),
            np.concatenate(thrs).astype(np.float32), np.concatenate(probs).astype(np.float32),
            np.asarray(roots, np.int32), depth, int(n_features),
        )

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {
            f"{prefix}_left": self.left, f"{prefix}_right": self.right,
            f"{prefix}_feature": self.feature, f"{prefix}_threshold": self.threshold,
            f"{prefix}_proba": self.proba, f"{prefix}_roots": self.roots,
            f"{prefix}_meta": np.array([self.depth, self.n_features], np.int64),
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], prefix: str) -> TreeEnsemble:
        try:
            meta = a[f"{prefix}_meta"]
            te = cls(a[f"{prefix}_left"].astype(np.int32), a[f"{prefix}_right"].astype(np.int32),
                     a[f"{prefix}_feature"].astype(np.int32),
                     a[f"{prefix}_threshold"].astype(np.float32),
                     a[f"{prefix}_proba"].astype(np.float32),
                     a[f"{prefix}_roots"].astype(np.int32), int(meta[0]), int(meta[1]))
        except KeyError as e:
            raise MapFormatError(f"matcher arrays lack {e}") from e
        te.validate()
        _ = te.packed_nodes  # at load time, not on the first query
        return te

    def validate(self) -> None:
        n = self.n_nodes
        ok = (len(self.right) == n and len(self.feature) == n and len(self.threshold) == n
              and len(self.proba) == n and n > 0
              and self.left.min() >= 0 and self.left.max() < n
              and self.right.min() >= 0 and self.right.max() < n
              and self.feature.min() >= 0 and self.feature.max() < self.n_features
              and self.roots.min() >= 0 and self.roots.max() < n)
        if not ok:
            raise MapFormatError("matcher tree arrays are inconsistent")

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """Mean positive probability over trees for rows X (M, n_features) -> (M,)."""
        X = np.asarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise InvalidInputError(f"X must be (M, {self.n_features}), got {X.shape}")
        idx = np.arange(len(X))
        return self.predict_pairs(X, np.zeros((len(X), 0), np.float32), idx, idx)

    def predict_pairs(self, A: np.ndarray, B: np.ndarray, ia: np.ndarray, ib: np.ndarray,
                      cut: float | None = None) -> np.ndarray:
        """Probabilities (M,) of the concatenated rows [A[ia], B[ib]], never materialised.

        A: (N2, p), B: (N3, q) with p + q = n_features; compiled traversal (numba). With
        ``cut``, a pair leaves the forest once its mean cannot exceed ``cut``: values above
        ``cut`` are exact, the others are upper bounds <= ``cut``."""
        from core.matching import treekernels

        if A.shape[1] + B.shape[1] != self.n_features:
            raise InvalidInputError("A and B widths must add up to the tree's feature count")
        return treekernels.predict_pairs(A, B, ia, ib, self.packed_nodes, self.threshold,
                                         self.proba, self.roots, cut)

    @cached_property
    def packed_nodes(self) -> np.ndarray:
        """(M, 3) int32 (left, right, feature) rows, the compiled evaluator's layout."""
        from core.matching import treekernels

        return treekernels.pack_nodes(self.left, self.right, self.feature)

    def product_positive(self, A: np.ndarray, B: np.ndarray, tree: int = 0,
                         min_proba: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """All (i, j) with tree(concat(A[i], B[j])) > min_proba, over the A x B product.

        A: (N2, p) and B: (N3, q) with p + q = n_features. Exact: a split on a feature < p
        partitions the A subset, otherwise the B subset, so every node's region is a product
        of an A subset and a B subset; positive leaves emit their whole block.
        """
        A = np.asarray(A, np.float32)
        B = np.asarray(B, np.float32)
        p = A.shape[1]
        if A.ndim != 2 or B.ndim != 2 or p + B.shape[1] != self.n_features:
            raise InvalidInputError("A and B widths must add up to the tree's feature count")
        out_a: list[np.ndarray] = []
        out_b: list[np.ndarray] = []
        stack = [(int(self.roots[tree]), np.arange(len(A)), np.arange(len(B)))]
        while stack:
            node, ia, ib = stack.pop()
            if len(ia) == 0 or len(ib) == 0:
                continue
            if self.left[node] == node:  # leaf
                if self.proba[node] > min_proba:
                    out_a.append(np.repeat(ia, len(ib)))
                    out_b.append(np.tile(ib, len(ia)))
                continue
            f, thr = int(self.feature[node]), self.threshold[node]
            if f < p:
                m = A[ia, f] <= thr
                stack.append((int(self.left[node]), ia[m], ib))
                stack.append((int(self.right[node]), ia[~m], ib))
            else:
                m = B[ib, f - p] <= thr
                stack.append((int(self.left[node]), ia, ib[m]))
                stack.append((int(self.right[node]), ia, ib[~m]))
        if not out_a:
            e = np.zeros(0, np.int64)
            return e, e
        return np.concatenate(out_a), np.concatenate(out_b)


def descend(left: np.ndarray, right: np.ndarray, feature: np.ndarray, threshold: np.ndarray,
            inner: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(M,) node where each row of X (M, F) stops in a tree given as node arrays (n,): from
    node 0, ``x[feature] <= threshold`` goes to ``left``, else ``right``, while the node is
    ``inner`` (a bool mask: a tree cut to fewer splits marks its cut nodes not inner)."""
    node = np.zeros(len(X), np.int64)
    rows = np.arange(len(X))
    while rows.size:
        nd = node[rows]
        keep = inner[nd]
        rows, nd = rows[keep], nd[keep]
        go_left = X[rows, feature[nd]] <= threshold[nd]
        node[rows] = np.where(go_left, left[nd], right[nd])
    return node
