#!/usr/bin/env bash
# Container start: when the models volume holds no map yet, copy the demo map built into the
# image (SCANLOC_SEED_MODELS, default /opt/scanloc/seed-models) or, without it, build one;
# then serve.
# Extra arguments go to the launcher (python -m app.server --help, e.g. --log-level debug).
# Run ONE building server process per models dir: the job worker and its SQLite records are
# per process; any number of read-only replicas (SCANLOC_ROLE=replica, docker-compose.yml)
# may serve the same dir: they write nothing, build no demo map, and pick up the builder's
# maps (SCANLOC_MAP_POLL_S). The launcher (app/server.py) closes idle keep-alive connections
# after SCANLOC_KEEP_ALIVE_TIMEOUT_S seconds (default 5), connections whose headers take more
# than SCANLOC_HEADER_TIMEOUT_S (10), and the oldest of more than
# SCANLOC_MAX_PENDING_CONNECTIONS (512) waiting for headers (see app/settings.py).
set -euo pipefail
models="${SCANLOC_MODELS_DIR:-/data/models}"
default_map="${SCANLOC_DEFAULT_MAP:-demo}"
port="${PORT:-8000}"
if [ "${SCANLOC_ROLE:-all}" = replica ]; then
  echo "scanloc: read-only replica of the maps in $models (the builder writes them)" >&2
else
  mkdir -p "$models"
  seed="${SCANLOC_SEED_MODELS:-/opt/scanloc/seed-models}/$default_map"
  if ! compgen -G "$models/*/map.json" >/dev/null && [ -f "$seed/map.json" ]; then
    echo "scanloc: no map in $models: copying the image's demo map '$default_map'" >&2
    cp -r "$seed" "$models/.$default_map.copy" && mv "$models/.$default_map.copy" "$models/$default_map"
  fi
  if ! compgen -G "$models/*/map.json" >/dev/null; then
    echo "scanloc: no map in $models: building the demo map '$default_map' (first start only)" >&2
    scene="$models/.demo-scene"
    if [ ! -f "$scene/cameras.json" ]; then
      scanloc demo-scene "$scene" --seed 0
    fi
    scanloc build-map "$scene" --out "$models/$default_map" --preset demo
  fi
fi
exec python -m app.server --host 0.0.0.0 --port "$port" "$@"
