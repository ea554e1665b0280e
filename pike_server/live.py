"""Agents' latest states in memory, written to the database in batches.

The state-update hot path (``PUT /agents/{id}/state`` and state messages on the agent's
session, 10 Hz per agent) must not cost one database transaction each. :class:`StateStore`
keeps each agent's newest state in memory, where this process's reads find it at once
(``overlay``), and a background thread writes every changed agent's newest state in one
transaction.

When a flush runs: as soon as something is pending, but no sooner than
``state_flush_interval_s`` (``PIKE_STATE_FLUSH_INTERVAL_S``) after the previous flush began.
An update that finds the store quiet is written, and the other processes told of it, at once
(not at the next tick of a clock: waiting for one was most of the time an update took to reach
an operator's feed on another process); under load, what arrives while a flush runs or within
the interval after one began goes together in the next flush, so a thousand updates a second
still cost at most one flush per interval.

What an acknowledgement means: the update was accepted into memory. A clean stop (the app's
shutdown) flushes what is pending. A crash (kill -9, power loss) loses at most the updates
accepted since the last successful flush: at most one flush interval and one flush's time of
each agent's newest state (older states of that interval were superseded anyway). Other
server processes on the same database read an update once the flush that writes it
committed, and hear of it then through the fan-out (``on_flushed``).

While a flush fails (the database is away), new updates are refused (503 with Retry-After)
instead of being acknowledged into memory that might never reach the database; memory holds one
entry per agent, so nothing queues without bound.

Clocks: ``local`` is this process's cheap clock (the moment of hearing); ``shared`` is the
clock liveness is judged by (on Postgres the database's, a round trip to read). The store reads
``shared`` once per flush and writes each ``last_seen`` as that moment minus the entry's age.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

from sqlalchemy import Engine, Table, bindparam, select, update

from pike_server.models import Agent
from shared.errors import ServerUnavailable

log = logging.getLogger(__name__)

Clock = Callable[[], float]

#: the agent fields a state update writes (battery and status only when given).
STATE_FIELDS = ("mode", "place_id", "x", "y", "theta", "battery", "status")
#: the fields of an agent's row a state answer shows besides its state.
ROW_FIELDS = ("name", "commanded", "command_version", "order_version")
#: seconds with nothing to write after which the flusher thread ends (the next accept starts
#: a new one)
IDLE_S = 5.0
#: seconds between tries of a flush the database refused (updates are refused meanwhile)
RETRY_S = 0.5


@dataclass
class Entry:
    """One agent's newest accepted state."""

    values: dict[str, Any]
    #: when it was heard, on the local clock
    heard: float
    #: when it was heard, on the shared clock (an estimate until flushed, then as written)
    last_seen: float
    #: every state field as this process last knew it, this update's over the rest
    shown: dict[str, Any] = field(default_factory=dict)
    #: whether the database holds it
    flushed: bool = False


@dataclass
class _Calibration:
    """shared clock − local clock, as last measured."""

    offset: float = 0.0
    known: bool = False


@dataclass
class FlushStats:
    """What the flusher did, for /metrics and tests."""

    flushes: int = 0
    rows: int = 0
    failures: int = 0
    last_error: str | None = field(default=None)


class StateStore:
    """The newest state of every agent heard by this process; see the module docstring."""

    def __init__(self, engine: Engine, shared: Clock, local: Clock, interval_s: float,
                 on_flushed: Callable[[list[int]], None] | None = None,
                 on_revoked: Callable[[int], None] | None = None) -> None:
        self._engine = engine
        self._shared = shared
        self._local = local
        self.interval_s = interval_s
        self.on_flushed = on_flushed
        self.on_revoked = on_revoked
        self._lock = threading.Lock()
        #: serialises whole flushes (the thread's and an explicit ``flush()``)
        self._flush_lock = threading.Lock()
        self._latest: dict[int, Entry] = {}
        self._dirty: set[int] = set()
        #: agent id -> the row fields a state answer shows (name, commanded, versions)
        self._rows: dict[int, dict[str, Any]] = {}
        #: agent id -> every state field as last known (shown in a state answer)
        self._fields: dict[int, dict[str, Any]] = {}
        #: place ids known to exist (places are never deleted)
        self._places: set[int] = set()
        self._cal = _Calibration()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._failing: str | None = None
        self.stats = FlushStats()

    # --- what the hot path asks --------------------------------------------------------------
    def row(self, agent_id: int) -> dict[str, Any] | None:
        """The cached row fields of an agent (None: ask the database first)."""
        return self._rows.get(agent_id)

    def knows_place(self, place_id: int) -> bool:
        return place_id in self._places

    def calibrated(self) -> bool:
        return self._cal.known

    def accept(self, agent_id: int, values: dict[str, Any]) -> Entry:
        """Take an agent's new state (fields given replace, others stay); ServerUnavailable
        while the database refuses flushes."""
        if self._failing is not None:
            raise ServerUnavailable("state updates are paused: the database did not take the "
                                    "last ones; try again", retry_after_s=1)
        heard = self._local()
        with self._lock:
            old = self._latest.get(agent_id)
            merged = {**old.values, **values} if old is not None and not old.flushed else values
            shown = self._fields[agent_id] = {**self._fields.get(agent_id, {}), **values}
            entry = Entry(merged, heard, heard + self._cal.offset, shown)
            self._latest[agent_id] = entry
            self._dirty.add(agent_id)
        self._ensure_thread()
        self._wake.set()  # after the add: the flusher's next batch holds it
        return entry

    # --- what the database path tells it ------------------------------------------------------
    def remember(self, row: Any, shared_now: float, local_now: float) -> None:
        """A row just read or written (the database's word): cache its fields, note that its
        state is stored, and calibrate the clocks."""
        self._cal.offset = shared_now - local_now
        self._cal.known = True
        agent_id = int(row.id)
        self._rows[agent_id] = {k: getattr(row, k) for k in ROW_FIELDS}
        self._fields[agent_id] = {k: getattr(row, k) for k in STATE_FIELDS}
        if row.place_id is not None:
            self._places.add(int(row.place_id))
        with self._lock:
            # a pending entry is older than what was just written
            self._latest.pop(agent_id, None)
            self._dirty.discard(agent_id)

    def place_exists(self, place_id: int) -> None:
        self._places.add(place_id)

    def agent_message(self, agent_id: int, msg: dict[str, Any]) -> None:
        """A command or order for the agent (from this process or another): keep the cached
        row in step; a halt ends the agent's mode, as the database's halt did."""
        row = self._rows.get(agent_id)
        kind = msg.get("type")
        if row is None or not isinstance(msg.get("version"), int):
            return
        if kind == "command" and isinstance(msg.get("state"), str):
            if msg["version"] >= row["command_version"]:
                self._rows[agent_id] = {**row, "commanded": msg["state"],
                                        "command_version": msg["version"]}
            if msg["state"] == "halted":
                with self._lock:
                    e = self._latest.get(agent_id)
                    if e is not None:
                        e.values = {k: v for k, v in e.values.items() if k != "mode"}
        elif kind == "order" and msg["version"] > (row["order_version"] or 0):
            self._rows[agent_id] = {**row, "order_version": msg["version"]}

    def forget(self, agent_id: int) -> None:
        """Drop what is cached about an agent (its token was revoked)."""
        self._rows.pop(agent_id, None)
        self._fields.pop(agent_id, None)

    # --- what reads ask ----------------------------------------------------------------------
    def overlay(self, agent_id: int, stored_last_seen: float | None
                ) -> tuple[dict[str, Any], float] | None:
        """The newer state this process holds than the row read from the database (read
        that row first): its fields and last_seen; None when the row is as new."""
        e = self._latest.get(agent_id)
        if e is None:
            return None
        # flushed and since overwritten by another process: the database's is newer
        if e.flushed and stored_last_seen is not None and stored_last_seen > e.last_seen:
            return None
        return e.values, max(e.last_seen, stored_last_seen or e.last_seen)

    # --- the flusher -------------------------------------------------------------------------
    def _ensure_thread(self) -> None:
        if self._thread is not None or self._stop.is_set():
            return
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="pike-state-flusher",
                                                daemon=True)
                self._thread.start()

    def _run(self) -> None:
        """Flush whenever something is pending (``accept`` sets ``_wake``), no sooner than
        ``interval_s`` after the previous flush began; what arrives meanwhile joins it."""
        began = -math.inf  # time.monotonic() when the last flush began
        while not self._stop.is_set():
            if not self._wake.wait(IDLE_S):
                with self._lock:
                    # nothing to write for a while: end (the next accept starts a new thread)
                    if not self._dirty:
                        self._thread = None
                        return
                continue
            rest = began + self.interval_s - time.monotonic()
            if rest > 0 and self._stop.wait(rest):
                break  # close() writes what is pending
            # cleared before flush() takes its batch: an accept from now on wakes the next one
            self._wake.clear()
            began = time.monotonic()
            try:
                self.flush()
            except Exception:  # logged in flush; the batch is pending again: try it again
                self._stop.wait(RETRY_S)
                self._wake.set()

    def held(self) -> int:
        """How many agents' newest states this process holds (one entry an agent at most)."""
        return len(self._latest)

    def pending(self) -> int:
        """How many agents' states wait for the next flush."""
        return len(self._dirty)

    def flush(self) -> int:
        """Write every pending state in one transaction now; how many rows it wrote."""
        with self._flush_lock:
            with self._lock:
                batch = {aid: self._latest[aid] for aid in self._dirty}
                self._dirty.clear()
            if not batch:
                self._failing = None
                return 0
            try:
                written = self._write(batch)
            except Exception as exc:
                with self._lock:
                    # back in the queue unless a newer state came meanwhile (it is dirty)
                    self._dirty.update(batch)
                self._failing = f"{type(exc).__name__}"
                self.stats.failures += 1
                self.stats.last_error = self._failing
                log.error("state flush of %d agents failed: %s", len(batch), exc)
                raise
            self._failing = None
            self.stats.flushes += 1
            self.stats.rows += len(written)
        if self.on_flushed is not None and written:
            try:
                self.on_flushed(sorted(written))
            except Exception:
                log.exception("after a state flush")
        return len(written)

    def _write(self, batch: dict[int, Entry]) -> list[int]:
        shared_now = self._shared()
        local_now = self._local()
        self._cal.offset = shared_now - local_now
        self._cal.known = True
        by_keys: dict[tuple[str, ...], list[dict[str, Any]]] = {}
        seen: dict[int, float] = {}
        for aid, e in batch.items():
            seen[aid] = shared_now - max(0.0, local_now - e.heard)
            keys = tuple(k for k in STATE_FIELDS if k in e.values)
            params = {f"p_{k}": e.values[k] for k in keys}
            by_keys.setdefault(keys, []).append({"p_id": aid, "p_last_seen": seen[aid],
                                                 **params})
        t = cast(Table, Agent.__table__)
        with self._engine.begin() as conn:
            for keys, rows in by_keys.items():
                stmt = update(t).where(t.c.id == bindparam("p_id")).values(
                    {t.c[k]: bindparam(f"p_{k}", type_=t.c[k].type)
                     for k in (*keys, "last_seen")})
                conn.execute(stmt, rows)
            # the rows' current word on commands, orders and tokens, for the state answers
            fresh = conn.execute(
                select(t.c.id, t.c.token_hash, *(t.c[k] for k in ROW_FIELDS))
                .where(t.c.id.in_(list(batch)))
            ).all()
        with self._lock:
            for aid, e in batch.items():
                if self._latest.get(aid) is e:
                    e.flushed = True
                    e.last_seen = seen[aid]
        for r in fresh:
            if str(r.token_hash).startswith("revoked:"):
                # revoked through another process: this one stops taking its token now
                if self._rows.pop(int(r.id), None) is not None and self.on_revoked:
                    self.on_revoked(int(r.id))
            else:
                self._rows[int(r.id)] = {k: getattr(r, k) for k in ROW_FIELDS}
        return [int(r.id) for r in fresh]

    def close(self) -> None:
        """Stop the flusher after a last flush (a clean stop loses nothing)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(10)
        try:
            self.flush()
        except Exception:
            log.error("the last state flush failed: %d agents' newest states are lost",
                      len(self._dirty))
