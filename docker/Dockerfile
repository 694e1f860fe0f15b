# One image for every LAGO process (router, robot_sim, inference, planner, refiner).
#
#   docker build -f docker/Dockerfile -t lago:cpu .
#   docker build -f docker/Dockerfile -t lago:cuda \
#       --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#   docker build -f docker/Dockerfile -t lago:cpu --network host \
#       --build-arg BASE_IMAGE=lago-base:local --build-arg TORCH_INDEX= \
#       --build-arg TORCH_FIND_LINKS=http://127.0.0.1:8765/ .
#
# BASE_IMAGE: any Debian-like image with python3 (>= 3.11, with venv) and apt; the default is
# the public python:3.11-slim. A host without a registry builds a local one from Debian's
# packages (tests/deploy/test_compose_engine.py shows how: debootstrap + docker import).
# TORCH_SPEC / TORCH_INDEX pick the PyTorch build installed before the package: the default is
# the CPU wheel of torch 2.13.0; a CUDA wheel index gives the GPU build (choose the CUDA
# version your driver supports from the indexes pytorch.org lists for this release).
# TORCH_FIND_LINKS (a URL or path pip's --find-links takes) adds a place to find the torch
# wheel; with TORCH_INDEX empty it is the only one (the PyPI torch wheel is a CUDA build of
# several GB, so PyPI is never asked for torch). The package's own `torch==2.13.0` requirement
# is then already satisfied (a local version label such as +cpu or +cu128 matches it), so
# `pip install .` does not replace it.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX="https://download.pytorch.org/whl/cpu"
ARG TORCH_FIND_LINKS=""

# Everything is installed into a venv: it works the same on python:3.11-slim and on a Debian
# base whose system Python refuses pip installs (PEP 668).
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# EGL/GL libraries for MuJoCo's offscreen rendering (camera images, videos); Mesa's software
# renderer is used when no GPU driver is mounted.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libgl1-mesa-dri libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

# An unprivileged user; the services need no root (realtime priority is best effort).
RUN useradd --create-home --uid 1000 lago && python3 -m venv /opt/venv
WORKDIR /app

# torch first, in its own layer: it is by far the largest download and changes least. Its own
# dependencies are in the lock (installed next), so nothing but the wheel is taken from here.
RUN set -e; \
    src="${TORCH_INDEX:+--index-url $TORCH_INDEX}"; \
    [ -n "$src" ] || src="--no-index"; \
    pip install --no-deps $src ${TORCH_FIND_LINKS:+--find-links "$TORCH_FIND_LINKS"} "${TORCH_SPEC}"

# Every other dependency at the version in the lock, then the package itself without resolving
COPY requirements.lock ./
RUN pip install -r requirements.lock
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY lago ./lago
RUN pip install --no-deps . && pip check

# Stack files and zenoh configs are read from the working directory at run time
# (docker-compose.yml mounts checkpoints/, certs/ and runs/ next to them). runs/ is the only
# place the services write; it belongs to the unprivileged user.
COPY config ./config
RUN mkdir -p /app/checkpoints /app/runs /app/certs && chown -R lago:lago /app/runs
USER lago

EXPOSE 7447
# docker-compose.yml gives each container its full command: lago <sub-command> ...
CMD ["lago", "--help"]
