"""Prometheus metrics, one registry per app (so several apps can live in one test process)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
)
from starlette.types import ASGIApp, Message, Receive, Scope, Send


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
