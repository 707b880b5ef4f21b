"""MLESAC with P3P minimal solvers: the paper's robust pose search (used by ``core.pose.estimate``).

MLESAC (Torr & Zisserman 2000) draws minimal samples of three 2D-3D matches, solves each with
P3P (``poselib.p3p`` on unit bearing vectors) and scores every solution (up to 4 per sample)
by the negative log-likelihood of a mixture model of the 2D reprojection error: inliers
isotropic Gaussian with std ``sigma``, outliers uniform over the image area
``v = width * height``, mixing weight ``gamma`` estimated per hypothesis by EM.
``sigma = threshold_px / sqrt(chi2_2(0.95))`` = ``threshold_px / 2.448``: a true inlier's
error falls within the threshold with probability 0.95 (2-dof chi-square). Points not in
front of the camera (``core.geometry.MIN_DEPTH``) count as outliers. Termination is adaptive:
stop after
``log(1 - confidence) / log(1 - w^3)`` samples, ``w`` = inlier ratio of the best model.
With ``sampling="guided"`` (Guided-MLESAC, Tordoff & Murray 2005) a match is drawn with
probability proportional to its ``prior`` (the forest's match probability minus 0.5, plus
``guided_floor``), and ``w`` is the inliers' share of the sampling weight; the scoring is
unchanged. An optional ``admit`` callable (e.g. ``core.pose.prior.PosePrior.admits``) drops the
hypotheses it rejects before scoring: they cost no scoring and never become the best model (nor
set the adaptive stop); when it rejects all of them the search runs to ``max_iterations`` and
finds nothing. Config keys are those of ``core.pose.estimate.DEFAULT_CONFIG``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import poselib

from core.geometry import Camera, Pose, project_hypotheses

CHI2_2DOF_95 = 5.991464547107979  # 95% quantile of chi-square with 2 dof
EM_ITERATIONS = 5  # EM steps for the MLESAC mixing weight, per hypothesis
_SPARSE_CUTOFF = 80.0  # e^2 / sigma^2 beyond which a point's inlier density is taken as 0
_BATCH_ELEMENTS = 1_500_000  # max (hypotheses x points) scored in one vectorised batch

# Hypothesis filter: R (M, 3, 3), t (M, 3) cam_from_world -> (M,) bool, True = keep
Admit = Callable[[np.ndarray, np.ndarray], np.ndarray]


def sigma_from_threshold(threshold_px: float) -> float:
    """MLESAC inlier noise std (px) such that P(inlier error < threshold) = 0.95."""
    return float(threshold_px) / math.sqrt(CHI2_2DOF_95)


def mlesac_negative_log_likelihood(sq_errors: np.ndarray, valid: np.ndarray, sigma: float,
                                   area: float, em_iterations: int = EM_ITERATIONS
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """MLESAC mixture negative log-likelihood, vectorised over hypotheses.

    ``sq_errors`` (..., N) squared 2D reprojection errors (px^2) of one or more hypotheses;
    ``valid`` (..., N) bool, False for points behind the camera (pure outliers); ``sigma`` (px)
    inlier std; ``area`` (px^2) outlier support. Likelihood per point:
    ``gamma * exp(-e^2 / (2 sigma^2)) / (2 pi sigma^2) + (1 - gamma) / area``, with ``gamma``
    found by ``em_iterations`` EM steps from 0.5. Returns (nll (...), gamma (...)).
    """
    e2 = np.asarray(sq_errors, dtype=np.float64)
    shape, n = e2.shape[:-1], e2.shape[-1]
    e2f = e2.reshape(-1, n)
    m = len(e2f)
    # Sparse evaluation: with L = p_in / p_out, log p_i = -log(area) + log(gamma L + 1 - gamma).
    # Points with e^2 > 80 sigma^2 have L < exp(-40) * area / (2 pi sigma^2), i.e. are treated as
    # exact outliers (L = 0); this keeps the cost ~ number of plausible inliers per hypothesis.
    rows, cols = np.nonzero(np.broadcast_to(valid, e2.shape).reshape(-1, n)
                            & (e2f < _SPARSE_CUTOFF * sigma**2))
    lr = np.exp(-0.5 / sigma**2 * e2f[rows, cols]) * (area / (2.0 * np.pi * sigma**2))
    gamma = np.full(m, 0.5)
    for _ in range(em_iterations):
        g = gamma[rows] * lr
        gamma = np.bincount(rows, g / (g + 1.0 - gamma[rows]), minlength=m) / n
    gamma = np.minimum(gamma, 1.0 - 1e-12)
    count = np.bincount(rows, minlength=m)
    loglik = (n - count) * np.log1p(-gamma) + np.bincount(
        rows, np.log(gamma[rows] * lr + 1.0 - gamma[rows]), minlength=m)
    nll = n * math.log(area) - loglik
    return nll.reshape(shape), gamma.reshape(shape)


def sq_errors(R: np.ndarray, t: np.ndarray, uv: np.ndarray, X: np.ndarray, camera: Camera
              ) -> tuple[np.ndarray, np.ndarray]:
    """Hypotheses R (M, 3, 3), t (M, 3) -> squared px errors (M, N) of the matches uv (N, 2)
    px <-> X (N, 3) m (inf where not in front) and the in-front mask (M, N)."""
    du, dv, _, valid = project_hypotheses(camera.K, R, t, X)
    du -= uv[:, 0]
    dv -= uv[:, 1]
    du *= du
    dv *= dv
    e2 = du
    e2 += dv  # in place: the same values as du * du + dv * dv, fewer temporaries
    e2[~valid] = np.inf
    return e2, valid


def _sample_triplets(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """(size, 3) uniformly random triplets of distinct indices in [0, n)."""
    a = rng.integers(0, n, size)
    b = rng.integers(0, n - 1, size)
    b += b >= a
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c = rng.integers(0, n - 2, size)
    c += c >= lo
    c += c >= hi
    return np.stack([a, b, c], axis=1)


def _needed_samples(inlier_ratio: float, confidence: float) -> float:
    """Samples for ``confidence`` of drawing one all-inlier triplet at ``inlier_ratio``."""
    w3 = inlier_ratio**3
    if w3 >= 1.0:
        return 0.0
    if w3 <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - w3)


def _sample_weighted(rng: np.random.Generator, cdf: np.ndarray, size: int) -> np.ndarray:
    """(<= size, 3) triplets of distinct indices drawn with probabilities given by ``cdf``
    (normalised cumulative weights); rows with a repeated index are redrawn a few times."""
    out = np.zeros((0, 3), np.int64)
    for _ in range(8):
        need = size - len(out)
        if need <= 0:
            break
        idx = np.searchsorted(cdf, rng.random((2 * need, 3)) * cdf[-1], side="right")
        idx = np.minimum(idx, len(cdf) - 1)
        ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        out = np.vstack([out, idx[ok][:need]])
    return out


def mlesac(uv: np.ndarray, X: np.ndarray, camera: Camera, cfg: Mapping[str, Any],
            prior: np.ndarray | None = None, admit: Admit | None = None
            ) -> tuple[Pose, int] | None:
    """MLESAC + P3P over matches ``uv`` (N, 2) px <-> ``X`` (N, 3) m; ``prior`` (N,) match
    probabilities for guided sampling; ``admit`` (R (M, 3, 3), t (M, 3)) -> (M,) bool keeps
    only the hypotheses it accepts (None: all). Returns (best hypothesis, minimal samples drawn)
    or None."""
    n = len(uv)
    thr2 = float(cfg["threshold_px"]) ** 2
    sigma = sigma_from_threshold(cfg["threshold_px"])
    area = float(camera.width * camera.height)
    rays = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx,
                            (uv[:, 1] - camera.cy) / camera.fy, np.ones(n)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    rng = np.random.default_rng(cfg["seed"])
    max_it, min_it = int(cfg["max_iterations"]), int(cfg["min_iterations"])
    batch = max(1, min(64, _BATCH_ELEMENTS // (4 * n)))
    q = None
    if cfg["sampling"] == "guided" and prior is not None:
        q = np.maximum(np.asarray(prior, np.float64) - 0.5, 0.0) + float(cfg["guided_floor"])
        q /= q.sum()
        cdf = np.cumsum(q)
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    needed, it = math.inf, 0
    while it < max_it and (it < min_it or it < needed):
        target = min(float(max_it), max(float(min_it), needed))  # no overshoot past the need
        size = min(batch, max(1, math.ceil(target) - it))
        Rs, ts = [], []
        samples = _sample_triplets(rng, n, size) if q is None else _sample_weighted(rng, cdf, size)
        for idx in samples:
            for sol in poselib.p3p(rays[idx], X[idx]):
                Rs.append(sol.R)
                ts.append(sol.t)
        it += size
        if not Rs:
            continue
        R, t = np.asarray(Rs), np.asarray(ts)
        finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
        R, t = R[finite], t[finite]
        if admit is not None and len(R):
            keep = np.asarray(admit(R, t), dtype=bool)
            R, t = R[keep], t[keep]
        if len(R) == 0:
            continue
        e2, valid = sq_errors(R, t, uv, X, camera)
        nll, _ = mlesac_negative_log_likelihood(e2, valid, sigma, area)
        k = int(np.argmin(nll))
        if best is None or nll[k] < best[0]:
            best = (float(nll[k]), R[k], t[k])
            inl = e2[k] < thr2
            w = float(np.mean(inl)) if q is None else float(q[inl].sum())
            needed = _needed_samples(w, float(cfg["confidence"]))
    if best is None:
        return None
    return Pose(best[1].copy(), best[2].copy()), it
