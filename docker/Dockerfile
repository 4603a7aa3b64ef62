# The cell service. Build from the repository root:
#   docker build -f docker/Dockerfile -t lfd-grasp-cell .
FROM python:3.11-slim
# open3d's wheel links libgomp and libusb (see tools/setup.sh)
RUN apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        libgomp1 libusb-1.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md* ./
COPY cell ./cell
COPY drivers ./drivers
COPY config ./config
COPY docs/schemas ./docs/schemas
COPY docker/cell.docker.yaml ./docker/cell.docker.yaml
# /app/.cache: the collision area's sphere-decomposition cache (written at first start)
RUN pip install --no-cache-dir -e . && useradd --system --uid 1000 cell && mkdir -p /data /app/.cache \
        && chown cell /data /app/.cache
USER cell
VOLUME /data
# Zenoh client of the router (docker/compose.yaml); DB on the volume.
CMD ["cell", "serve", "--sim", "--config", "/app/docker/cell.docker.yaml", "--db", "/data/cell.db"]
