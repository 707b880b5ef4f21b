"""Plots of evaluation runs: the cumulative distributions of the position and rotation errors
of one or more runs in one figure (``scanloc evaluate --plot``, ``scanloc plot-cdf``).

matplotlib (a dev dependency: ``pip install -e '.[dev]'``) is imported on first use with the
Agg backend (no display); without it the commands fail with one clear error.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import InvalidInputError, ScanlocError
from core.metrics import THRESHOLDS, observed_percentile


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend; ScanlocError naming the fix when it is missing."""
    try:
        import matplotlib
    except ImportError as e:
        raise ScanlocError("plotting needs matplotlib, which is not installed: pip install "
                           "'matplotlib>=3.8' (or pip install -e '.[dev]')") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def load_run(path: str | os.PathLike[str]) -> dict[str, Any]:
    """An evaluation run as written by ``scanloc evaluate --json`` (``{"summary": ...,
    "queries": [{"position_error_m": ..., "rotation_error_deg": ...}, ...]}``, null for an
    unlocalized query); InvalidInputError for an unreadable or foreign file."""
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as e:
        raise InvalidInputError(f"cannot read run {path}: {e}") from e
    except ValueError as e:
        raise InvalidInputError(f"run {path} is not valid JSON: {e}") from e
    try:
        errors(doc)
    except InvalidInputError as e:
        raise InvalidInputError(f"run {path}: {e.message}") from e
    return doc


def errors(run: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (Q,) metres and rotation errors (Q,) degrees of a run's queries, inf
    for an unlocalized query (null or missing in the JSON)."""
    queries = run.get("queries") if isinstance(run, Mapping) else None
    if not isinstance(queries, list) or not queries:
        raise InvalidInputError("not an evaluation run (scanloc evaluate --json): no queries")
    out = np.empty((2, len(queries)))
    for i, q in enumerate(queries):
        for j, key in enumerate(("position_error_m", "rotation_error_deg")):
            v = q.get(key) if isinstance(q, Mapping) else None
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                                  or v < 0 or math.isnan(v)):
                raise InvalidInputError(f"queries[{i}].{key} must be a number >= 0 or null, "
                                        f"got {v!r}")
            out[j, i] = math.inf if v is None else float(v)
    return out[0], out[1]


def plot_runs(paths: Sequence[str | os.PathLike[str]], labels: Sequence[str] | None,
              out: str | os.PathLike[str], title: str | None = None) -> None:
    """``plot_cdf`` of the runs in JSON files ``paths`` (``load_run``), labelled ``labels``
    (default: the file names without their suffix)."""
    pyplot()  # before reading the runs: a missing matplotlib is the error to report
    names = list(labels) if labels else [Path(p).stem for p in paths]
    if len(names) != len(paths):
        raise InvalidInputError(f"{len(names)} labels for {len(paths)} runs: give one per run")
    plot_cdf([(n, load_run(p)) for n, p in zip(names, paths, strict=True)], out, title)


def plot_cdf(runs: Sequence[tuple[str, Mapping[str, Any]]], out: str | os.PathLike[str],
             title: str | None = None) -> None:
    """Write a PNG of the error CDFs of ``runs`` ((label, run) pairs, runs as ``load_run``):
    fraction of each run's queries within a position error (cm, left) and a rotation error
    (degrees, right), unlocalized queries never; dotted lines at the (5 cm, 5 deg) threshold.
    The x axes end past the largest 95th percentile of the finite errors."""
    if not runs:
        raise InvalidInputError("no runs to plot")
    labels = [str(label) for label, _ in runs]
    errs = [errors(run) for _, run in runs]  # (position m, rotation deg) per run
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    try:
        for ax, k, unit, scale, name in ((axes[0], 0, "cm", 100.0, "position"),
                                         (axes[1], 1, "deg", 1.0, "rotation")):
            values = [e[k] * scale for e in errs]
            finite = [v[np.isfinite(v)] for v in values]
            top = max((float(np.percentile(f, 95)) for f in finite if len(f)), default=1.0)
            thr = float(THRESHOLDS[0][k + 1]) * scale  # (5 cm, 5 deg)
            for label, v, f in zip(labels, values, finite, strict=True):
                x = np.concatenate([[0.0], np.sort(f)])
                ax.step(x, np.arange(len(x)) / len(v), where="post", lw=1.6,
                        label=f"{label} (median {_median(v):.2f} {unit}, "
                              f"{len(f)}/{len(v)} localized)")
            ax.axvline(thr, color="grey", ls=":", lw=1)
            ax.set_xlim(0, max(top * 1.15, thr * 1.2))
            ax.set_ylim(0, 1.02)
            ax.set_xlabel(f"{name} error ({unit})")
            ax.set_ylabel("fraction of queries")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=8)
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        try:
            fig.savefig(os.fspath(out), dpi=100)
        except OSError as e:
            raise InvalidInputError(f"cannot write plot {out}: {e}") from e
    finally:
        plt.close(fig)


def _median(v: np.ndarray) -> float:
    """The median as core.metrics.summarize reports it (an observed value, inf when most
    queries are unlocalized)."""
    return float(observed_percentile(v, 50))
