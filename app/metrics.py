"""Prometheus metrics on a per-app ``CollectorRegistry``: two apps in one process (as in the
tests) never share counters. Gauges are set from their sources when /metrics is scraped."""

from __future__ import annotations

from collections.abc import Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
JOB_STATES = ("queued", "running", "succeeded", "failed")  # cancelled jobs are removed


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter("scanloc_http_requests", "HTTP requests by route and status",
                                ["method", "route", "status"], registry=r)
        self.request_seconds = Histogram(
            "scanloc_http_request_duration_seconds", "HTTP request latency by route",
            ["method", "route"], buckets=_LATENCY_BUCKETS, registry=r)
        self.stage_seconds = Histogram(
            "scanloc_localize_stage_seconds", "localization time per stage",
            ["stage"], buckets=_LATENCY_BUCKETS, registry=r)
        self.localizations = Counter("scanloc_localizations", "localizations by outcome",
                                     ["outcome"], registry=r)
        self.maps_loaded = Gauge("scanloc_maps_loaded", "maps loaded and served", registry=r)
        self.jobs = Gauge("scanloc_jobs", "map-building jobs by state", ["state"], registry=r)
        self.localize_in_flight = Gauge("scanloc_localize_in_flight",
                                        "localizations running or waiting", registry=r)

    def observe_stages(self, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stage_seconds.labels(stage).observe(ms / 1e3)

    def render(self, maps_loaded: int, jobs_by_state: Mapping[str, int], in_flight: int) -> bytes:
        self.maps_loaded.set(maps_loaded)
        for s in JOB_STATES:
            self.jobs.labels(s).set(jobs_by_state.get(s, 0))
        self.localize_in_flight.set(in_flight)
        return generate_latest(self.registry)
