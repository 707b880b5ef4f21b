"""Benchmark: localize latency over HTTP against a running scanloc service.

    .venv/bin/python bench/bench_http.py --url http://127.0.0.1:8000 --scene SCENE \
        [--map-id demo] [--requests 50] [--out bench/results/http.json]

Sends the scene's query images round-robin (sequentially, one request at a time), records
wall-clock latency per request as the client sees it (upload + decode + localize + JSON), and
the pose error against the scene's ground truth. Prints p50/p95 and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from core.geometry import Pose
from core.io.scenes import read_scene
from core.metrics import pose_errors


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="query")
    ap.add_argument("--map-id", default=None)
    ap.add_argument("--requests", type=int, default=50)
    ap.add_argument("--out", default="bench/results/http.json")
    a = ap.parse_args()
    ims = read_scene(a.scene).split(a.split)
    payloads = [(im, im.path.read_bytes()) for im in ims]
    lat, recs = [], []
    with httpx.Client(base_url=a.url, timeout=120) as c:
        for i in range(a.requests):
            im, data = payloads[i % len(payloads)]
            form = {"fx": str(im.camera.fx), "fy": str(im.camera.fy), "cx": str(im.camera.cx),
                    "cy": str(im.camera.cy)}
            if a.map_id:
                form["map_id"] = a.map_id
            t0 = time.perf_counter()
            r = c.post("/localize", files={"image": (im.path.name, data)}, data=form)
            ms = (time.perf_counter() - t0) * 1e3
            body = r.json()
            est = None
            if r.status_code == 200 and body.get("success"):
                cw = body["cam_from_world"]
                est = Pose.from_Rt(cw["rotation"], cw["translation"])
            dp, dr = pose_errors(im.cam_from_world, est)
            lat.append(ms)
            recs.append({"file": im.file, "status": r.status_code, "latency_ms": ms,
                         "success": bool(body.get("success")), "position_error_m": dp,
                         "rotation_error_deg": dr, "server_timings_ms": body.get("timings_ms")})
    ok = [r for r in recs if r["success"]]
    summary = {"url": a.url, "scene": a.scene, "map_id": a.map_id, "requests": len(recs),
               "latency_ms_p50": float(np.percentile(lat, 50)),
               "latency_ms_p95": float(np.percentile(lat, 95)),
               "success_fraction": len(ok) / len(recs),
               "median_position_m": float(np.median([r["position_error_m"] for r in recs])),
               "median_rotation_deg": float(np.median([r["rotation_error_deg"] for r in recs]))}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"summary": summary, "requests": recs}, indent=1,
                                      default=lambda o: None))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
