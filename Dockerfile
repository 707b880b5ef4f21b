# scanloc service image: `docker build -t scanloc . && docker run -p 8000:8000 -v scanloc-models:/data/models scanloc`
# The synthetic demo map is built into the image (about 2.5 minutes of the image build): on a
# first start with an empty models volume it is copied there, and the container answers in
# seconds. The base image is named by tag: pin it by digest in your registry
# (FROM python:3.11-slim@sha256:...); the project's build machines reach no image registry.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# open3d's shared libraries: libusb, OpenMP, and libGL/libEGL (linked even when headless)
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 libegl1 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin scanloc

WORKDIR /opt/scanloc
COPY pyproject.toml README.md requirements.lock ./
# every package, setuptools included, by version and sha256 (make lock)
RUN pip install --require-hashes -r requirements.lock
COPY core ./core
COPY app ./app
RUN pip install --no-deps . && python -c "import open3d, app.main, app.server, core.build.mapbuild"
# the demo map, copied into an empty models volume at the first start (docker-entrypoint.sh)
RUN scanloc demo-scene /opt/scanloc/demo-scene --seed 0 \
    && scanloc build-map /opt/scanloc/demo-scene --out /opt/scanloc/seed-models/demo \
        --preset demo --work-dir /opt/scanloc/demo-work \
    && rm -rf /opt/scanloc/demo-work

COPY scripts/docker-entrypoint.sh /usr/local/bin/scanloc-entrypoint

ENV SCANLOC_MODELS_DIR=/data/models \
    SCANLOC_DEFAULT_MAP=demo \
    SCANLOC_KEEP_ALIVE_TIMEOUT_S=5 \
    PORT=8000
RUN mkdir -p /data/models && chown scanloc:scanloc /data/models
VOLUME ["/data/models"]

USER scanloc
WORKDIR /home/scanloc
EXPOSE 8000
# healthy = ready: the default map is loaded (/readyz); docker-compose.yml uses this one too
HEALTHCHECK --interval=15s --timeout=5s --start-period=2m --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('PORT', '8000'), timeout=4)" || exit 1

ENTRYPOINT ["scanloc-entrypoint"]
