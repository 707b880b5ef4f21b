"""Benchmark: a burst of concurrent clients against the real service on loopback (issue 12,
defect 5): how fast the refused requests get their 503, how long the admitted ones take.

    .venv/bin/python bench/bench_burst.py [--clients 40] [--bursts 5] [--gap 2] \
        [--map MAP_DIR --scene SCENE] [--env SCANLOC_MAX_QUEUE=2 ...] \
        [--out bench/results/burst.json]

Builds a small synthetic map on the spot (or serves ``--map``), starts
the launcher ``python -m app.server`` on a free loopback port, warms it up with a few
sequential queries, then fires ``--bursts`` bursts of ``--clients`` simultaneous
``POST /localize`` requests (one httpx client, so one connection, per simulated client; a
real query image of the scene each), waiting ``--gap`` seconds after each burst has been
answered. Reports per status the count and the p50 / p95 / p99 / max latency as the client
sees it (upload included), for the 503s and the 200s apart, and how long the 503s took to
upload (an HTTP/1.1 client sends the whole body before it reads the answer; on loopback on 2
cores the clients compete with the server for the CPU), and the server's own time per request
from its access log (from the app's call, once the headers are in, to the end of the
response); prints the summary, writes JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import loopback as lb


async def one(c: httpx.AsyncClient, p: lb.Payload, go: asyncio.Event, burst: int
              ) -> dict[str, Any]:
    await go.wait()
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"burst": burst, "file": p.name}

    async def trace(event: str, info: object) -> None:
        if event == "http11.send_request_body.complete":  # the upload is out
            rec["sent_ms"] = (time.perf_counter() - t0) * 1e3

    try:
        r = await c.post("/localize", files={"image": (p.name, p.data)}, data=p.form,
                         extensions={"trace": trace})
        rec["status"] = r.status_code
        if r.status_code == 200:
            rec["server_ms"] = r.json().get("timings_ms")
    except httpx.HTTPError as e:
        rec["status"] = None
        rec["error"] = f"{type(e).__name__}: {e}"
    rec["latency_ms"] = (time.perf_counter() - t0) * 1e3
    return rec


async def run_bursts(url: str, ps: list[lb.Payload], clients: int, bursts: int, gap: float
                     ) -> list[dict[str, Any]]:
    recs: list[dict[str, Any]] = []
    cs = [httpx.AsyncClient(base_url=url, timeout=120) for _ in range(clients)]
    try:
        for b in range(bursts):
            go = asyncio.Event()
            tasks = [asyncio.create_task(one(c, ps[i % len(ps)], go, b))
                     for i, c in enumerate(cs)]
            await asyncio.sleep(0.05)  # every task waits at the barrier
            go.set()
            recs += await asyncio.gather(*tasks)
            await asyncio.sleep(gap)
    finally:
        for c in cs:
            await c.aclose()
    return recs


def summarize(recs: list[dict[str, Any]]) -> dict[str, Any]:
    by_status: dict[str, list[float]] = {}
    for r in recs:
        by_status.setdefault(str(r["status"]), []).append(r["latency_ms"])
    queue = [r["server_ms"]["queue"] for r in recs
             if r["status"] == 200 and r.get("server_ms")]
    total = [r["server_ms"]["total"] for r in recs
             if r["status"] == 200 and r.get("server_ms")]
    sent_503 = [r["sent_ms"] for r in recs if r["status"] == 503 and "sent_ms" in r]
    return {"counts": {k: len(v) for k, v in sorted(by_status.items())},
            "latency_ms_503": lb.percentiles(by_status.get("503", [])),
            "upload_ms_503": lb.percentiles(sent_503),
            "latency_ms_200": lb.percentiles(by_status.get("200", [])),
            "server_queue_ms_200": lb.percentiles(queue),
            "server_total_ms_200": lb.percentiles(total),
            "other_statuses": {k: lb.percentiles(v) for k, v in by_status.items()
                               if k not in ("200", "503")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bursts", type=int, default=5)
    ap.add_argument("--gap", type=float, default=2.0, help="seconds of idle after a burst")
    ap.add_argument("--warmup", type=int, default=3, help="sequential queries first")
    lb.add_server_args(ap, out="bench/results/burst.json")
    a = ap.parse_args()
    with lb.service(a) as svc:
        ps = svc.payloads
        with httpx.Client(base_url=svc.url, timeout=120) as c:
            for i in range(a.warmup):
                p = ps[i % len(ps)]
                c.post("/localize", files={"image": (p.name, p.data)},
                       data=p.form).raise_for_status()
        load_before = lb.load_average()
        since = lb.server_log_size(svc.work)
        recs = asyncio.run(run_bursts(svc.url, ps, a.clients, a.bursts, a.gap))
        server = lb.server_durations(svc.work, since)  # stderr: line-buffered
    summary = {"clients": a.clients, "bursts": a.bursts, "map": str(a.map or "synthetic"),
               "env": svc.env, "load_average_before": load_before,
               "image_bytes": [len(p.data) for p in ps]} | summarize(recs) | {
                   "server_ms_503": lb.percentiles(server.get("503", [])),
                   "server_ms_200": lb.percentiles(server.get("200", []))}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"summary": summary, "requests": recs}, indent=1))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
