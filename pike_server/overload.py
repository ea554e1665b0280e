"""Load shedding: past ``max_in_flight`` HTTP requests at once, answer 503 at once.

A server past its capacity that takes every request queues them without bound: latency grows
until every client times out and retries, and nobody is served. Answering the excess at once
with ``503 {"code": "unavailable"}`` and ``Retry-After`` keeps the requests it does take fast
and tells the rest when to come back (the agent's client reads it as ServerUnavailable, as it
reads a server that does not answer, and sends again later). Websockets are not
counted: a session handles its messages one at a time, so it cannot pile work up.
"""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Receive, Scope, Send

#: seconds a refused client is asked to wait
RETRY_AFTER_S = 1


class InFlightLimit:
    """ASGI middleware: at most ``limit`` HTTP requests in flight, 503 for the rest."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit
        self.in_flight = 0
        #: requests refused since the start (shown in /metrics by the caller)
        self.refused = 0
        self._body = json.dumps({
            "code": "unavailable",
            "detail": f"the server is at capacity ({limit} requests in flight); try again "
                      f"in {RETRY_AFTER_S} s",
        }).encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.limit:
            # one event loop: the check and the increment cannot interleave
            self.refused += 1
            await send({"type": "http.response.start", "status": 503,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"retry-after", str(RETRY_AFTER_S).encode()),
                                    (b"content-length", str(len(self._body)).encode())]})
            await send({"type": "http.response.body", "body": self._body})
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1
