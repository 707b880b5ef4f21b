"""Cut the committed summary of a benchmark run (docs/benchmarks/results/): the run's JSON
without its per-query records, with every absolute path cut to its last part, and a
provenance block (the source file's name, the commit and command that produced it, the
date). Also: the build facts of map directories (their map.json without the large parts).

    .venv/bin/python bench/summarize.py RUN.json --out docs/benchmarks/results/NAME.json \
        --command "python bench/bench_peer.py maps/rkdev2 --scene scenes/rkdev --seeds 3 ..." \
        [--commit SHA] [--drop KEY ...]
    .venv/bin/python bench/summarize.py --maps maps/rkdev2 maps/rkmir \
        --out docs/benchmarks/results/maps.json

Dropped at any depth: the entries named in ``DROP``, any ``*_detail`` and any ``--drop`` that
hold records (a list, or an object of lists or objects: the per-query and per-sample records
of the bench scripts; a count or an object of counts of the same name stays). ``--commit``
defaults to the HEAD of the git repository in the working directory: give the commit of the
code that ran when the run used another checkout. A summary over 30 KB is written with a
warning.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

DROP = frozenset({"queries", "query_median_errors", "records", "per_query", "images", "requests",
                  "latencies_ms", "samples", "series", "results", "attempts"})
# map.json parts that are not build facts (model coefficients, per-sample calibration records,
# file checksums, the full config: the map directory holds them)
MAP_DROP = frozenset({"records", "coarse_grid", "fine_grid", "mean", "scale", "coef",
                      "files", "config"})
MAX_BYTES = 30_000


def no_paths(v: Any) -> Any:
    """``v`` with every absolute file path (a string starting with '/' and holding another
    '/', so not a URL path such as "/localize") cut to its last part."""
    if isinstance(v, str) and v.startswith("/") and "/" in v[1:]:
        return Path(v).name
    if isinstance(v, list):
        return [no_paths(x) for x in v]
    if isinstance(v, dict):
        return {k: no_paths(x) for k, x in v.items()}
    return v


def _dropped(key: str, value: Any, keys: frozenset[str], lists_only: bool) -> bool:
    """Whether ``key: value`` is a record to drop: a list, or an object of lists or objects
    (records per reference); an object of plain values (counts) and a plain value stay."""
    if key not in keys and not (lists_only and key.endswith("_detail")):
        return False
    if not lists_only or isinstance(value, list):
        return True
    return isinstance(value, dict) and any(isinstance(x, list | dict) for x in value.values())


def drop_keys(v: Any, keys: frozenset[str], lists_only: bool = True) -> Any:
    """``v`` without the entries of ``keys`` at any depth (only the records, when
    ``lists_only``: a count named "queries" stays)."""
    if isinstance(v, dict):
        return {k: drop_keys(x, keys, lists_only) for k, x in v.items()
                if not _dropped(k, x, keys, lists_only)}
    if isinstance(v, list):
        return [drop_keys(x, keys, lists_only) for x in v]
    return v


def finite(v: Any) -> Any:
    """NaN and infinities as strings (strict JSON readers refuse them)."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, list):
        return [finite(x) for x in v]
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    return v


def dumps(v: Any, indent: int = 0) -> str:
    """JSON, one entry per line, but a dict or list of plain values on one line."""
    pad, inner = " " * indent, " " * (indent + 1)
    if isinstance(v, dict) and v and any(isinstance(x, dict | list) for x in v.values()):
        items = [f"{inner}{json.dumps(k)}: {dumps(x, indent + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(v, list) and v and any(isinstance(x, dict | list) for x in v):
        items = [inner + dumps(x, indent + 1) for x in v]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(v)


def head_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


def map_facts(map_dir: Path) -> dict[str, Any]:
    """A map's build facts: id, version, preset, scene counts, stage seconds, calibration
    summary, file sizes, and its stored `localize` options."""
    meta = json.loads((map_dir / "map.json").read_text())
    sizes = {f: (map_dir / f).stat().st_size for f in sorted(meta.get("files") or {})
             if (map_dir / f).exists()}
    doc = {k: meta.get(k) for k in ("map_id", "version", "preset", "created_at", "format",
                                     "format_version", "scene", "stats", "calibration",
                                     "matcher_report")}
    doc["file_bytes"] = sizes
    doc = drop_keys(doc, MAP_DROP, lists_only=False)
    # the query-time options the map was built with (what a query uses unless overridden)
    doc["localize_options"] = (meta.get("config") or {}).get("localize")
    return doc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", nargs="?", help="a benchmark's JSON output")
    ap.add_argument("--maps", nargs="+", help="map directories (instead of a run)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--command", help="the command line that produced RUN (relative paths)")
    ap.add_argument("--commit", help="commit of the code that ran (default: git HEAD here)")
    ap.add_argument("--drop", action="append", default=[], help="another key to drop")
    a = ap.parse_args()
    if (a.run is None) == (a.maps is None):
        ap.error("give a RUN.json or --maps")
    provenance: dict[str, Any] = {
        "summarized_by": "bench/summarize.py",
        "date": datetime.date.today().isoformat(),
        "git_commit": a.commit or head_commit(),
    }
    if a.maps:
        body: dict[str, Any] = {"maps": [map_facts(Path(m)) for m in a.maps]}
        provenance["source"] = [Path(m).name + "/map.json" for m in a.maps]
    else:
        run = json.loads(Path(a.run).read_text())
        body = drop_keys(run, DROP | frozenset(a.drop))
        provenance["source"] = Path(a.run).name
    if a.command:
        provenance["command"] = a.command
    doc = finite(no_paths({"provenance": provenance} | body))
    text = dumps(doc) + "\n"
    Path(a.out).write_text(text)
    if len(text.encode()) > MAX_BYTES:
        print(f"summarize.py: {a.out} is {len(text.encode())} bytes (over {MAX_BYTES}): "
              "consider --drop", file=sys.stderr)
    print(f"wrote {a.out} ({len(text.encode())} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
