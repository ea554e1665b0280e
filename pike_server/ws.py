"""The live feeds: each agent's session, and the operator's event stream.

Both feeds authenticate without a secret in the URL: by ``Authorization: Bearer <key>`` on
the handshake (a wrong one is refused before the socket opens), or, for a browser (which cannot
set headers), by the first message ``{"type": "auth", "token": "<key>"}`` within
``AUTH_TIMEOUT_S``. A refused first message closes the socket with 4401 (no or wrong key) or
4403 (a key that may not use this feed). A ``?token=`` in the URL is refused (4401) even when
right, so nobody comes to rely on it (it would land in access logs).

Agent session ``WS /api/v1/agents/{id}/session`` (the agent's own token). Server → agent::

    {"type": "command", "command": "pause"|"resume"|"halt", "state": ..., "version": N}
    {"type": "map_updated", "place_id": P, "version": V}
    {"type": "order", "mode": "explore"|"navigate"|"refine", "goal": place id|null,
     "goal_name": ..., "version": N}      (the latest order; again on every reconnect)
    {"type": "ack", "seq": S}                 (for a state message that carried "seq")
    {"type": "error", "code": ..., "detail": ...}
    {"type": "revoked", "detail": ...}        (then the server closes the socket with 4401)

A session whose token the server stops taking (the operator revoked it, through this server
or another; it expired) gets ``revoked`` and is closed by the server with 4401, within the
poll interval at the latest: an agent with a revoked token has no open line to the server.

The current commanded state is sent first on every (re)connect. Agent → server:
``{"type": "state", "mode", "place_id", "x", "y", "theta", ..., "seq"?}`` and ``{"type": "ping"}``.
Commands and map versions also live in the database, and the session polls it every
``poll_interval_s``, so changes made through another server process reach the agent too (one
query for all of a process's sessions: ``SessionPolls``).

Operator events ``WS /api/v1/events`` (operator key): a ``snapshot`` first, then every change
made through this server process at once; a fresh ``snapshot`` when the reader falls behind and
after ``events_resync_s`` without events (which brings in changes made through other
processes).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from pike_server import domain
from pike_server.hub import Subscriber
from pike_server.schemas import MAX_ID, AgentStateIn
from pike_server.services import Caller, Pike, SessionPoll
from shared.errors import InvalidInput, NotAuthorized, NotFound, PikeError

log = logging.getLogger(__name__)

ws_router = APIRouter()

CLOSE_NOT_AUTHORIZED = 4401
CLOSE_FORBIDDEN = 4403
MAX_MESSAGE_CHARS = 64 * 1024


#: How long a socket without an ``Authorization`` header may take to send its auth message.
AUTH_TIMEOUT_S = 10.0
MAX_TOKEN_CHARS = 512


def _header_token(websocket: WebSocket) -> str | None:
    header = websocket.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    return None


async def _first_message_token(websocket: WebSocket) -> str | None:
    """The token of the opened socket's first message, or None after closing it (4401)."""
    try:
        raw = await asyncio.wait_for(websocket.receive_text(), AUTH_TIMEOUT_S)
    except TimeoutError:
        await websocket.close(code=CLOSE_NOT_AUTHORIZED, reason="no auth message in time")
        return None
    try:
        msg = json.loads(raw) if len(raw) <= MAX_TOKEN_CHARS + 100 else None
    except ValueError:
        msg = None
    token = msg.get("token") if isinstance(msg, dict) and msg.get("type") == "auth" else None
    if not isinstance(token, str) or not 0 < len(token) <= MAX_TOKEN_CHARS:
        await websocket.close(code=CLOSE_NOT_AUTHORIZED,
                              reason='first message must be {"type": "auth", "token": ...}')
        return None
    return token


async def _authenticate(websocket: WebSocket, pike: Pike, allowed: Callable[[Caller], bool]
                        ) -> Caller | None:
    """The caller, with the socket accepted; or None after closing it (4401 no or wrong key,
    4403 a key not ``allowed`` here). See the module docstring for the two ways in."""
    if "token" in websocket.query_params:
        await websocket.close(code=CLOSE_NOT_AUTHORIZED, reason="no secret in the URL")
        return None
    token = _header_token(websocket)
    by_header = token is not None
    if not by_header:
        await websocket.accept()
        try:
            token = await _first_message_token(websocket)
        except WebSocketDisconnect:
            return None
        if token is None:
            return None
    assert token is not None
    try:
        fast = pike.authenticate_fast(token)
        caller = fast if fast is not None else await run_in_threadpool(pike.authenticate, token)
    except NotAuthorized:
        await websocket.close(code=CLOSE_NOT_AUTHORIZED, reason="not_authorized")
        return None
    if not allowed(caller):
        await websocket.close(code=CLOSE_FORBIDDEN, reason="forbidden")
        return None
    if by_header:
        await websocket.accept()
    return caller


class SessionPolls:
    """The agent sessions' periodic database polls, one batch for all of this process's
    sessions (``Pike.session_polls``): a session asks every ``poll_interval_s`` and is answered
    from a batch at most that old. Polled one by one, 100 sessions made 200 queries a second
    on the thread pool, and on Postgres the sessions' state messages queued behind them. A
    session's first poll, on (re)connect, is its own (``Pike.session_poll``): fresh."""

    def __init__(self, pike: Pike) -> None:
        self.pike = pike
        self.at = -math.inf
        self.polls: dict[int, SessionPoll] = {}
        self._lock: asyncio.Lock | None = None

    async def poll(self, agent_id: int) -> SessionPoll:
        if self._lock is None:
            self._lock = asyncio.Lock()
        async with self._lock:
            now = time.monotonic()
            if agent_id not in self.polls or now - self.at >= self.pike.settings.poll_interval_s:
                ids = sorted(self.pike.hub.connected_agents() | {agent_id})
                self.polls = await run_in_threadpool(self.pike.session_polls, ids)
                self.at = now
        poll = self.polls.get(agent_id)
        if poll is None:
            raise NotFound(f"no agent {agent_id}")
        return poll


class _Sender:
    """Serialises sends from the reader and writer tasks of one socket."""

    def __init__(self, websocket: WebSocket) -> None:
        self.websocket = websocket
        self.lock = asyncio.Lock()

    async def __call__(self, msg: dict[str, Any]) -> None:
        async with self.lock:
            await self.websocket.send_text(json.dumps(msg))


def _command_msg(state: str, version: int) -> dict[str, Any]:
    return {"type": "command", "command": domain.STATE_COMMAND[state], "state": state,
            "version": version}


async def _agent_reader(websocket: WebSocket, pike: Pike, agent_id: int, send: _Sender) -> None:
    while True:
        raw = await websocket.receive_text()
        try:
            if len(raw) > MAX_MESSAGE_CHARS:
                raise InvalidInput(f"message over {MAX_MESSAGE_CHARS} characters")
            try:
                msg = json.loads(raw)
            except ValueError:
                raise InvalidInput("message is not JSON") from None
            if not isinstance(msg, dict):
                raise InvalidInput("message must be a JSON object")
            kind = msg.pop("type", None)
            seq = msg.pop("seq", None)
            why = pike.refused.get(agent_id)
            if why is not None:
                # revoked (or expired) while this message was on its way: not taken, and
                # the session ends (the writer closes it too, at the latest at its next poll)
                await _refuse(send, why)
                return
            if seq is not None and not (isinstance(seq, int) and 0 <= seq <= 2**53):
                raise InvalidInput("seq must be a non-negative integer")
            if kind == "state":
                try:
                    body = AgentStateIn.model_validate(msg)
                except ValidationError as exc:
                    reason = "; ".join(
                        f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
                    )
                    raise InvalidInput(reason) from None
                if pike.put_state_fast(agent_id, body) is None:
                    await run_in_threadpool(pike.report_state, agent_id, body)
                if seq is not None:
                    await send({"type": "ack", "seq": seq})
            elif kind == "ping":
                await run_in_threadpool(pike.heard_from, agent_id)
                await send({"type": "pong", "seq": seq})
            else:
                raise InvalidInput(f"unknown message type {kind!r}")
        except PikeError as exc:
            await send({"type": "error", **exc.to_payload()})


async def _refuse(send: _Sender, why: str) -> None:
    """Tell the agent its token is refused, and close its session (4401)."""
    with contextlib.suppress(Exception):
        await send({"type": "revoked", "detail": why})
    await send.websocket.close(code=CLOSE_NOT_AUTHORIZED, reason=why[:120])


async def _agent_writer(pike: Pike, polls: SessionPolls, agent_id: int, sub: Subscriber,
                        send: _Sender) -> None:
    poll = await run_in_threadpool(pike.session_poll, agent_id)
    if poll.refused is not None:
        await _refuse(send, poll.refused)
        return
    sent_version = poll.command_version
    await send(_command_msg(poll.commanded, poll.command_version))
    # the latest order, on every (re)connect: the agent takes it up unless it already has
    current = await run_in_threadpool(pike.current_order, agent_id)
    sent_order = 0 if current is None else int(current["version"])
    if current is not None:
        await send(current)
    announced: dict[int, int] = {}
    pending: list[dict[str, Any]] = [
        {"type": "map_updated", "place_id": p, "version": v} for p, v in poll.newer_maps
    ]
    interval = pike.settings.poll_interval_s
    while True:
        for msg in pending:
            if msg["type"] == "revoked":
                await _refuse(send, str(msg.get("detail") or "revoked"))
                return
            if msg["type"] == "command":
                if msg["version"] > sent_version:
                    sent_version = msg["version"]
                    await send(_command_msg(msg["state"], msg["version"]))
            elif msg["type"] == "map_updated":
                if msg["version"] > announced.get(msg["place_id"], 0):
                    announced[msg["place_id"]] = msg["version"]
                    await send(msg)
            elif msg["type"] == "order":
                if "mode" not in msg:  # a poll saw a newer order (from another process)
                    fresh = await run_in_threadpool(pike.current_order, agent_id)
                    msg = msg if fresh is None else fresh
                if "mode" in msg and msg["version"] > sent_order:
                    sent_order = msg["version"]
                    await send(msg)
        try:
            pending = [await asyncio.wait_for(sub.queue.get(), timeout=interval)]
        except TimeoutError:
            poll = await polls.poll(agent_id)
            if poll.refused is not None:
                pending = [{"type": "revoked", "detail": poll.refused}]
                continue
            pending = [{"type": "command", "state": poll.commanded,
                        "version": poll.command_version}]
            pending += [{"type": "map_updated", "place_id": p, "version": v}
                        for p, v in poll.newer_maps]
            if poll.order_version > sent_order:
                pending.append({"type": "order", "version": poll.order_version})


async def _run_until_first_ends(*coros: Any) -> None:
    tasks = [asyncio.create_task(c) for c in coros]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            exc = t.exception()
            if exc is not None and not isinstance(exc, WebSocketDisconnect):
                raise exc
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, Exception):
                await t


@ws_router.websocket("/api/v1/agents/{agent_id}/session")
async def agent_session(websocket: WebSocket, agent_id: int) -> None:
    """An agent's live session: commands and map news out, state in."""
    pike: Pike = websocket.app.state.pike
    caller = await _authenticate(
        websocket, pike,
        lambda c: c.role == "agent" and c.agent_id == agent_id and 1 <= agent_id <= MAX_ID)
    if caller is None:
        return
    sub = pike.hub.subscribe_agent(agent_id)
    pike.metrics.sessions.labels("agent").inc()
    send = _Sender(websocket)
    log.info("agent %s connected", caller.name)
    try:
        await _run_until_first_ends(
            _agent_reader(websocket, pike, agent_id, send),
            _agent_writer(pike, websocket.app.state.session_polls, agent_id, sub, send),
        )
    except Exception:
        log.exception("agent session %s failed", agent_id)
    finally:
        pike.hub.unsubscribe_agent(agent_id, sub)
        pike.metrics.sessions.labels("agent").dec()
        log.info("agent %s disconnected", caller.name)
        with contextlib.suppress(Exception):
            await websocket.close()


async def _events_writer(pike: Pike, sub: Subscriber, send: _Sender) -> None:
    await send(await run_in_threadpool(pike.snapshot))
    while True:
        try:
            msg = await asyncio.wait_for(sub.queue.get(), pike.settings.events_resync_s)
        except TimeoutError:
            # Changes made through another server process reach this feed as a fresh snapshot.
            await send(await run_in_threadpool(pike.snapshot))
            continue
        if sub.overflowed:
            sub.overflowed = False
            while not sub.queue.empty():
                sub.queue.get_nowait()
            await send(await run_in_threadpool(pike.snapshot))
            continue
        await send(msg)


async def _drain(websocket: WebSocket) -> None:
    while True:
        await websocket.receive_text()


@ws_router.websocket("/api/v1/events")
async def events(websocket: WebSocket) -> None:
    """The operator's live feed: a snapshot, then every change."""
    pike: Pike = websocket.app.state.pike
    if await _authenticate(websocket, pike, lambda c: c.is_operator) is None:
        return
    sub = pike.hub.subscribe_events()  # before the snapshot, so no change falls in between
    pike.metrics.sessions.labels("operator").inc()
    try:
        await _run_until_first_ends(_events_writer(pike, sub, _Sender(websocket)),
                                    _drain(websocket))
    except Exception:
        log.exception("event feed failed")
    finally:
        pike.hub.unsubscribe_events(sub)
        pike.metrics.sessions.labels("operator").dec()
        with contextlib.suppress(Exception):
            await websocket.close()
