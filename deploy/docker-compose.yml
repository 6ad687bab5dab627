# The service next to a Prometheus that scrapes it and a Grafana that shows it.
#   docker compose -f deploy/docker-compose.yml up --build
# REST http://localhost:8000 (OpenAPI at /docs), gRPC localhost:50051,
# Prometheus http://localhost:9090, Grafana http://localhost:3000 (sign in as admin with
# GF_SECURITY_ADMIN_PASSWORD; anonymous users may only view).
# Every port is published on 127.0.0.1 only: to open one to the network, drop the
# "127.0.0.1:" prefix (and set CDDM_API_KEYS for the service first).
services:
  cddm:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: cddm:latest
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:50051:50051"
    environment:
      CDDM_HOST: "0.0.0.0"  # inside the container; the ports below decide who reaches it
      CDDM_HTTP_PORT: "8000"
      CDDM_GRPC_PORT: "50051"
      CDDM_TORCH_THREADS: "1"
      CDDM_BATCH_WINDOW_MS: "1.0"
      CDDM_DRAIN_SECONDS: "10"
      # To serve another registry, mount it and point CDDM_REGISTRY at it:
      # CDDM_REGISTRY: /models
    # volumes:
    #   - ../registry:/models:ro
    stop_grace_period: 15s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --web.enable-lifecycle
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./alerts.yml:/etc/prometheus/alerts.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - cddm

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GF_ADMIN_PASSWORD:-change-me}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer  # anonymous users may look, never edit
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
