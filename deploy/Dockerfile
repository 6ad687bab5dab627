# syntax=docker/dockerfile:1
# CPU-only image of the cddm prediction service (REST :8000, gRPC :50051).
# Build from the repository root:  docker build -f deploy/Dockerfile -t cddm:latest .
# The shipped registry/ is baked in; mount another one at /models and set
# CDDM_REGISTRY=/models to serve it instead.

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# g++ builds the fused native sampler (cddm/model/_fused.cpp); it stays in this stage.
RUN apt-get update && apt-get install -y --no-install-recommends g++ \
 && rm -rf /var/lib/apt/lists/*
# Exactly the locked runtime versions, every file checked against its hash
# (requirements.lock, `make lock`; torch==2.13.0+cpu from the CPU wheel index, which
# keeps CUDA libraries out of the image).
COPY requirements.lock ./
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip install --require-hashes \
      --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.lock
COPY pyproject.toml setup.py README.md ./
COPY cddm ./cddm
COPY service ./service
COPY protos ./protos
# gRPC code is generated from the .proto first, then packaged with the service (its
# dependencies are all in the lock already).
RUN /opt/venv/bin/python -m service.proto \
 && /opt/venv/bin/pip install --no-deps --no-build-isolation . \
 && /opt/venv/bin/python -c "from cddm.model import fused; assert fused.available(), 'fused sampler not built'"

FROM python:3.11-slim AS runtime
RUN useradd --system --uid 10001 --home-dir /app cddm
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --chown=cddm:cddm registry ./registry
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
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
