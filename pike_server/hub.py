"""Fan-out of live messages to websocket sessions, safe to publish from any thread.

Every message goes to this process's sessions at once and, when a ``relay`` is attached
(``pike_server.fanout`` on Postgres), to every other server process on the same database, whose
relay hands it back through ``deliver_event`` / ``deliver_agent``. Everything a session must
not miss (commanded state, new map versions) also lives in the database, and each session polls
it, so a message lost on the way (a relay reconnecting) still arrives within the poll interval.

Agents' state updates are not relayed one by one (a thousand a second): the state store says
which agents it flushed (``states_flushed``: a flush begins as soon as an update is pending, at
most one per ``state_flush_interval_s``), and a process that has operator feeds reads those
agents once per flush (``agent_loader``) and tells its feeds.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any, Protocol

QUEUE_SIZE = 1000


class Subscriber:
    """One websocket's inbox; ``overflowed`` is set when it fell too far behind."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(QUEUE_SIZE)
        self.overflowed = False

    def _put(self, msg: dict[str, Any]) -> None:
        try:
            self.queue.put_nowait(msg)
        except asyncio.QueueFull:
            self.overflowed = True

    def put(self, msg: dict[str, Any]) -> None:
        """Queue ``msg`` from any thread (dropped once the loop is gone)."""
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(self._put, msg)


class Relay(Protocol):
    """Carries messages to the other server processes."""

    def publish(self, kind: str, agent_id: int | None, msg: dict[str, Any]) -> None: ...


class Hub:
    """Agent sessions by agent id, and operator event feeds."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._agents: dict[int, set[Subscriber]] = {}
        self._operators: set[Subscriber] = set()
        #: to the other server processes (None: this process is alone, or on SQLite)
        self.relay: Relay | None = None
        #: who hears of every message to an agent, from any process (the state store)
        self.agent_observers: list[Callable[[int, dict[str, Any]], None]] = []
        #: agent ids -> their ``{"type": "agent", ...}`` events, read from the database
        self.agent_loader: Callable[[list[int]], list[dict[str, Any]]] | None = None

    def subscribe_agent(self, agent_id: int) -> Subscriber:
        sub = Subscriber(asyncio.get_running_loop())
        with self._lock:
            self._agents.setdefault(agent_id, set()).add(sub)
        return sub

    def unsubscribe_agent(self, agent_id: int, sub: Subscriber) -> None:
        with self._lock:
            subs = self._agents.get(agent_id)
            if subs is not None:
                subs.discard(sub)
                if not subs:
                    del self._agents[agent_id]

    def subscribe_events(self) -> Subscriber:
        sub = Subscriber(asyncio.get_running_loop())
        with self._lock:
            self._operators.add(sub)
        return sub

    def unsubscribe_events(self, sub: Subscriber) -> None:
        with self._lock:
            self._operators.discard(sub)

    def has_event_feeds(self) -> bool:
        """Whether any operator feed listens (lets hot paths skip building an event)."""
        return bool(self._operators)

    def connected_agents(self) -> set[int]:
        with self._lock:
            return set(self._agents)

    def to_agent(self, agent_id: int, msg: dict[str, Any]) -> None:
        """Send ``msg`` to every session of one agent, in this process and the others."""
        self.deliver_agent(agent_id, msg)
        if self.relay is not None:
            self.relay.publish("agent", agent_id, msg)

    def event(self, msg: dict[str, Any], *, relay: bool = True) -> None:
        """Send ``msg`` to every operator event feed, in this process and (``relay``) the
        others."""
        self.deliver_event(msg)
        if relay and self.relay is not None:
            self.relay.publish("event", None, msg)

    def states_flushed(self, agent_ids: list[int]) -> None:
        """The state store wrote these agents' states: tell the other processes."""
        if self.relay is not None and agent_ids:
            self.relay.publish("states", None, {"ids": agent_ids})

    # --- delivery in this process (also what the relay calls) ----------------------------------
    def deliver_agent(self, agent_id: int, msg: dict[str, Any]) -> None:
        """``msg`` to this process's sessions of one agent."""
        for observe in self.agent_observers:
            observe(agent_id, msg)
        with self._lock:
            subs = list(self._agents.get(agent_id, ()))
        for sub in subs:
            sub.put(msg)

    def deliver_event(self, msg: dict[str, Any]) -> None:
        """``msg`` to this process's operator feeds."""
        with self._lock:
            subs = list(self._operators)
        for sub in subs:
            sub.put(msg)

    def deliver_states(self, agent_ids: list[int]) -> None:
        """Another process flushed these agents' states: tell this process's feeds."""
        if not self.has_event_feeds() or self.agent_loader is None:
            return
        for msg in self.agent_loader(agent_ids):
            self.deliver_event(msg)

    def resync_events(self) -> None:
        """Messages may have been missed (a relay reconnected, one was too large): every
        operator feed starts again from a fresh snapshot."""
        with self._lock:
            subs = list(self._operators)
        for sub in subs:
            sub.overflowed = True
            sub.put({"type": "resync"})
