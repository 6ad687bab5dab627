"""Prometheus metrics, registered on an injected CollectorRegistry (never the
global one at import time). Base units; millisecond-scale latency buckets."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)


class Metrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.requests = Counter(
            "cddm_requests",
            "Predict requests by outcome.",
            ("protocol", "model", "steps", "code"),
            registry=registry,
        )
        self.request_duration = Histogram(
            "cddm_request_duration_seconds",
            "Predict latency from arrival to response.",
            ("protocol", "model", "steps"),
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.queue_duration = Histogram(
            "cddm_queue_duration_seconds",
            "Time a request waits before its sampler call.",
            ("model", "steps"),
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.inference_duration = Histogram(
            "cddm_inference_duration_seconds",
            "Duration of one batched sampler call.",
            ("model", "steps"),
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.batch_agents = Histogram(
            "cddm_batch_agents",
            "Target agents per sampler call.",
            ("model", "steps"),
            buckets=BATCH_BUCKETS,
            registry=registry,
        )
        self.predicted_agents = Counter(
            "cddm_predicted_agents",
            "Target agents predicted.",
            ("model", "steps"),
            registry=registry,
        )
        self.samples = Counter(
            "cddm_samples", "Future trajectories sampled.", ("model", "steps"), registry=registry
        )
        self.inflight = Gauge(
            "cddm_inflight_requests", "Predict requests being handled.", registry=registry
        )
        self.queue_depth = Gauge(
            "cddm_queue_depth", "Requests waiting for a sampler call.", registry=registry
        )
        self.refused_versions = Gauge(
            "cddm_registry_refused_versions",
            "Registry versions refused at load (value 1; the reason is logged and in /v1/models).",
            ("model", "version"),
            registry=registry,
        )
        self.model_info = Gauge(
            "cddm_model_info",
            "Served model versions (value 1).",
            ("model", "version", "steps"),
            registry=registry,
        )
