"""Prometheus metrics, one registry per app (so several apps can live in one test process).

Besides the request counters, the garbage collector's pauses: how long each collection held
the interpreter, by generation (``pike_gc_pause_seconds``). A full (generation 2) collection
walks every tracked object, and its pause is a stall of every request the process serves."""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: the pause histogram's bucket bounds (seconds): from a young collection's tens of
#: microseconds to a full one over a large heap
GC_BUCKETS_S = (0.0001, 0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)


class GcPauses:
    """How long each collection took, by generation, from ``gc.callbacks``; one per process
    (the collector is the process's, whatever app serves), installed by ``install()``."""

    _installed: GcPauses | None = None
    _lock = threading.Lock()

    def __init__(self) -> None:
        self.counts = [[0] * (len(GC_BUCKETS_S) + 1) for _ in range(3)]
        self.sums = [0.0, 0.0, 0.0]
        self.longest = [0.0, 0.0, 0.0]
        self._started: float | None = None

    @classmethod
    def install(cls) -> GcPauses:
        with cls._lock:
            if cls._installed is None:
                cls._installed = cls()
                gc.callbacks.append(cls._installed._callback)
            return cls._installed

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        # called with the interpreter held by the collection, so nothing else runs between
        # its start and stop: no lock needed for one process's collections
        if phase == "start":
            self._started = time.perf_counter()
            return
        if self._started is None:
            return
        took = time.perf_counter() - self._started
        self._started = None
        gen = min(2, max(0, int(info.get("generation", 0))))
        k = next((i for i, b in enumerate(GC_BUCKETS_S) if took <= b), len(GC_BUCKETS_S))
        self.counts[gen][k] += 1
        self.sums[gen] += took
        self.longest[gen] = max(self.longest[gen], took)


class GcCollector(Collector):
    """``pike_gc_pause_seconds`` (histogram) and ``pike_gc_pause_longest_seconds``, by
    generation."""

    def __init__(self, pauses: GcPauses) -> None:
        self.pauses = pauses

    def collect(self) -> Iterator[Any]:
        p = self.pauses
        hist = HistogramMetricFamily("pike_gc_pause_seconds",
                                     "how long each garbage collection held the interpreter",
                                     labels=["generation"])
        longest = GaugeMetricFamily("pike_gc_pause_longest_seconds",
                                    "the longest garbage collection pause since start",
                                    labels=["generation"])
        for gen in range(3):
            running, buckets = 0, []
            for bound, n in zip((*GC_BUCKETS_S, float("inf")), p.counts[gen], strict=True):
                running += n
                buckets.append(("+Inf" if bound == float("inf") else repr(bound), running))
            hist.add_metric([str(gen)], buckets, p.sums[gen])
            longest.add_metric([str(gen)], p.longest[gen])
        yield hist
        yield longest


class Metrics:
    """The server's counters and histograms."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "pike_http_requests_total", "HTTP requests", ["method", "route", "status"], registry=r
        )
        self.latency = Histogram(
            "pike_http_request_seconds", "HTTP request latency", ["method", "route"], registry=r
        )
        self.sessions = Gauge("pike_ws_sessions", "open websocket sessions", ["kind"], registry=r)
        self.state_updates = Counter("pike_state_updates_total", "agent state updates",
                                     registry=r)
        self.commands = Counter("pike_commands_total", "commands that changed an agent",
                                ["command"], registry=r)
        self.leases_granted = Counter("pike_leases_granted_total", "leases granted", ["kind"],
                                      registry=r)
        self.lease_conflicts = Counter("pike_lease_conflicts_total", "lease claims refused",
                                       ["kind"], registry=r)
        self.stale_writes = Counter("pike_stale_fencing_total", "map writes refused as stale",
                                    registry=r)
        self.map_versions = Counter("pike_map_versions_total", "map versions stored", registry=r)
        # the process's memory and CPU (process_resident_memory_bytes, ...; Linux /proc)
        ProcessCollector(registry=r)
        r.register(GcCollector(GcPauses.install()))

    def gauge(self, name: str, doc: str, read: Callable[[], float]) -> None:
        """A gauge whose value ``read`` gives at each scrape (keep it cheap and thread-safe)."""
        Gauge(name, doc, registry=self.registry).set_function(read)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts requests by route template (not raw path, which would explode label cardinality)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def _send(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, _send)
        finally:
            route: Any = scope.get("route")
            name = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(method, name, str(status["code"])).inc()
            self.metrics.latency.labels(method, name).observe(time.perf_counter() - start)
