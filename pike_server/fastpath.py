"""The state report's shortcut: ``PUT /api/v1/agents/{id}/state`` answered beside the router.

At 10 Hz per agent the state route is most of what the server hears, and the state store
(``pike_server.live``) already takes a report without the database. What was left was the
framework: routing through every route, solving the dependency tree, building request and
response objects (profiled under load: about two thirds of the route's CPU). This ASGI
middleware answers the common case itself, with the same calls the route makes
(``authenticate_fast``, ``put_state_fast``) and the same answer (the agent as shown, JSON):
an agent's own token known to this process, a JSON body the schema takes, a place this
process knows, the store taking updates.

Anything else (no or unknown token, someone else's agent, a query string, a body the schema
refuses, an agent or place this process has not met, the store refusing) goes on to the app
with the body replayed, which answers it as before (401/403/422/429/503, or the database
path). So the shortcut changes no answer, only what an ordinary report costs.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from pydantic import ValidationError
from starlette.types import ASGIApp, Receive, Scope, Send

from pike_server.errors import replay
from pike_server.schemas import MAX_ID, AgentStateIn
from pike_server.services import Pike
from shared.errors import PikeError

_PATH = re.compile(r"/api/v1/agents/([1-9][0-9]{0,18})/state")


class StateShortcut:
    """ASGI middleware; see the module docstring. ``route``: the state route (for the
    metrics' route label)."""

    def __init__(self, app: ASGIApp, pike: Pike, route: object | None = None) -> None:
        self.app = app
        self.pike = pike
        self.route = route
        #: reports answered here, and handed on to the app
        self.taken = 0
        self.passed = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "PUT" or scope.get("query_string"):
            await self.app(scope, receive, send)
            return
        m = _PATH.fullmatch(scope["path"])
        if m is None:
            await self.app(scope, receive, send)
            return
        body = await _read(receive)
        if body is None:
            return  # the client went away
        answer = self._answer(int(m.group(1)), scope, body)
        if answer is None:
            self.passed += 1
            await self.app(scope, replay(body, receive), send)
            return
        self.taken += 1
        if self.route is not None:
            scope["route"] = self.route
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-length", str(len(answer)).encode()),
                                (b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": answer})

    def _answer(self, agent_id: int, scope: Scope, body: bytes) -> bytes | None:
        """The answer's body, or None: the app decides."""
        if agent_id > MAX_ID:
            return None
        auth = content_type = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                auth = value
            elif name == b"content-type":
                content_type = value
        if auth is None or not auth[:7].lower() == b"bearer " or content_type is None \
                or content_type.split(b";")[0].strip().lower() != b"application/json":
            return None
        pike = self.pike
        try:
            client = scope.get("client")
            address = client[0] if client else "unknown"
            per = pike.settings.rate_auth_failures_per_min
            if pike.limits.wait_s("failed authentications", address, per) > 0:
                return None
            caller = pike.authenticate_fast(auth[7:].decode("latin-1").strip())
            if caller is None or caller.role != "agent" or caller.agent_id != agent_id:
                return None
            state = AgentStateIn.model_validate_json(body)
            public = pike.put_state_fast(agent_id, state)
        except (PikeError, ValidationError, ValueError):
            return None  # the app gives the answer (and counts a failed authentication)
        return None if public is None else public.model_dump_json().encode()


async def _read(receive: Receive) -> bytes | None:
    """The whole body (bounded by the body limit outside), or None on a disconnect."""
    chunks: list[bytes] = []
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return None
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks)


def state_route(routes: Sequence[object]) -> object | None:
    """The app's state route (what the metrics label a report with)."""
    for r in routes:
        if getattr(r, "path", None) == "/api/v1/agents/{agent_id}/state" \
                and "PUT" in (getattr(r, "methods", None) or ()):
            return r
    return None
