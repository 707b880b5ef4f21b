"""The committed form of a bench_cameras.py run: its summaries without the per-query records
(small enough for docs/benchmarks/results/) and a markdown table, scanloc per intrinsics mode
beside the peer.

    .venv/bin/python bench/cameras_table.py RUN.json [--reference dataset] \
        [--summary docs/benchmarks/results/cameras-NAME.json]

Each cell: localized % / within (5 cm, 5 deg) % / median position cm over the localized (the
gate as calibrated at build; bench_cameras.py's "gated" figures; "-" where nothing localized)
/ the share of the localized within (10 cm, 5 deg) (how far a success can be trusted).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from summarize import no_paths

METHODS = ("scanloc-exact", "scanloc-approximate", "scanloc-unknown", "peer")


def summary_doc(run: dict[str, Any]) -> dict[str, Any]:
    """``run`` without its per-query records, and without machine paths."""
    out = {k: no_paths(v) for k, v in run.items() if k != "variants"}
    out["variants"] = {
        name: {"family": v.get("family"), "about": v.get("about"), "seconds": v.get("seconds"),
               "methods": {m: {"summary": e.get("summary")} for m, e in v["methods"].items()}}
        for name, v in run["variants"].items()}
    return out


def _cell(s: dict[str, Any] | None) -> str:
    if not s:
        return ""
    med = s.get("median_position_cm")
    med_txt = "-" if med is None or not math.isfinite(med) else f"{med:.2f}"
    loc = float(s["localized"])
    w10 = s.get("within_10cm_5deg")
    trust = "-" if not loc or w10 is None else f"{100 * min(1.0, w10 / loc):.0f}"
    return f"{100 * loc:.0f} / {100 * s['within_5cm_5deg']:.0f} / {med_txt} / {trust}"


def table(run: dict[str, Any], reference: str = "dataset") -> str:
    """The markdown table of ``run`` (a bench_cameras.py JSON or its summary_doc)."""
    cols = [m for m in METHODS if any(m in v["methods"] for v in run["variants"].values())]
    lines = ["| variant | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for name, v in run["variants"].items():
        cells = []
        for m in cols:
            e = v["methods"].get(m)
            s = None if e is None else (e.get("summary") or {}).get(reference)
            # the no-intrinsics variant runs "unknown" in place of "approximate"
            cells.append(_cell(s))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--reference", default="dataset")
    ap.add_argument("--summary", help="write the run's summaries (no per-query records) here")
    a = ap.parse_args()
    run = json.loads(Path(a.run).read_text())
    if a.summary:
        Path(a.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(a.summary).write_text(json.dumps(summary_doc(run), indent=1) + "\n")
    print(table(run, a.reference))
    return 0


if __name__ == "__main__":
    sys.exit(main())
