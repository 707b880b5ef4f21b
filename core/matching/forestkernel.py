"""Compiled growth of one histogram-binned random-forest tree (numba; imported lazily by
core.matching.binnedforest, compiled on first use and cached on disk where the package
directory is writable).

The tree is grown best first like scikit-learn's (BestFirstTreeBuilder): the open leaf of
largest weighted Gini gain is split next, the k-th split creates nodes 2k + 1 (left) and
2k + 2 (right), so a tree cut to its first s splits is the tree grown with s splits
(core.matching.search relies on it). At each node features are drawn without replacement
until ``max_features`` of them vary in the node (scikit-learn's rule); a feature's histogram
over the node's rows gives the gain of every threshold between its codes.
"""

from __future__ import annotations

import heapq

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _next(state: np.ndarray) -> np.uint64:
    """splitmix64: the next 64-bit draw of the generator ``state`` (1,) uint64."""
    state[0] += np.uint64(0x9E3779B97F4A7C15)
    z = state[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True)
def _histogram(codes, w0, w1, rows, s, e, f, nb, h0, h1, hc):
    """Class weights h0 / h1 and row counts hc of feature f's codes over rows[s:e]; returns
    how many codes occur."""
    for c in range(nb):
        h0[c] = 0.0
        h1[c] = 0.0
        hc[c] = 0
    for i in range(s, e):
        r = rows[i]
        c = codes[r, f]
        h0[c] += w0[r]
        h1[c] += w1[r]
        hc[c] += 1
    present = 0
    for c in range(nb):
        if hc[c] > 0:
            present += 1
    return present


@njit(cache=True, nogil=True)
def _scan(h0, h1, hc, nb, t0, t1, n, min_leaf):
    """(last code going left, first code going right, gain) of the best split of one
    feature's histogram (codes -1 if none): each split between two codes present in the
    node."""
    parent = (t0 * t0 + t1 * t1) / (t0 + t1)
    best_c = -1
    best_r = -1
    best_g = -np.inf
    l0 = 0.0
    l1 = 0.0
    lc = 0
    prev = -1
    for c in range(nb):
        if hc[c] == 0:
            continue
        if prev >= 0 and lc >= min_leaf and n - lc >= min_leaf:
            r0 = t0 - l0
            r1 = t1 - l1
            wl = l0 + l1
            wr = r0 + r1
            if wl > 0.0 and wr > 0.0:
                g = (l0 * l0 + l1 * l1) / wl + (r0 * r0 + r1 * r1) / wr - parent
                if g > best_g:
                    best_g = g
                    best_c = prev
                    best_r = c
        l0 += h0[c]
        l1 += h1[c]
        lc += hc[c]
        prev = c
    return best_c, best_r, best_g


@njit(cache=True, nogil=True)
def _best_split(codes, w0, w1, rows, s, e, n_bins, perm, const, max_features, min_leaf,
                state, h0, h1, hc):
    """(feature, last code going left, first code going right, gain) of the best split of
    rows[s:e]; feature -1
    when no feature splits the node. gain = sum over children of (W0^2 + W1^2) / W minus
    the node's, W0 / W1 the class-weighted negative / positive weights. ``const`` (F,) bool:
    features known to be constant in the node (from its ancestors), not drawn; the ones
    found constant here are added. As scikit-learn's splitter, it draws features until
    ``max_features`` were drawn (constant ones count) and one of them varied."""
    t0 = 0.0
    t1 = 0.0
    for i in range(s, e):
        t0 += w0[rows[i]]
        t1 += w1[rows[i]]
    best_f = -1
    best_c = -1
    best_r = -1
    best_g = -np.inf
    if t0 <= 0.0 or t1 <= 0.0:  # pure: a leaf
        return best_f, best_c, best_r, best_g
    m = 0
    for f in range(codes.shape[1]):
        if not const[f]:
            perm[m] = f
            m += 1
    drawn = 0
    varied = 0
    for j in range(m):
        if drawn >= max_features and varied > 0:
            break
        k = j + np.int64(_next(state) % np.uint64(m - j))
        f = perm[k]
        perm[k] = perm[j]
        perm[j] = f
        drawn += 1
        if _histogram(codes, w0, w1, rows, s, e, f, n_bins[f], h0, h1, hc) < 2:
            const[f] = True  # constant in this node and its descendants
            continue
        varied += 1
        c, r, g = _scan(h0, h1, hc, n_bins[f], t0, t1, e - s, min_leaf)
        if c >= 0 and g > best_g:
            best_f, best_c, best_r, best_g = f, c, r, g
    return best_f, best_c, best_r, best_g


@njit(cache=True, nogil=True)
def grow(codes, w0, w1, rows, n_bins, max_leaf_nodes, max_features, min_leaf, seed):
    """Grow one tree on ``codes`` (M, F) uint8 or uint16 over the in-bag ``rows`` (n,) int64
    (sorted), row weights ``w0`` / ``w1`` (M,) float64 (bootstrap count x class weight, on
    negatives / positives); ``n_bins`` (F,) int64 codes per feature. Returns (left, right, feature,
    code, code_r, W0, W1, gain) per node (left / right -1 at leaves; a row goes left when its
    code <= code; code_r is the least code right of it in the node) and the tree's depth."""
    F = codes.shape[1]
    cap = 2 * max_leaf_nodes - 1
    left = np.full(cap, -1, np.int64)
    right = np.full(cap, -1, np.int64)
    feat = np.zeros(cap, np.int64)
    code = np.zeros(cap, np.int64)
    code_r = np.zeros(cap, np.int64)
    gain = np.full(cap, -np.inf)
    W0 = np.zeros(cap)
    W1 = np.zeros(cap)
    depth = np.zeros(cap, np.int64)
    start = np.zeros(cap, np.int64)
    stop = np.zeros(cap, np.int64)
    sf = np.full(cap, -1, np.int64)  # the pending split of each leaf
    sc = np.zeros(cap, np.int64)
    scr = np.zeros(cap, np.int64)
    rows = rows.copy()
    buf = np.empty_like(rows)
    perm = np.arange(F)
    const = np.zeros((cap, F), np.bool_)
    state = np.array([np.uint64(seed)], np.uint64)
    nbmax = 1
    for f in range(F):
        nbmax = max(nbmax, n_bins[f])
    h0 = np.zeros(nbmax)
    h1 = np.zeros(nbmax)
    hc = np.zeros(nbmax, np.int64)

    n = rows.shape[0]
    stop[0] = n
    for i in range(n):
        W0[0] += w0[rows[i]]
        W1[0] += w1[rows[i]]
    heap = [(0.0, np.int64(0))]
    heap.pop()
    f, c, cr, g = _best_split(codes, w0, w1, rows, 0, n, n_bins, perm, const[0],
                              max_features, min_leaf, state, h0, h1, hc)
    if f >= 0:
        sf[0], sc[0], scr[0], gain[0] = f, c, cr, g
        heapq.heappush(heap, (-g, np.int64(0)))
    n_nodes = 1
    leaves = 1
    max_depth = 0
    while leaves < max_leaf_nodes and len(heap) > 0:
        _, nd = heapq.heappop(heap)
        f = sf[nd]
        c = sc[nd]
        s = start[nd]
        e = stop[nd]
        # stable partition of rows[s:e]: code <= c to the left, in row order on both sides
        a = s
        b = 0
        l0 = 0.0
        l1 = 0.0
        for i in range(s, e):
            r = rows[i]
            if codes[r, f] <= c:
                rows[a] = r
                a += 1
                l0 += w0[r]
                l1 += w1[r]
            else:
                buf[b] = r
                b += 1
        for i in range(b):
            rows[a + i] = buf[i]
        lt = n_nodes
        rt = n_nodes + 1
        n_nodes += 2
        leaves += 1
        left[nd] = lt
        right[nd] = rt
        feat[nd] = f
        code[nd] = c
        code_r[nd] = scr[nd]
        start[lt], stop[lt], start[rt], stop[rt] = s, a, a, e
        W0[lt], W1[lt] = l0, l1
        W0[rt], W1[rt] = W0[nd] - l0, W1[nd] - l1
        depth[lt] = depth[nd] + 1
        depth[rt] = depth[nd] + 1
        max_depth = max(max_depth, depth[nd] + 1)
        for ch in (lt, rt):
            const[ch] = const[nd]
            f2, c2, r2, g2 = _best_split(codes, w0, w1, rows, start[ch], stop[ch], n_bins,
                                         perm, const[ch], max_features, min_leaf, state, h0,
                                         h1, hc)
            if f2 >= 0:
                sf[ch], sc[ch], scr[ch], gain[ch] = f2, c2, r2, g2
                heapq.heappush(heap, (-g2, ch))  # type: ignore[misc]
    for i in range(n_nodes):  # leaves keep no split
        if left[i] < 0:
            gain[i] = -np.inf
    return (left[:n_nodes], right[:n_nodes], feat[:n_nodes], code[:n_nodes],
            code_r[:n_nodes], W0[:n_nodes], W1[:n_nodes], gain[:n_nodes], max_depth)
