"""Prometheus metrics, in a registry of the app's own (never the process-global one)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

if TYPE_CHECKING:
    from app.api.runtime import Loaded
    from app.api.workers import WorkerState

__all__ = ["Metrics"]

# Requests take from ~0.3 ms (one trajectory) to seconds (100,000 from NPY).
_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "atgp_http_requests", "HTTP requests.", ["route", "method", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "atgp_http_request_duration_seconds",
            "HTTP request latency, from the first byte in to the last byte out.",
            ["route", "method", "status"],
            buckets=_BUCKETS,
            registry=self.registry,
        )
        self.trajectories = Counter(
            "atgp_trajectories_scored", "Trajectories scored.", registry=self.registry
        )
        self.model = Gauge(
            "atgp_model_info", "1 for each model being served.", ["name", "version"], registry=self.registry
        )
        self.ready = Gauge(
            "atgp_model_ready", "1 when the default model is loaded and serving.", registry=self.registry
        )
        self.reloads = Counter(
            "atgp_model_reloads", "Model load attempts.", ["trigger", "result"], registry=self.registry
        )
        # Admission and limits (app.api.admission, app.api.guard, app.api.limits).
        self.budget_bytes = Gauge(
            "atgp_memory_budget_bytes", "The memory budget for admitted work.", registry=self.registry
        )
        self.budget_in_use = Gauge(
            "atgp_memory_budget_in_use_bytes",
            "Estimated bytes held by the requests admitted now.",
            registry=self.registry,
        )
        self.queue_length = Gauge(
            "atgp_admission_queue_length", "Requests waiting for the memory budget.", registry=self.registry
        )
        self.refused = Counter(
            "atgp_requests_refused",
            "Requests refused or cut by the admission and limits: over_budget (413), queue_full, "
            "queue_timeout, shutting_down (503), client_gone (left while queued), body_timeout (408), "
            "work_timeout (504).",
            ["reason"],
            registry=self.registry,
        )
        self.draining = Gauge(
            "atgp_draining", "1 from a stop signal until the process exits.", registry=self.registry
        )
        self.grpc_requests = Counter(
            "atgp_grpc_requests", "gRPC calls (ATGP_GRPC_PORT).", ["method", "code"], registry=self.registry
        )
        self.grpc_latency = Histogram(
            "atgp_grpc_request_duration_seconds",
            "gRPC call latency, from the message in to the answer handed to gRPC.",
            ["method", "code"],
            buckets=_BUCKETS,
            registry=self.registry,
        )
        # With several worker processes: each one's versions and reload generation (app.api.workers).
        self.worker_model = Gauge(
            "atgp_worker_model_info",
            "1 for each model each worker process serves (several workers only).",
            ["pid", "name", "version"],
            registry=self.registry,
        )
        self.worker_generation = Gauge(
            "atgp_worker_reload_generation",
            "The reloads each worker process has applied (several workers only).",
            ["pid"],
            registry=self.registry,
        )
        # labels() costs a lock and a dict lookup; the hot path reuses the children.
        self._children: dict[tuple[str, str, int], tuple[Counter, Histogram]] = {}

    def observe(self, route: str, method: str, status: int, seconds: float) -> None:
        key = (route, method, status)
        children = self._children.get(key)
        if children is None:
            labels = {"route": route, "method": method, "status": str(status)}
            children = (self.requests.labels(**labels), self.latency.labels(**labels))
            self._children[key] = children
        children[0].inc()
        children[1].observe(seconds)

    def models_loaded(self, models: Iterable[Loaded], default_ready: bool) -> None:
        """The served models after a reload: ``atgp_model_info`` lists exactly these."""
        self.model.clear()
        for loaded in models:
            self.model.labels(**loaded.ref).set(1)
        self.ready.set(1 if default_ready else 0)

    def workers_seen(self, states: Iterable[WorkerState]) -> None:
        """Every worker's versions, as just read: until they agree, they differ here."""
        self.worker_model.clear()
        self.worker_generation.clear()
        for state in states:
            for name, version in state.models.items():
                self.worker_model.labels(pid=str(state.pid), name=name, version=version).set(1)
            self.worker_generation.labels(pid=str(state.pid)).set(state.generation)

    def render(self) -> bytes:
        return generate_latest(self.registry)
