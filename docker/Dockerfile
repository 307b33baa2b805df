# ultraslow images, built from the repository root (compose does this: context "..").
#
#   runtime  simulator and controller: the project without the `train` extra, so no torch
#            (the controller never imports it; DESIGN.md)
#   trainer  runtime plus torch 2.13.0 (CPU wheel) and the `train` extra (cvxpy, Clarabel, SCS)
#   cluster  runtime plus the `cluster` extra (Ray): campaign head, workers and driver
#
#   docker build -f docker/Dockerfile --target runtime -t ultraslow:runtime .
#   docker build -f docker/Dockerfile --target trainer -t ultraslow:trainer .
#   docker build -f docker/Dockerfile --target runtime --build-arg OFFSCREEN=1 ...   # + EGL/OSMesa
#
# With no network, from a wheel folder filled by docker/fetch-wheels.sh (BuildKit, Docker >= 23;
# the base image must already be on the host):
#
#   docker build -f docker/Dockerfile --build-arg OFFLINE=1 --build-context wheels=docker/wheels \
#       --target runtime -t ultraslow:runtime .
#
# Every install is pinned by the repository's constraints.txt, as `make install` does. The
# dependencies are installed before the sources are copied: an edit of the sources rebuilds only
# the last layers.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- wheels: empty unless the build is given `--build-context wheels=<folder>` ----------------
FROM scratch AS wheels

# ---- base: Python, system libraries, the dependencies ----------------------------------------
FROM ${PYTHON_IMAGE} AS base

# OFFSCREEN=1 adds the libraries MuJoCo needs to render without a display (EGL, OSMesa);
# simulation, control and the report's plots (matplotlib Agg) do not need them.
# OFFLINE=1: no Debian packages (the wheels bring their own libraries) and pip installs from
# the wheel folder only.
ARG OFFSCREEN=0
ARG OFFLINE=0
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    MPLBACKEND=Agg

# libgomp1: OpenMP runtime of the scientific wheels; iproute2: `ip link` to inspect CAN
# interfaces from inside a container that shares the host's network (CAN variant).
RUN set -eux; \
    if [ "$OFFLINE" != "1" ]; then \
        apt-get update; \
        apt-get install -y --no-install-recommends libgomp1 iproute2; \
        if [ "$OFFSCREEN" = "1" ]; then \
            apt-get install -y --no-install-recommends libegl1 libgl1 libosmesa6; \
        fi; \
        rm -rf /var/lib/apt/lists/*; \
    fi

RUN useradd --create-home --uid 1000 go2 \
    && mkdir -p /runs /models \
    && chown go2:go2 /runs /models

WORKDIR /opt/ultraslow
COPY pyproject.toml constraints.txt ./
COPY docker/requirements.py docker/
RUN --mount=type=bind,from=wheels,target=/wheels \
    set -eu; \
    if [ "$OFFLINE" = "1" ]; then export PIP_NO_INDEX=1 PIP_FIND_LINKS=/wheels; fi; \
    python docker/requirements.py pyproject.toml > /tmp/requirements.txt; \
    pip install -c constraints.txt -r /tmp/requirements.txt "setuptools>=68"

# The sources last: editing them does not reinstall the dependencies above.
COPY README.md ./
COPY go2/ go2/
COPY sim_server/ sim_server/
COPY controller/ controller/
COPY estimator/ estimator/
COPY trainer/ trainer/
COPY tools/ tools/

# ---- runtime: simulator and controller (no torch) ------------------------------------------
FROM base AS runtime
RUN pip install -c constraints.txt --no-deps --no-build-isolation . \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
    && ultraslow --help > /dev/null
USER go2
WORKDIR /runs
ENTRYPOINT []
CMD ["ultraslow", "--help"]

# ---- trainer: + torch (CPU wheel) and the train extra --------------------------------------
FROM runtime AS trainer
USER root
WORKDIR /opt/ultraslow
ARG OFFLINE=0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# torch first from the CPU index (PyPI's Linux wheel would pull CUDA), then the extra; the
# constraint torch==2.13.0 matches the CPU build's 2.13.0+cpu.
RUN --mount=type=bind,from=wheels,target=/wheels \
    set -eu; \
    if [ "$OFFLINE" = "1" ]; then export PIP_NO_INDEX=1 PIP_FIND_LINKS=/wheels; \
    else export PIP_INDEX_URL="$TORCH_INDEX_URL"; fi; \
    pip install -c constraints.txt torch==2.13.0; \
    unset PIP_INDEX_URL; \
    python docker/requirements.py pyproject.toml train > /tmp/requirements-train.txt; \
    pip install -c constraints.txt -r /tmp/requirements-train.txt \
    && python -c "import torch, cvxpy; print('torch', torch.__version__, 'cvxpy', cvxpy.__version__)"
USER go2
WORKDIR /runs
CMD ["ultraslow", "--help"]

# ---- cluster: + Ray (the `cluster` extra), for campaigns across hosts -----------------------
FROM runtime AS cluster
USER root
WORKDIR /opt/ultraslow
RUN pip install -c constraints.txt ".[cluster]" \
    && python -c "import ray; print('ray', ray.__version__)"
USER go2
WORKDIR /runs
CMD ["ray", "--help"]
