groups:
  - name: cddm
    rules:
      - alert: CddmHighP99Latency
        expr: |
          histogram_quantile(0.99,
            sum by (le, protocol) (rate(cddm_request_duration_seconds_bucket[5m]))) > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "cddm p99 latency above 50 ms ({{ $labels.protocol }})"
      - alert: CddmErrorRate
        expr: |
          sum(rate(cddm_requests_total{code=~"internal|unavailable|deadline_exceeded"}[5m]))
            / clamp_min(sum(rate(cddm_requests_total[5m])), 1e-9) > 0.01
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "more than 1% of cddm requests fail on the server side"
      - alert: CddmSheddingLoad
        expr: sum(rate(cddm_requests_total{code="resource_exhausted"}[5m])) > 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "cddm is shedding load (queue full): add replicas"
