"""Live messages between server processes on one Postgres, through LISTEN/NOTIFY.

Each process that serves on Postgres runs one :class:`PgRelay`: the hub hands it every message
it sends (commands, orders, new map versions, leases, places, gateways, agents) and the store
the ids of the agents whose states it flushed; a sender thread NOTIFYs them on one channel over
its own connection, and a listener thread LISTENs on another and hands what the other
processes sent to this process's hub (``deliver_event`` / ``deliver_agent`` /
``deliver_states``). So an operator's feed on process B shows an update posted to process A as
soon as A has flushed it, and a command given through B reaches the agent's session on A at
once.

NOTIFY is part of the database, not a queue: a message sent while a listener is reconnecting
is lost to it. What must not be missed lives in the database anyway (sessions poll it); after
a reconnect every operator feed here starts again from a fresh snapshot. A payload over
Postgres' 8000-byte limit is not sent: operator feeds elsewhere resync instead, and sessions
find the change by polling.

Payload: ``{"o": origin, "k": "event" | "agent" | "states" | "resync", "a": agent id, "m":
message}``; a process ignores its own (it delivered them already).
"""

from __future__ import annotations

import json
import logging
import queue
import secrets
import threading
from typing import Any

import psycopg
from sqlalchemy.engine import make_url

from pike_server.hub import Hub

log = logging.getLogger(__name__)

CHANNEL = "pike_live"
#: Postgres refuses a NOTIFY payload of 8000 bytes or more
MAX_PAYLOAD = 7999
#: agent ids per "states" message (each well under MAX_PAYLOAD)
IDS_PER_MESSAGE = 800
RECONNECT_S = (0.1, 0.5, 1.0, 2.0, 5.0)


def conninfo(sqlalchemy_url: str) -> str:
    """The libpq URL of an SQLAlchemy Postgres URL."""
    url = make_url(sqlalchemy_url).set(drivername="postgresql")
    return url.render_as_string(hide_password=False)


class PgRelay:
    """Carries the hub's messages to the other server processes on one Postgres."""

    def __init__(self, url: str, hub: Hub) -> None:
        self._conninfo = conninfo(url)
        self._hub = hub
        self.origin = secrets.token_hex(8)
        self._out: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        #: set once the listener listens (tests wait on it before posting)
        self.listening = threading.Event()
        self.sent = 0
        self.received = 0

    # --- the hub's side ----------------------------------------------------------------------
    def publish(self, kind: str, agent_id: int | None, msg: dict[str, Any]) -> None:
        """Queue ``msg`` for the other processes (never blocks the caller)."""
        if self._stop.is_set():
            return
        if kind == "states":
            ids = list(msg["ids"])
            for i in range(0, len(ids), IDS_PER_MESSAGE):
                self._out.put(self._payload("states", None, {"ids": ids[i:i + IDS_PER_MESSAGE]}))
            return
        payload = self._payload(kind, agent_id, msg)
        if len(payload.encode()) > MAX_PAYLOAD:
            if kind != "event":
                log.debug("a %s message too large to relay; sessions find it by polling", kind)
                return
            payload = self._payload("resync", None, {})
        self._out.put(payload)

    def _payload(self, kind: str, agent_id: int | None, msg: dict[str, Any]) -> str:
        return json.dumps({"o": self.origin, "k": kind, "a": agent_id, "m": msg},
                          separators=(",", ":"), default=str)

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> PgRelay:
        for target, name in ((self._send_loop, "pike-relay-send"),
                             (self._listen_loop, "pike-relay-listen")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        self._stop.set()
        self._out.put(None)
        for t in self._threads:
            t.join(5)

    # --- threads -----------------------------------------------------------------------------
    def _send_loop(self) -> None:
        attempt = 0
        conn: psycopg.Connection[Any] | None = None
        pending: list[str] = []
        while not self._stop.is_set():
            if not pending:
                item = self._out.get()
                if item is None:
                    break
                pending.append(item)
            while True:  # everything queued meanwhile goes in the same transaction
                try:
                    more = self._out.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._stop.set()
                    break
                pending.append(more)
            try:
                if conn is None or conn.closed:
                    conn = psycopg.connect(self._conninfo, connect_timeout=5)
                with conn.transaction(), conn.cursor() as cur:
                    for p in pending:
                        cur.execute("SELECT pg_notify(%s, %s)", (CHANNEL, p))
                self.sent += len(pending)
                pending = []
                attempt = 0
            except psycopg.Error as exc:
                log.warning("relay: cannot notify (%s); retrying", type(exc).__name__)
                if conn is not None:
                    conn.close()
                conn = None
                self._stop.wait(RECONNECT_S[min(attempt, len(RECONNECT_S) - 1)])
                attempt += 1
        if conn is not None:
            conn.close()

    def _listen_loop(self) -> None:
        attempt = 0
        first = True
        while not self._stop.is_set():
            try:
                with psycopg.connect(self._conninfo, autocommit=True, connect_timeout=5) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    if not first:  # what was sent meanwhile is lost to this process
                        self._hub.resync_events()
                    first = False
                    attempt = 0
                    self.listening.set()
                    while not self._stop.is_set():
                        for note in conn.notifies(timeout=0.5):
                            self._handle(note.payload)
            except psycopg.Error as exc:
                self.listening.clear()
                log.warning("relay: listener lost (%s); reconnecting", type(exc).__name__)
                self._stop.wait(RECONNECT_S[min(attempt, len(RECONNECT_S) - 1)])
                attempt += 1

    def _handle(self, payload: str) -> None:
        try:
            note = json.loads(payload)
            if note.get("o") == self.origin:
                return
            self.received += 1
            kind, msg = note.get("k"), note.get("m")
            if kind == "event" and isinstance(msg, dict):
                self._hub.deliver_event(msg)
            elif kind == "agent" and isinstance(msg, dict) and isinstance(note.get("a"), int):
                self._hub.deliver_agent(note["a"], msg)
            elif kind == "states" and isinstance(msg, dict):
                ids = [i for i in msg.get("ids", ()) if isinstance(i, int)]
                self._hub.deliver_states(ids)
            elif kind == "resync":
                self._hub.resync_events()
        except Exception:  # one bad message never stops the listener
            log.exception("relay: cannot handle a message")
