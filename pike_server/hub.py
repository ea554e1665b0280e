"""In-process fan-out of live messages to websocket sessions, safe to publish from any thread.

This is only the fast path inside one server process. Everything a session must not miss
(commanded state, new map versions) also lives in the database, and each session polls it, so
a change made through another server process reaches the agent within the poll interval.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from typing import Any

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


class Hub:
    """Agent sessions by agent id, and operator event feeds."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._agents: dict[int, set[Subscriber]] = {}
        self._operators: set[Subscriber] = set()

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
        """Send ``msg`` to every session of one agent in this process."""
        with self._lock:
            subs = list(self._agents.get(agent_id, ()))
        for sub in subs:
            sub.put(msg)

    def event(self, msg: dict[str, Any]) -> None:
        """Send ``msg`` to every operator event feed in this process."""
        with self._lock:
            subs = list(self._operators)
        for sub in subs:
            sub.put(msg)
