# scanloc behind nginx: two serving replicas and one builder share the `models` volume.
#
#   export SCANLOC_API_KEY=change-me      # the admin key (X-API-Key): required
#   docker compose up -d --build          # http://localhost:8000 (SCANLOC_PORT to change)
#
# - builder: the only process that writes maps (POST /maps, DELETE /maps/{id}, GET /jobs/{id},
#   all routed to it by the proxy); on a first start with an empty volume it copies the demo
#   map built into the image (seconds; the replicas answer /readyz 503 until it is there). No
#   published port.
# - replica1, replica2: serve /localize and the map listings from the volume mounted
#   read-only (SCANLOC_ROLE=replica: they write nothing); every SCANLOC_MAP_POLL_S seconds they
#   load new and changed maps and drop deleted ones, without a restart.
# - proxy: nginx (deploy/nginx.conf), the one public port, balancing the replicas.
# README "Docker" has the details.

x-scanloc: &scanloc
  build: .
  image: scanloc:latest
  restart: unless-stopped
  # the image's healthcheck: ready = the default map is loaded (/readyz)

x-replica: &replica
  <<: *scanloc
  mem_limit: ${SCANLOC_REPLICA_MEMORY:-3g}  # a served map and its queries
  environment:
    SCANLOC_ROLE: replica
    SCANLOC_MAP_POLL_S: "5"
    SCANLOC_DEFAULT_MAP: ${SCANLOC_DEFAULT_MAP:-demo}
    SCANLOC_API_KEY: ${SCANLOC_API_KEY:?set SCANLOC_API_KEY, the admin key}
  volumes:
    - models:/data/models:ro

services:
  builder:
    <<: *scanloc
    mem_limit: ${SCANLOC_BUILDER_MEMORY:-12g}  # map builds (each in its own process)
    environment:
      SCANLOC_ROLE: all
      SCANLOC_MAP_POLL_S: "5"
      SCANLOC_DEFAULT_MAP: ${SCANLOC_DEFAULT_MAP:-demo}
      SCANLOC_API_KEY: ${SCANLOC_API_KEY:?set SCANLOC_API_KEY, the admin key}
    volumes:
      - models:/data/models
    # no `ports`: reached through the proxy only (admin routes), or `docker compose exec`

  replica1: *replica
  replica2: *replica

  proxy:
    image: nginx:1.28-alpine  # >= 1.27.3: `server ... resolve` in open-source nginx
    restart: unless-stopped
    ports:
      - "${SCANLOC_PORT:-8000}:8080"
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    mem_limit: 256m
    depends_on:  # the proxy starts once the services answer /readyz
      replica1:
        condition: service_healthy
      replica2:
        condition: service_healthy
      builder:
        condition: service_healthy

volumes:
  models: {}
