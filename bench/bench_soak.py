"""Benchmark: bounded memory under repeated bursts (issue 12, defect 6). The real service on
loopback gets bursts of concurrent queries with idle gaps for ``--minutes``; the server
process's RSS is sampled all along.

    .venv/bin/python bench/bench_soak.py [--minutes 10] [--clients 40] [--gap 10] \
        [--map MAP_DIR --scene SCENE] [--env MALLOC_ARENA_MAX=2 ...] \
        [--out bench/results/soak.json]

Builds a small synthetic map on the spot (or serves ``--map``) and starts
the launcher ``python -m app.server`` on a free loopback port (bench/loopback.py). Warm-up:
``--warmup`` bursts of ``--clients`` simultaneous ``POST /localize`` (as bench_burst.py), each
followed by ``--gap`` seconds of idle; the RSS at the end of the last warm-up gap is the
reference. Then bursts with idle gaps until ``--minutes`` have passed, and a last idle of
``--gap`` seconds: the RSS then is the end figure. RSS is read every ``--sample-s`` seconds
(psutil, else /proc/PID/status). JSON: the series, RSS after warm-up, at the end, their ratio
(the issue's bound: within 10 %), the peak, and the status counts per burst.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import loopback as lb
from bench_burst import run_bursts


def rss_bytes(pid: int) -> int:
    try:
        import psutil
    except ImportError:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError(f"no VmRSS for process {pid}") from None
    return int(psutil.Process(pid).memory_info().rss)


class Sampler(threading.Thread):
    """(seconds since start, RSS MB, phase) every ``every`` seconds until stopped."""

    def __init__(self, pid: int, every: float) -> None:
        super().__init__(daemon=True)
        self.pid, self.every = pid, every
        self.t0 = time.monotonic()
        self.phase = "warmup"
        self.series: list[tuple[float, float, str]] = []
        self.done = threading.Event()

    def sample(self) -> float:
        mb = rss_bytes(self.pid) / 2**20
        self.series.append((round(time.monotonic() - self.t0, 2), round(mb, 1), self.phase))
        return mb

    def run(self) -> None:
        while not self.done.wait(self.every):
            self.sample()


async def soak(url: str, ps: list[lb.Payload], a: argparse.Namespace, sampler: Sampler
               ) -> dict[str, Any]:
    bursts: list[dict[str, Any]] = []

    async def burst() -> None:
        recs = await run_bursts(url, ps, a.clients, 1, a.gap)
        counts: dict[str, int] = {}
        for r in recs:
            counts[str(r["status"])] = counts.get(str(r["status"]), 0) + 1
        bursts.append({"phase": sampler.phase, "t": round(time.monotonic() - sampler.t0, 1),
                       "counts": counts})

    for _ in range(a.warmup):
        await burst()
    after_warmup = sampler.sample()
    sampler.phase = "soak"
    t_end = time.monotonic() + a.minutes * 60
    while time.monotonic() < t_end:
        await burst()
    sampler.phase = "end"
    end = sampler.sample()
    return {"rss_mb_after_warmup": round(after_warmup, 1), "rss_mb_end": round(end, 1),
            "bursts": bursts}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup", type=int, default=5, help="warm-up bursts")
    ap.add_argument("--gap", type=float, default=10.0, help="idle seconds after each burst")
    ap.add_argument("--sample-s", type=float, default=2.0, help="RSS sampling period")
    lb.add_server_args(ap, out="bench/results/soak.json")
    a = ap.parse_args()
    with lb.service(a) as svc:
        sampler = Sampler(svc.proc.pid, a.sample_s)
        rss_start = sampler.sample()
        sampler.start()
        try:
            res = asyncio.run(soak(svc.url, svc.payloads, a, sampler))
        finally:
            sampler.done.set()
            sampler.join()
    series = sampler.series
    soak_peak = max((mb for _, mb, phase in series if phase != "warmup"), default=None)
    totals: dict[str, int] = {}
    for b in res["bursts"]:
        for k, n in b["counts"].items():
            totals[k] = totals.get(k, 0) + n
    summary = {"minutes": a.minutes, "clients": a.clients, "warmup_bursts": a.warmup,
               "gap_s": a.gap, "map": str(a.map or "synthetic"), "env": svc.env,
               "bursts": len(res["bursts"]), "requests": totals,
               "rss_mb_ready": round(rss_start, 1),
               "rss_mb_after_warmup": res["rss_mb_after_warmup"],
               "rss_mb_end": res["rss_mb_end"],
               "end_over_warmup": round(res["rss_mb_end"] / res["rss_mb_after_warmup"], 4),
               "rss_mb_peak_after_warmup": soak_peak,
               "load_average_end": lb.load_average()}
    summary["within_10_percent"] = abs(summary["end_over_warmup"] - 1) <= 0.10
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(
        {"summary": summary, "bursts": res["bursts"],
         "rss_series": [{"t_s": t, "rss_mb": mb, "phase": ph} for t, mb, ph in series]},
        indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
