"""Prometheus metrics of one app instance (names are a contract: dashboards, alerts and the HPA use them).

Each app gets its own ``CollectorRegistry`` so several apps (tests) can live in one process; each registry
also carries prometheus_client's standard process and platform collectors (``process_cpu_seconds_total``,
``process_resident_memory_bytes``, ``process_open_fds``, ``python_info``), so memory and CPU per pod need
no cAdvisor.
"""

from __future__ import annotations

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# 1 ms .. 10 s, roughly 1-2.5-5 per decade.
DURATION_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
# 0.1 ms .. 10 s: refusals and the event loop's lag are sub-millisecond when all is well.
FINE_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5,
                5.0, 10.0)
COUNT_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)
CORR_BUCKETS = (8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768, 65536)
RATIO_BUCKETS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)

# client_closed: the client went away before its answer (nginx's 499); not a server error.
REJECTION_REASONS = ("queue_full", "deadline", "invalid", "too_large", "shutting_down", "not_ready",
                     "client_closed", "connections")
SKIP_REASONS = ("cancelled", "deadline")
ENDPOINTS = ("/filter", "/pose", "/metrics", "/healthz", "/readyz", "/v1/model", "other")


class ServiceMetrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        self.request_duration = Histogram(
            "corrmamba_request_duration_seconds", "HTTP request duration", ["endpoint", "status"],
            buckets=DURATION_BUCKETS, registry=r)
        self.queue_wait = Histogram(
            "corrmamba_queue_wait_seconds", "time from admission to the start of the request's batch",
            buckets=DURATION_BUCKETS, registry=r)
        self.batch_compute = Histogram(
            "corrmamba_batch_compute_seconds", "model time of one batch", buckets=DURATION_BUCKETS,
            registry=r)
        self.batch_size = Histogram(
            "corrmamba_batch_size_requests", "requests per model batch", buckets=COUNT_BUCKETS, registry=r)
        self.batch_correspondences = Histogram(
            "corrmamba_batch_correspondences", "real (unpadded) correspondences per model batch",
            buckets=CORR_BUCKETS, registry=r)
        self.batch_padding = Histogram(
            "corrmamba_batch_padding_ratio", "padded slots / total slots of a batch",
            buckets=RATIO_BUCKETS, registry=r)
        self.request_correspondences = Histogram(
            "corrmamba_request_correspondences", "correspondences per validated request",
            buckets=CORR_BUCKETS, registry=r)
        self.queue_depth_requests = Gauge(
            "corrmamba_queue_depth_requests", "requests waiting for a batch", registry=r)
        self.queue_depth_correspondences = Gauge(
            "corrmamba_queue_depth_correspondences", "correspondences waiting for a batch", registry=r)
        self.in_flight = Gauge(
            "corrmamba_in_flight_requests", "/filter and /pose requests being handled", registry=r)
        self.rejections = Counter(
            "corrmamba_rejections", "rejected requests by reason", ["reason"], registry=r)
        self.pose_duration = Histogram(
            "corrmamba_pose_duration_seconds", "robust pose estimation time", ["method"],
            buckets=DURATION_BUCKETS, registry=r)
        self.model_info = Gauge(
            "corrmamba_model_info", "loaded model (value 1)", ["version", "scan_impl", "dtype", "trained"],
            registry=r)
        self.skipped = Counter(
            "corrmamba_skipped_requests", "queued requests dropped before computing: caller gone or past "
            "its deadline", ["reason"], registry=r)
        self.batch_failures = Counter(
            "corrmamba_batch_failures", "model batches that failed and were rerun set by set", registry=r)
        self.refusal = Histogram(
            "corrmamba_refusal_seconds", "503 answers: from the request's arrival at the app (its headers "
            "parsed) to the refusal written; stage arrival: decided from the headers, body: after reading and "
            "parsing the body (the queue's exact check)", ["stage"], buckets=FINE_BUCKETS, registry=r)
        self.deadline_lateness = Histogram(
            "corrmamba_deadline_lateness_seconds", "answers written after the request's deadline: how long "
            "after it (a 504 at its deadline lands in the first bucket)", buckets=FINE_BUCKETS, registry=r)
        self.loop_lag = Histogram(
            "corrmamba_event_loop_lag_seconds", "how late the event loop ran a 10 ms timer (sampled "
            "continuously): the wait every callback, a refusal's included, may see", buckets=FINE_BUCKETS,
            registry=r)
        self.errors = Counter(
            "corrmamba_errors", "requests answered 500, by cause (model: the model failed on that set alone)",
            ["cause"], registry=r)
        # Zero-valued series exist from the start so rate() and alerts work before the first rejection.
        for reason in REJECTION_REASONS:
            self.rejections.labels(reason=reason)
        for reason in SKIP_REASONS:
            self.skipped.labels(reason=reason)
        for stage in ("arrival", "body"):
            self.refusal.labels(stage=stage)
        for cause in ("model", "internal"):
            self.errors.labels(cause=cause)

    def reject(self, reason: str) -> None:
        self.rejections.labels(reason=reason).inc()

    def set_model_info(self, version: str, scan_impl: str, dtype: str, trained: bool) -> None:
        self.model_info.clear()
        self.model_info.labels(version=version, scan_impl=scan_impl, dtype=dtype,
                               trained=str(bool(trained)).lower()).set(1)

    def render(self) -> bytes:
        return generate_latest(self.registry)
