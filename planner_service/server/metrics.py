"""All Prometheus metrics of the service, in one object with its own registry.

Each app owns a `Metrics` (so tests can run several apps in one process). Names carry the `planner_` prefix,
durations are seconds with buckets sized for the 500 ms frame budget, labels are low-cardinality: a route
template (`handler`, never the raw path; `unmatched` for a path no route serves), an HTTP method and code, a
failure reason, a pipeline stage. Never a vehicle id or request id. The registry also holds the standard
`process_*` (resident memory, CPU seconds, open fds) and `python_*` (platform, GC) collectors and
`planner_build_info`.
"""

from __future__ import annotations

import platform
from importlib.metadata import version

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.gc_collector import GCCollector
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector

from planner_service import __version__

# Dense below 500 ms (the frame budget), coarse above it so overload is still visible.
BUDGET_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5,
                  0.75, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
# One reason per status code and cause: 400 malformed_request, 401 unauthorized, 404 not_found, 405
# method_not_allowed, 408 request_timeout, 409 out_of_order, 413 payload_too_large, 415 unsupported_media_type,
# 422 invalid_input, 499 cancelled; 503 queue_full, deadline, admission, busy, not_ready, session_limit; 500 internal.
FAILURE_REASONS = ("malformed_request", "unauthorized", "not_found", "method_not_allowed", "request_timeout",
                   "out_of_order", "payload_too_large", "unsupported_media_type", "invalid_input", "cancelled",
                   "queue_full", "deadline", "admission", "busy", "not_ready", "session_limit", "internal")
UNMATCHED = "unmatched"  # the handler label of a request no route serves
# The method label's values: any other method a client makes up is `other` (one series, not one per word).
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS"})
STAGES = ("vis_enc", "core_gen", "other")
# Where a request was when its deadline passed (or was known to be unmeetable, at admission).
DEADLINE_STAGES = ("admission", "upload", "decode", "queue", "vis_enc", "prefix", "step")
ABORT_STAGES = ("vis_enc", "prefix", "step")


class Metrics:
    def __init__(self):
        # `*_created` samples are separate gauges in the text format, one more series per counter and histogram
        # child that nothing here reads: off for the process.
        disable_created_metrics()
        self.registry = r = CollectorRegistry()
        ProcessCollector(registry=r)  # process_resident_memory_bytes, process_cpu_seconds_total, ...
        PlatformCollector(registry=r)  # python_info
        GCCollector(registry=r)  # python_gc_*
        self.build_info = Gauge("planner_build_info", "the running build (value 1)",
                                ["version", "python", "torch"], registry=r)
        self.build_info.labels(__version__, platform.python_version(), _torch_version()).set(1)
        self.requests = Counter("planner_requests", "API responses by route template, method and HTTP status code",
                                ["handler", "method", "code"], registry=r)
        self.failures = Counter("planner_request_failures", "failed API requests by reason", ["reason"],
                                registry=r)
        for reason in FAILURE_REASONS:  # export every reason at zero, so rate() works from the first scrape
            self.failures.labels(reason)
        self.request_duration = Histogram("planner_request_duration_seconds", "API requests: arrival to response, "
                                          "by route template and method", ["handler", "method"],
                                          buckets=BUDGET_BUCKETS, registry=r)
        self.queue_duration = Histogram("planner_queue_duration_seconds", "plan requests: waiting for the worker",
                                        buckets=BUDGET_BUCKETS, registry=r)
        self.decode_duration = Histogram("planner_decode_duration_seconds",
                                         "plan requests: body parse + image decode + resize",
                                         buckets=BUDGET_BUCKETS, registry=r)
        self.stage_duration = Histogram("planner_stage_duration_seconds", "model stages per batch", ["stage"],
                                        buckets=BUDGET_BUCKETS, registry=r)
        for stage in STAGES:
            self.stage_duration.labels(stage)
        self.deadline_exceeded = Counter("planner_deadline_exceeded", "plan requests answered 503 for their "
                                         "deadline, by the stage they were in", ["stage"], registry=r)
        for stage in DEADLINE_STAGES:
            self.deadline_exceeded.labels(stage)
        self.plans_aborted = Counter("planner_plans_aborted", "worker batches dropped at a stage boundary because "
                                     "no request of the batch was still waited for", ["stage"], registry=r)
        for stage in ABORT_STAGES:
            self.plans_aborted.labels(stage)
        self.own_measurements = Counter("planner_admission_measurements", "plans of random inputs the idle worker "
                                        "timed because admission was refusing on old figures", registry=r)
        self.bodies_inflight = Gauge("planner_inflight_bodies", "request bodies being read or decoded", registry=r)
        self.body_bytes_inflight = Gauge("planner_inflight_body_bytes", "bytes reserved by bodies being read or "
                                         "decoded", registry=r)
        self.decode_pending = Gauge("planner_decode_pending_images", "images waiting for or in the decode pool",
                                    registry=r)
        self.service_time = Gauge("planner_service_time_estimate_seconds", "admission's running service-time "
                                  "estimates (quantile of recent samples)", ["part"], registry=r)
        self.batch_size = Histogram("planner_batch_size", "plans per worker batch", buckets=BATCH_BUCKETS,
                                    registry=r)
        self.ready = Gauge("planner_ready", "1 while /v2/health/ready answers 200 (loaded, warmed up, self-checked, "
                           "not draining), else 0", registry=r)
        self.inflight = Gauge("planner_inflight_requests", "API requests being handled", registry=r)
        self.queue_size = Gauge("planner_queue_size", "plans waiting for the worker", registry=r)
        self.active_sessions = Gauge("planner_active_sessions", "live per-vehicle streaming sessions", registry=r)
        self.access_log_dropped = Counter("planner_access_log_dropped", "access log lines dropped because the log "
                                          "stream fell behind (server/access.py)", registry=r)
        self.model_info = Gauge("planner_model_info", "the served checkpoint (value 1)",
                                ["name", "version", "sha256", "trained"], registry=r)

    def set_model(self, name: str, version: str, sha256: str, trained: bool) -> None:
        self.model_info.clear()
        self.model_info.labels(name, version, sha256, str(trained).lower()).set(1)

    def watch_cuda(self, device) -> None:
        """Export the CUDA caching allocator's memory for `device` at every scrape."""
        self.registry.register(_CudaMemoryCollector(device))

    def observe_request(self, handler: str, method: str, code: int, seconds: float) -> None:
        method = method if method in METHODS else "other"
        self.requests.labels(handler, method, str(code)).inc()
        self.request_duration.labels(handler, method).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)


def _torch_version() -> str:
    try:
        return version("torch")
    except Exception:  # noqa: BLE001 - a build label, never a reason to fail
        return "unknown"


class _CudaMemoryCollector:
    def __init__(self, device):
        self.device = device

    def collect(self):
        import torch

        for name, fn, doc in (
            ("planner_cuda_memory_allocated_bytes", torch.cuda.memory_allocated, "tensor memory in use"),
            ("planner_cuda_memory_reserved_bytes", torch.cuda.memory_reserved, "memory held by the allocator"),
            ("planner_cuda_memory_max_allocated_bytes", torch.cuda.max_memory_allocated, "peak tensor memory"),
        ):
            yield GaugeMetricFamily(name, doc, value=fn(self.device))
