# syntax=docker/dockerfile:1
# CPU-only image of the cddm prediction service (REST :8000, gRPC :50051).
# Build from the repository root:  docker build -f deploy/Dockerfile -t cddm:latest .
# deploy/test_image.sh builds it (podman or Docker, offline where the machine has no
# registry and no PyTorch index) and tries it: seeded answers, health, drain, size.
# The shipped registry/ is baked in; mount another one at /models and set
# CDDM_REGISTRY=/models to serve it instead.

# Both stages start from one Python 3.11 (the venv is built in one and run in the other,
# so the interpreter must sit at the same path). deploy/test_image.sh passes local
# Debian bookworm images (deploy/base_image.sh) where python:3.11-slim cannot be pulled.
ARG BASE=python:3.11-slim
ARG BUILD_BASE=python:3.11-slim

# Wheels to install from instead of the indexes. Empty here: a plain build downloads the
# lock's files (torch==2.13.0+cpu from the PyTorch CPU index). deploy/test_image.sh
# replaces this stage with a folder holding every file of the lock, torch's CPU wheel from
# pip's local find-links among them (--build-context wheels=DIR): nothing is downloaded.
FROM scratch AS wheels

FROM ${BUILD_BASE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# g++ builds the fused native sampler (cddm/model/_fused.cpp) and brings strip; both stay
# in this stage (the local build base has them already).
RUN if ! command -v g++ >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends g++ \
      && rm -rf /var/lib/apt/lists/*; \
    fi
# Exactly the locked runtime versions, every file checked against its hash
# (requirements.lock, `make lock`; torch==2.13.0+cpu, which keeps CUDA libraries out).
COPY requirements.lock ./
RUN --mount=type=bind,from=wheels,target=/wheels \
    python3 -m venv /opt/venv \
 && if ls /wheels/*.whl >/dev/null 2>&1; then set -- --no-index --find-links /wheels; \
    else set -- --extra-index-url https://download.pytorch.org/whl/cpu; fi \
 && /opt/venv/bin/pip install --require-hashes --only-binary=:all: "$@" -r requirements.lock
COPY pyproject.toml setup.py README.md ./
COPY cddm ./cddm
COPY service ./service
COPY protos ./protos
# gRPC code is generated from the .proto first, then packaged with the service (its
# dependencies are all in the lock already). The check runs outside /src, on the
# installed package (in /src, `python -c` would import the source tree instead).
RUN /opt/venv/bin/python -m service.proto \
 && /opt/venv/bin/pip install --no-deps --no-build-isolation . \
 && cd / && /opt/venv/bin/python -c "from cddm.model import fused; assert fused.available(), 'fused sampler not built'"
# What serving never reads (deploy/test_image.sh shows the service works without it):
# torch's C++ headers (only for compiling extensions), its test suite, test programs and
# test libraries, every package's tests/ folder, pip itself; libtorch's symbol tables
# (strip --strip-unneeded keeps the dynamic symbols; -90 MB). Bytecode stays: it was
# compiled at install, and a read-only root could not cache it at start-up.
RUN set -eu; sp=/opt/venv/lib/python3.11/site-packages; \
    rm -rf "$sp/torch/include" "$sp/torch/test" "$sp/torch/share/cmake" \
      "$sp"/torch/lib/lib*test*.so "$sp/torch/lib/libbackend_with_compiler.so" \
      "$sp/torch/lib/libaoti_custom_ops.so"; \
    find "$sp/torch/bin" -mindepth 1 ! -name torch_shm_manager -exec rm -rf {} +; \
    find "$sp" -depth -type d -name tests -exec rm -rf {} +; \
    strip --strip-unneeded "$sp/torch/lib/libtorch_cpu.so" "$sp/torch/lib/libtorch_python.so"; \
    /opt/venv/bin/python -m pip uninstall -y -q pip; \
    rm -f /opt/venv/bin/pip*; \
    cd / && /opt/venv/bin/python -c "import torch, service.main, cddm.model.fused as f; assert f.available()"

FROM ${BASE} AS runtime
RUN useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin cddm
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --chown=cddm:cddm registry ./registry
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    CDDM_REGISTRY=/app/registry \
    CDDM_HOST=0.0.0.0 \
    CDDM_HTTP_PORT=8000 \
    CDDM_GRPC_PORT=50051 \
    CDDM_DRAIN_SECONDS=7
# The drain (7 s) + 1 s of sending stays inside `docker stop`'s default 10 s before SIGKILL.
USER cddm
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=2s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os,sys,urllib.request; port = os.environ.get('CDDM_HTTP_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(f'http://127.0.0.1:{port}/healthz', timeout=2).status == 200 else 1)"]
# Exec form: the server is PID 1 and receives SIGTERM itself (it drains, then exits).
ENTRYPOINT ["cddm", "serve"]
