"""Compiled tree traversal (numba). Imported lazily by core.trees: compiling happens on the
first call (cached on disk where the package directory is writable)."""

from __future__ import annotations

import numpy as np
from numba import config, njit, prange

# OpenMP (libgomp, which open3d needs anyway) before numba's own workqueue; the TBB found on
# some machines is too old for numba and only produces a warning.
config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]  # type: ignore[attr-defined]


@njit(cache=True, parallel=True, nogil=True)
def forest_pairs(A, B, ia, ib, left, right, feature, threshold, proba, roots, out):  # type: ignore[no-untyped-def]
    """out[i] = mean over trees of the leaf probability of row [A[ia[i]], B[ib[i]]]."""
    p = A.shape[1]
    T = roots.shape[0]
    for i in prange(ia.shape[0]):
        a = ia[i]
        b = ib[i]
        s = 0.0
        for t in range(T):
            n = roots[t]
            while left[n] != n:
                f = feature[n]
                x = A[a, f] if f < p else B[b, f - p]
                n = left[n] if x <= threshold[n] else right[n]
            s += proba[n]
        out[i] = s / T


def predict_pairs(A: np.ndarray, B: np.ndarray, ia: np.ndarray, ib: np.ndarray,
                  left: np.ndarray, right: np.ndarray, feature: np.ndarray,
                  threshold: np.ndarray, proba: np.ndarray, roots: np.ndarray) -> np.ndarray:
    out = np.empty(len(ia), np.float32)
    if len(ia):
        forest_pairs(np.ascontiguousarray(A, np.float32), np.ascontiguousarray(B, np.float32),
                     np.ascontiguousarray(ia, np.int64), np.ascontiguousarray(ib, np.int64),
                     left, right, feature, threshold, proba, roots, out)
    return out
