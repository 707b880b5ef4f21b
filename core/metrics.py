"""Pose errors and the paper-style summary.

Rotation error (degrees) = arccos((trace(R_gt R_est^T) - 1) / 2) * 180 / pi, after projecting
both rotations to SO(3) (the paper prints pi/180: a typo). Position error = distance between
camera centres in metres. Unlocalized queries count as infinite error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from core.geometry import Pose, project_to_so3

THRESHOLDS = (("within_5cm_5deg", 0.05, 5.0), ("within_10cm_5deg", 0.10, 5.0),
              ("within_25cm_2deg", 0.25, 2.0))


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray) -> float:
    """Angle of R_gt R_est^T in degrees, both projected to SO(3) first."""
    Rg, Re = project_to_so3(R_gt), project_to_so3(R_est)
    c = (np.trace(Rg @ Re.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def position_error_m(gt: Pose, est: Pose) -> float:
    """Distance between the camera centres (metres); uses the SO(3)-projected rotations."""
    return float(np.linalg.norm(gt.orthonormalized().center - est.orthonormalized().center))


def pose_errors(gt: Pose, est: Pose | None) -> tuple[float, float]:
    """(position_m, rotation_deg); (inf, inf) for an unlocalized query."""
    if est is None:
        return math.inf, math.inf
    return position_error_m(gt, est), rotation_error_deg(gt.R, est.R)


def observed_percentile(values: np.ndarray, q: float, axis: int | None = None) -> np.ndarray:
    """The ``q``-th percentile (0-100) of ``values`` along ``axis`` as an observed value
    ('inverted_cdf': never interpolated, so inf when that share of the queries is unlocalized);
    the one definition every table, plot and benchmark uses."""
    return np.asarray(np.percentile(values, q, axis=axis, method="inverted_cdf"))


def _pct(values: np.ndarray, q: float) -> float:
    return float(observed_percentile(values, q)) if len(values) else math.nan


def _median(values: np.ndarray) -> float:
    """The median, inf when half the values or more are inf (unlocalized queries): with 14 of
    28 queries lost the observed P50 is the worst localized one, not a median of the run."""
    if len(values) and 2 * int(np.sum(~np.isfinite(values))) >= len(values):
        return math.inf
    return _pct(values, 50)


def summarize(pos: Sequence[float], rot: Sequence[float], latencies_ms: Sequence[float],
              localized: Sequence[bool]) -> dict[str, Any]:
    """Paper-style summary: medians, P25/P50/P75/P90, fractions within thresholds."""
    p, r = np.asarray(pos, float), np.asarray(rot, float)
    lat = np.asarray(latencies_ms, float)
    out: dict[str, Any] = {
        "queries": len(p),
        "localized_fraction": float(np.mean(localized)) if len(p) else 0.0,
        "median_position_m": _median(p), "median_rotation_deg": _median(r),
        "position_m": {f"p{q}": _pct(p, q) for q in (25, 50, 75, 90)},
        "rotation_deg": {f"p{q}": _pct(r, q) for q in (25, 50, 75, 90)},
    }
    out["position_m"]["p50"] = out["median_position_m"]
    out["rotation_deg"]["p50"] = out["median_rotation_deg"]
    for name, dp, dr in THRESHOLDS:
        out[name] = float(np.mean((p <= dp) & (r <= dr))) if len(p) else 0.0
    out["latency_ms_p50"] = float(np.percentile(lat, 50)) if len(lat) else math.nan
    out["latency_ms_p95"] = float(np.percentile(lat, 95)) if len(lat) else math.nan
    return out


def format_table(summary: dict[str, Any]) -> str:
    """The paper's table layout (median and percentiles), plus threshold fractions."""
    def fm(v: float, unit: str) -> str:
        return "inf" if not math.isfinite(v) else (f"{v:.4f} m" if unit == "m" else f"{v:.4f} deg")

    lines = ["error            median (P50) P25          P75          P90"]
    for key, unit, label in (("position_m", "m", "position"), ("rotation_deg", "d", "rotation")):
        d = summary[key]
        row = [fm(summary[f"median_{key}"], unit)]
        row += [fm(d[f"p{q}"], unit) for q in (25, 75, 90)]
        lines.append(f"{label:<16} " + " ".join(f"{c:<12}" for c in row))
    p50, p95 = summary["latency_ms_p50"], summary["latency_ms_p95"]
    latency = (f"latency p50 {p50:.0f} ms p95 {p95:.0f} ms" if math.isfinite(p50)
               else "latency not measured (poses read from a file)")
    lines.append(
        f"queries {summary['queries']}, localized {summary['localized_fraction']:.1%} "
        "(unlocalized ones count as inf errors), "
        f"(5cm,5deg) {summary['within_5cm_5deg']:.1%}, "
        f"(10cm,5deg) {summary['within_10cm_5deg']:.1%}, "
        f"(25cm,2deg) {summary['within_25cm_2deg']:.1%}, {latency}")
    return "\n".join(lines)


def _calibration_inputs(confidence: Sequence[float] | np.ndarray,
                        correct: Sequence[bool] | np.ndarray,
                        bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked (N,) float confidences in [0, 1], (N,) bools, and each one's bin index (N,)."""
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    ok = np.asarray(correct).reshape(-1)
    if len(c) != len(ok):
        raise ValueError(f"confidence ({len(c)}) and correct ({len(ok)}) differ in length")
    if ok.dtype != np.bool_ and not np.all((ok == 0) | (ok == 1)):
        raise ValueError("correct must hold booleans (or 0 / 1)")
    if not np.all(np.isfinite(c)) or np.any((c < 0.0) | (c > 1.0)):
        raise ValueError("confidence must be finite and in [0, 1]")
    if isinstance(bins, bool) or not isinstance(bins, int | np.integer) or bins < 1:
        raise ValueError(f"bins must be a positive integer, got {bins!r}")
    edges = np.linspace(0.0, 1.0, int(bins) + 1)
    # bin i = [edges[i], edges[i + 1]), the last one closed: 1.0 falls in bin bins - 1
    index = np.searchsorted(edges[1:-1], c, side="right")
    return c, ok.astype(bool), index


def reliability(confidence: Sequence[float] | np.ndarray, correct: Sequence[bool] | np.ndarray,
                bins: int = 10) -> dict[str, Any]:
    """Reliability table of confidences (N,) in [0, 1] against outcomes (N,) bool.

    Equal-width bins on [0, 1], each [lo, hi) except the last, which is closed. Returns
    ``edges`` (bins + 1,), and per bin (lists of length ``bins``): ``count``,
    ``mean_confidence`` and ``accuracy`` (fraction correct); both None for an empty bin.
    """
    c, ok, index = _calibration_inputs(confidence, correct, bins)
    count = np.bincount(index, minlength=bins)
    conf_sum = np.bincount(index, weights=c, minlength=bins)
    hit_sum = np.bincount(index, weights=ok.astype(np.float64), minlength=bins)
    return {
        "edges": np.linspace(0.0, 1.0, bins + 1).tolist(),
        "count": [int(n) for n in count],
        "mean_confidence": [float(s / n) if n else None for s, n in zip(conf_sum, count,
                                                                         strict=True)],
        "accuracy": [float(s / n) if n else None for s, n in zip(hit_sum, count, strict=True)],
    }


def expected_calibration_error(confidence: Sequence[float] | np.ndarray,
                               correct: Sequence[bool] | np.ndarray, bins: int = 10) -> float:
    """ECE = sum over the bins of ``reliability`` of count / N * |accuracy - mean confidence|
    (a fraction in [0, 1]); NaN for no samples."""
    table = reliability(confidence, correct, bins)
    total = sum(table["count"])
    if total == 0:
        return math.nan
    return float(sum(n / total * abs(acc - conf) for n, acc, conf in zip(
        table["count"], table["accuracy"], table["mean_confidence"], strict=True) if n))


def wilson_upper(k: int, n: int, z: float = 1.96) -> float:
    """Upper end of the Wilson score interval of the rate k / n (z = 1.96: 95 %, two-sided):
    ``(p + z^2 / 2n + z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n)``, p = k / n.
    1.0 when n = 0 (no evidence)."""
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 1.0
    p = k / n
    z2 = z * z
    centre = p + z2 / (2 * n)
    spread = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return min(1.0, (centre + spread) / (1 + z2 / n))
