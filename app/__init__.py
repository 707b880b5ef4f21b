"""scanloc HTTP service (FastAPI). Build it with ``app.main.create_app``.

- settings: environment configuration (``SCANLOC_*``)
- errors: HTTP-only errors and the one handler that renders every error as JSON
- registry: loaded maps, hot-swappable
- jobs: map-building jobs (SQLite records, background worker)
- limiter: bounded localization concurrency (503 when the queue is full, 504 past the deadline)
- imaging: upload checks (format by magic bytes, size, pixels) and decoding
- archive: safe extraction of uploaded scene archives
- metrics: Prometheus metrics on a per-app registry
- routes: the endpoints
"""
