"""bench/summarize.py: committed summaries keep the figures and lose the per-query records and
the machine's paths."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from summarize import drop_keys, finite, no_paths  # after the path insert: not a package

RUN = {"map": "/srv/x/maps/rkdev2", "url": "/localize",
       "summary": {"queries": 28, "median_cm": 3.3},
       "queries": [{"file": "/srv/x/q.png", "err": 0.03}],
       "per_ref": {"queries": {"dataset": [1, 2]}},
       "timing_detail": [1.0, 2.0], "nan": float("nan")}


def test_records_go_and_counts_stay() -> None:
    out = drop_keys(RUN, frozenset({"queries"}))
    assert "queries" not in out
    assert out["summary"] == {"queries": 28, "median_cm": 3.3}
    assert "queries" not in out["per_ref"]
    assert "timing_detail" not in out


def test_absolute_paths_are_cut_to_their_names_and_urls_stay() -> None:
    out = no_paths(RUN)
    assert out["map"] == "rkdev2"
    assert out["url"] == "/localize"
    assert out["queries"][0]["file"] == "q.png"


def test_non_finite_numbers_become_strings_strict_json_reads() -> None:
    assert finite(RUN)["nan"] == "nan"
    assert finite({"a": [float("inf")]}) == {"a": ["inf"]}
