# Prometheus configuration for the cddm service (used by docker-compose; the
# target is the compose service name). Tests point it at a loopback service.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: cddm
    metrics_path: /metrics
    static_configs:
      - targets: ["cddm:8000"]
