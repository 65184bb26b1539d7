"""Prometheus metrics of the service, and the plain counters the info reply carries.

Every event is counted once, in Prometheus; :meth:`ServiceMetrics.counters` (the info
reply's ``counters``) is read from the same registry: ``frames_rejected_invalid_field`` is
``gendp_frames_rejected_total{reason="invalid_field"}``, ``chunks_published`` the sum over
its labels, and an event counted with :meth:`ServiceMetrics.count` (``gendp_events_total``)
appears under its own name.
"""

from __future__ import annotations

from collections import Counter as _Tally

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    start_http_server,
)

_STAGE_BUCKETS = (
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1,
    0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0,
)  # fmt: skip


class ServiceMetrics:
    """One registry per server (tests run several in one process)."""

    def __init__(self, server_id: str) -> None:
        self.registry = CollectorRegistry()
        labels = {"server_id": server_id}
        self.stage_seconds = Histogram(
            "gendp_stage_seconds",
            "Time per stage of serving an observation (decode, queue, fields, policy, "
            "publish, total = receipt to chunk published)",
            ["stage"],
            buckets=_STAGE_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "gendp_batch_size",
            "Robots served by one batched forward",
            buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32),
            registry=self.registry,
        )
        self.frames_received = Counter(
            "gendp_frames_received", "Observation messages received", registry=self.registry
        )
        self.frames_dropped = Counter(
            "gendp_frames_dropped",
            "Accepted-format observations not served (stale, superseded by a newer frame)",
            ["reason"],
            registry=self.registry,
        )
        self.frames_rejected = Counter(
            "gendp_frames_rejected",
            "Messages rejected with an Error, by error code",
            ["reason"],
            registry=self.registry,
        )
        self.chunks_published = Counter(
            "gendp_chunks_published", "Action chunks sent", ["mode"], registry=self.registry
        )
        self.inference_failures = Counter(
            "gendp_inference_failures", "Steps that failed inside the model", registry=self.registry
        )
        self.sessions = Gauge("gendp_sessions", "Robots with a session", registry=self.registry)
        self.episodes = Counter("gendp_episodes", "Episodes started", registry=self.registry)
        self.ready = Gauge(
            "gendp_ready", "1 when the server is ready", list(labels), registry=self.registry
        )
        self.ready.labels(**labels).set(0)
        self.history_bytes = Gauge(
            "gendp_history_bytes",
            "Bytes held in a robot's observation history (images until featurized, features)",
            ["robot_id"],
            registry=self.registry,
        )
        self.inject_delay = Gauge(
            "gendp_inject_delay_seconds",
            "Experiments: delay added before each chunk is sent (settings.inject_delay_ms; "
            "0 when off)",
            registry=self.registry,
        )
        self.policy_backend = Gauge(
            "gendp_policy_backend",
            "1 for the runtime serving the policy (backend torch|onnx), the backend asked for "
            "(requested auto|torch|onnx) and why (reason: requested, matched, device, "
            "no_onnxruntime, export_failed, onnx_failed, mismatch)",
            ["backend", "requested", "reason"],
            registry=self.registry,
        )
        self.events = Counter(
            "gendp_events", "Other service events, by name", ["event"], registry=self.registry
        )
        ProcessCollector(registry=self.registry)  # process_resident_memory_bytes, cpu, fds
        self._labels = labels
        self.http_port: int | None = None
        self._http = None

    def count(self, name: str, n: int = 1) -> None:
        """Count an event that has no metric of its own (``gendp_events_total{event=name}``)."""
        self.events.labels(name).inc(n)

    def counters(self) -> dict[str, int]:
        """Every counter of the registry by plain name (see the module docstring)."""
        out: _Tally[str] = _Tally()
        for metric in self.registry.collect():
            if metric.type != "counter":
                continue
            base = metric.name.removeprefix("gendp_")
            for sample in metric.samples:
                if not sample.name.endswith("_total"):
                    continue
                values = [v for k, v in sample.labels.items() if k != "server_id"]
                if base == "events":
                    out[values[0]] += int(sample.value)
                    continue
                out[base] += int(sample.value)
                if values:
                    out["_".join([base, *values])] += int(sample.value)
        return dict(out)

    def set_policy_backend(self, backend: str, requested: str, reason: str) -> None:
        self.policy_backend.clear()
        self.policy_backend.labels(backend, requested, reason).set(1)

    def set_ready(self, ready: bool) -> None:
        self.ready.labels(**self._labels).set(1 if ready else 0)

    def serve_http(self, port: int, addr: str) -> int:
        """Start the ``/metrics`` HTTP endpoint; returns the bound port."""
        server, _thread = start_http_server(port, addr=addr, registry=self.registry)
        self._http = server
        self.http_port = server.server_address[1]
        return self.http_port

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
