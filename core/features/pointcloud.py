"""Small point-cloud helpers shared by the 3D feature modules (input checks, radius-capped
nearest-neighbour queries)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.errors import InvalidInputError

K_FIT = 30          # nearest-neighbour cap of PCA and gradient fits (PCL-style hybrid search)
CHUNK = 65536       # query points per vectorised chunk


def check_points(name: str, a: object, cols: int = 3) -> np.ndarray:
    """(N, cols) finite float64 array, N >= 1 (cols = 0: (N,) vector)."""
    arr = np.asarray(a)
    shape_ok = arr.ndim == 1 if cols == 0 else arr.ndim == 2 and arr.shape[1] == cols
    if not shape_ok or arr.shape[0] == 0 or arr.dtype.kind not in "biuf":
        want = "(N,)" if cols == 0 else f"(N, {cols})"
        raise InvalidInputError(f"{name} must be a non-empty numeric {want} array, "
                                f"got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite")
    return arr


def knn(tree: cKDTree, q: np.ndarray, k: int, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Up to k neighbours within r: indices (Q, k) (missing -> 0) and validity mask."""
    k = min(k, tree.n)
    _, nb = tree.query(q, k=k, distance_upper_bound=r, workers=-1)
    nb = nb.reshape(len(q), k)
    valid = nb < tree.n
    return np.where(valid, nb, 0), valid
