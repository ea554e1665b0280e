"""The service layer: one method per use case, each one database transaction.

The invariants live in the database, never in process memory, so they hold with several
server processes on one Postgres:

* a lease (refinement token or gateway reservation) is granted by one conditional
  ``UPDATE leases ... WHERE free-or-lapsed ... RETURNING``: of any number of concurrent claims
  exactly one matches the row, and every grant adds one to its fencing number;
* a map write locks the place's lease row (``FOR NO KEY UPDATE``) and checks the writer's
  fencing number against it in the same transaction as the insert, so no re-grant can slip in
  between; versions are unique per place (a unique constraint);
* an agent's row is locked while a lease is granted to it or it is halted, so a halted agent
  never ends up holding a new lease.

On SQLite every transaction is ``BEGIN IMMEDIATE`` (see ``db``), which serialises writers.
"""

from __future__ import annotations

import base64
import binascii
import hmac
import logging
import math
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal, cast

import numpy as np
from sqlalchemy import (
    Engine,
    Float,
    and_,
    case,
    delete,
    exists,
    func,
    literal,
    or_,
    select,
    text,
    update,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import CursorResult
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.sql.elements import ColumnElement

from pike_server import domain
from pike_server.db import session_factory
from pike_server.hub import Hub
from pike_server.limits import Limiter, SharedLimiter
from pike_server.live import ROW_FIELDS, STATE_FIELDS, StateStore
from pike_server.mapcache import BuildingMapCache
from pike_server.metrics import Metrics
from pike_server.models import (
    Agent,
    Gateway,
    GatewayFailure,
    Lease,
    MapVersion,
    MapWatch,
    Place,
)
from pike_server.schemas import (
    FAILURES_SHOWN,
    AgentPublic,
    AgentRegistered,
    AgentStateIn,
    BuildingMapPublic,
    CommandPublic,
    CommandsPublic,
    GatewayCreate,
    GatewayFailureIn,
    GatewayFailurePublic,
    GatewayLink,
    GatewayPublic,
    GpsPublic,
    GridIn,
    LeaseGrant,
    LeasePublic,
    MapCreated,
    MapInfo,
    MapPublic,
    OrderIn,
    OrderPublic,
    PlaceCreate,
    PlacePublic,
    PlaceUpdate,
    PositionPublic,
)
from pike_server.settings import Settings
from shared import merge
from shared.doorways import BESIDE_M, beside
from shared.errors import (
    Conflict,
    Forbidden,
    GatewayBusy,
    Halted,
    InvalidInput,
    LeaseExpired,
    NameTaken,
    NotAuthorized,
    NotFound,
    PlaceLeased,
    StaleFencing,
)
from shared.grid import GridError, OccupancyGrid

log = logging.getLogger(__name__)

LeaseKind = Literal["place", "gateway"]
#: a revoked agent's token_hash starts so (no token hashes to it: hashes are hex digits)
REVOKED_PREFIX = "revoked:"
REVOKED_DETAIL = "the operator revoked this agent's token"
#: how stale last_seen may get before an agent's request refreshes it (saves a write per
#: request; well below any sensible agent timeout).
TOUCH_INTERVAL_S = 5.0
#: agents a session poll's query asks about at once (well inside every backend's limit on a
#: statement's parameters)
POLL_BATCH = 500


@dataclass(frozen=True)
class Caller:
    """Who is asking: the operator, the fleet (registration only) or one agent."""

    role: Literal["operator", "fleet", "agent"]
    agent_id: int | None = None
    name: str | None = None

    @property
    def is_operator(self) -> bool:
        return self.role == "operator"


@dataclass(frozen=True)
class SessionPoll:
    """What an agent's websocket session compares against what it already sent."""

    commanded: str
    command_version: int
    newer_maps: list[tuple[int, int]]
    order_version: int = 0
    #: why the agent's token is refused now (revoked, expired): the session must end
    refused: str | None = None


class Pike:
    """PIKE's use cases over one database."""

    def __init__(
        self,
        settings: Settings,
        engine: Engine,
        clock: domain.Clock,
        hub: Hub,
        metrics: Metrics,
        operator_key: str,
        fleet_key: str,
        local_clock: domain.Clock | None = None,
    ) -> None:
        self.settings = settings
        self.engine = engine
        #: the clock leases and liveness are judged by (the database's, on Postgres)
        self.clock = clock
        #: that clock inside a statement, where it has one (``db.DatabaseClock.sql``)
        self._clock_sql: ColumnElement[float] | None = getattr(clock, "sql", None)
        #: this process's own clock, for what only this process cares about (how often it
        #: records an agent's last_seen): no database round trip per request
        self._local = local_clock or clock
        #: failed authentications per address: counted in this process (no write per guess)
        self.limits = Limiter(self._local)
        #: rate limits and quotas per credential, in the database: they hold across processes
        self.quotas = SharedLimiter(engine, self._now_sql)
        self.hub = hub
        self.metrics = metrics
        self._operator_key = operator_key
        self._fleet_key = fleet_key
        self._sessions = session_factory(engine)
        #: the building map, merged again only where a new version or link changes it
        self.map_cache = BuildingMapCache(
            self._sessions, settings.map_resolution_m, settings.max_building_cells,
            settings.map_cache_max_bytes, lambda m: _decode(m)[1], self._outside)
        #: token hash -> (agent id, name); agents are never deleted nor given new tokens, so
        #: this saves a database read per request and is safe across processes.
        self._tokens: dict[str, tuple[int, str]] = {}
        #: when this process last recorded each agent's last_seen (at most one write a second).
        self._touched: dict[int, float] = {}
        #: agents whose token this process knows is refused (revoked here, or found revoked or
        #: expired by a session's poll): what their open sessions still send is not taken
        self.refused: dict[int, str] = {}
        #: agents' newest states, in memory first and in the database in batches
        self.live = StateStore(engine, clock, self._local, settings.state_flush_interval_s,
                               on_flushed=hub.states_flushed, on_revoked=self._forget_agent)
        hub.agent_observers.append(self.live.agent_message)
        hub.agent_observers.append(self._agent_message)
        metrics.gauge("pike_map_cache_bytes", "bytes of map data the building map's cache holds",
                      lambda: self.map_cache.bytes_held)
        metrics.gauge("pike_map_cache_max_bytes", "the building map cache's budget (bytes)",
                      lambda: settings.map_cache_max_bytes)
        metrics.gauge("pike_state_store_agents", "agents whose newest state is held in memory",
                      self.live.held)
        hub.agent_loader = self.agent_events

    # --- plumbing -------------------------------------------------------------------------
    @contextmanager
    def tx(self) -> Iterator[Session]:
        """One transaction (on SQLite: BEGIN IMMEDIATE)."""
        with self._sessions() as session, session.begin():
            yield session

    def _at(self, now: float) -> ColumnElement[float]:
        """The moment a statement decides by: on Postgres (``clock_source=database``) the
        database's clock, read inside that statement under its row locks, so that the check
        and the grant are one atomic step whatever this process's clock says; otherwise
        ``now``, this process's reading (SQLite: the one clock there is)."""
        return self._clock_sql if self._clock_sql is not None else literal(now, Float)

    def _decision_now(self) -> float:
        """``now`` for statements that decide by ``_at``: this process's reading where they
        have no clock of their own (SQLite); on Postgres they read the database's, so the
        value is not used and no round trip is spent reading it."""
        return self.clock() if self._clock_sql is None else math.nan

    def _now_sql(self) -> ColumnElement[float]:
        """``_at`` now (reads this process's clock only where the statement has no clock)."""
        return self._at(self._decision_now())

    def _cutoff(self, now: float) -> ColumnElement[float]:
        """Agents last seen before this moment are lost."""
        return self._at(now) - self.settings.agent_timeout_s

    def _lapse_if_lost(self, s: Session, agent_id: int, now: float) -> None:
        """An agent back from being lost finds its leases lapsed for good (one conditional
        UPDATE: the lost test and the release in one statement)."""
        silent = select(Agent.id).where(
            Agent.id == agent_id,
            or_(Agent.last_seen.is_(None), Agent.last_seen < self._cutoff(now)),
        )
        s.execute(
            update(Lease).where(Lease.holder_id.in_(silent))
            .values(holder_id=None, expires_at=self._at(now)),
            execution_options={"synchronize_session": False},
        )

    def _agent_public(self, a: Agent, now: float) -> AgentPublic:
        """The agent as shown: its row, with the newer state this process holds over it."""
        fields = {k: getattr(a, k) for k in STATE_FIELDS}
        last_seen = a.last_seen
        newer = self.live.overlay(a.id, a.last_seen)
        if newer is not None:
            fields.update(newer[0])
            last_seen = newer[1]
        return self._shown(a.id, {k: getattr(a, k) for k in ROW_FIELDS}, fields,
                           last_seen, now)

    def _shown(self, agent_id: int, row: dict[str, Any], fields: dict[str, Any],
               last_seen: float | None, now: float) -> AgentPublic:
        return AgentPublic(
            id=agent_id,
            name=row["name"],
            mode=fields["mode"],
            state=domain.shown_state(  # type: ignore[arg-type]
                row["commanded"], last_seen, now, self.settings.agent_timeout_s
            ),
            commanded=row["commanded"],
            command_version=row["command_version"],
            order_version=row["order_version"] or 0,
            place_id=fields["place_id"],
            x=fields["x"],
            y=fields["y"],
            theta=fields["theta"],
            battery=fields["battery"],
            status=fields["status"],
            last_seen=domain.to_datetime(last_seen),
        )

    def _held(self, now: float) -> ColumnElement[bool]:
        """Whether a lease row (joined with its holder's agent row) is held: it has a holder,
        has not expired, and the holder is not lost; judged inside the statement (``_at``)."""
        return and_(Lease.holder_id.is_not(None), Lease.expires_at > self._at(now),
                    Agent.last_seen.is_not(None), Agent.last_seen >= self._cutoff(now))

    @staticmethod
    def _lease_public(lease: Lease, holder: Agent | None, held: bool) -> LeasePublic | None:
        """The lease as shown, or None when it is free or lapsed (``held``: see ``_held``)."""
        if not held or holder is None:
            return None
        return LeasePublic(
            kind=lease.kind,  # type: ignore[arg-type]
            resource_id=lease.resource_id,
            holder=holder.id,
            holder_name=holder.name,
            fencing=lease.fencing,
            expires_at=domain.to_datetime(lease.expires_at),
        )

    def _leases(self, s: Session, kind: LeaseKind, ids: list[int] | None, now: float
                ) -> dict[int, LeasePublic | None]:
        q = select(Lease, Agent, self._held(now)).outerjoin(
            Agent, Agent.id == Lease.holder_id
        ).where(Lease.kind == kind)
        if ids is not None:
            q = q.where(Lease.resource_id.in_(ids))
        return {
            lease.resource_id: self._lease_public(lease, holder, bool(held))
            for lease, holder, held in s.execute(q).tuples()
        }

    # --- who is asking --------------------------------------------------------------------
    def authenticate_fast(self, key: str) -> Caller | None:
        """The caller if it can be told without the database (None: ask ``authenticate``)."""
        if hmac.compare_digest(key.encode(), self._operator_key.encode()):
            return Caller("operator")
        if hmac.compare_digest(key.encode(), self._fleet_key.encode()):
            return Caller("fleet")
        if not key.startswith(domain.TOKEN_PREFIX) or len(key) > 200:
            raise NotAuthorized("unknown key or token")
        known = self._tokens.get(domain.hash_token(key))
        if known is None:
            return None
        last = self._touched.get(known[0])
        if last is None or self._local() - last > TOUCH_INTERVAL_S:
            return None
        return Caller("agent", known[0], known[1])

    def authenticate(self, key: str) -> Caller:
        """The caller behind a bearer key or token; NotAuthorized when it is none of ours."""
        fast = self.authenticate_fast(key)
        if fast is not None:
            return fast
        # the database decides, at least every TOUCH_INTERVAL_S per agent and process: a
        # token revoked or replaced through any server stops working here within that time
        digest = domain.hash_token(key)
        cached = self._tokens.get(digest)
        if cached is not None:
            # a token this process knows, of an agent still live: one statement checks it
            # and notes the agent heard from (a fleet back after a silence); anything else
            # (revoked, replaced, expired, lost) takes the full check below
            now = self._decision_now()
            with self.tx() as s:
                fresh = self._touch_if_live(s, cached[0], now, digest)
            if fresh:
                self._touched[cached[0]] = self._local()
                return Caller("agent", cached[0], cached[1])
        with self._sessions() as s:
            row = s.execute(
                select(Agent.id, Agent.name,
                       and_(Agent.token_expires_at.is_not(None),
                            Agent.token_expires_at <= self._now_sql()))
                .where(Agent.token_hash == digest)
            ).first()
        if row is None:
            self._tokens.pop(digest, None)
            raise NotAuthorized("unknown key or token")
        if row[2]:
            self._tokens.pop(digest, None)
            raise NotAuthorized("this token has expired: rotate tokens before they lapse "
                                "(POST /agents/{id}/token), or register the agent anew")
        known = self._tokens[digest] = (int(row[0]), str(row[1]))
        agent_id, name = known
        self.heard_from(agent_id)
        return Caller("agent", agent_id, name)

    def _touch_if_live(self, s: Session, agent_id: int, now: float,
                       digest: str | None = None) -> bool:
        """Note the agent heard from when it is live (seen within the timeout, by the clock
        and cutoff the lapse uses) and, given ``digest``, that token is still its own and
        unexpired: one conditional UPDATE; whether it matched."""
        at = self._at(now)
        where = [Agent.id == agent_id, Agent.last_seen.is_not(None),
                 Agent.last_seen >= self._cutoff(now)]
        if digest is not None:
            where += [Agent.token_hash == digest,
                      or_(Agent.token_expires_at.is_(None), Agent.token_expires_at > at)]
        done = cast(CursorResult[Any], s.execute(
            update(Agent).where(*where).values(last_seen=at),
            execution_options={"synchronize_session": False},
        ))
        return bool(done.rowcount == 1)

    def touch(self, agent_id: int) -> None:
        """Note that the agent was heard from; a lost agent's leases lapse for good first.

        The common case, an agent still live, is one conditional UPDATE (live by the same
        clock and cutoff as the lapse); only when it matched nothing (the agent was lost, or
        never seen) do the lapse and the update run. No reading of the database's clock of
        its own: the statements read it (``_decision_now``)."""
        now = self._decision_now()
        with self.tx() as s:
            if not self._touch_if_live(s, agent_id, now):
                self._lapse_if_lost(s, agent_id, now)
                s.execute(update(Agent).where(Agent.id == agent_id)
                          .values(last_seen=self._at(now)),
                          execution_options={"synchronize_session": False})
        self._touched[agent_id] = self._local()

    # --- agents ---------------------------------------------------------------------------
    def register_agent(self, name: str) -> AgentRegistered:
        """A new agent with a fresh token (only its hash is kept); NameTaken when it exists."""
        self.quotas.take("registrations", "fleet", self.settings.rate_registrations_per_min)
        token = domain.new_token()
        now = self.clock()
        try:
            with self.tx() as s:
                a = Agent(
                    name=name,
                    token_hash=domain.hash_token(token),
                    token_expires_at=now + self.settings.agent_token_ttl_s,
                    mode="idle",
                    commanded="running",
                    command_version=0,
                    last_seen=now,
                    created_at=now,
                )
                s.add(a)
                s.flush()
                public = self._agent_public(a, now)
        except IntegrityError:
            raise NameTaken(f"an agent named {name!r} is already registered") from None
        log.info("registered agent %s as %d", name, public.id)
        self.hub.event({"type": "agent", "agent": public.model_dump(mode="json")})
        return AgentRegistered(id=public.id, name=name, token=token,
                               token_expires_at=domain.to_datetime(a.token_expires_at))

    def rotate_token(self, agent_id: int, old: str) -> AgentRegistered:
        """A fresh token for the agent (asked with its current one, ``old``), good for
        another ``agent_token_ttl_s``; the old one stops working at once here, and on
        other servers at their next look in the database."""
        token = domain.new_token()
        now = self.clock()
        with self.tx() as s:
            row = s.execute(
                update(Agent)
                .where(Agent.id == agent_id, Agent.token_hash == domain.hash_token(old))
                .values(token_hash=domain.hash_token(token),
                        token_expires_at=self._at(now) + self.settings.agent_token_ttl_s)
                .returning(Agent.name, Agent.token_expires_at),
                execution_options={"synchronize_session": False},
            ).first()
        if row is None:
            raise NotAuthorized("unknown key or token")
        self._tokens.pop(domain.hash_token(old), None)
        self.refused.pop(agent_id, None)  # a fresh token is taken again, on a new session
        log.info("agent %s rotated its token", row[0])
        return AgentRegistered(id=agent_id, name=str(row[0]), token=token,
                               token_expires_at=domain.to_datetime(float(row[1])))

    def list_agents(self, after: int | None = None, limit: int | None = None,
                    mode: str | None = None, place_id: int | None = None,
                    state: str | None = None) -> list[AgentPublic]:
        """Agents by id (those after ``after``, at most ``limit``), filtered by what is shown:
        mode, place and state as this process knows them (its newest states included)."""
        now = self.clock()
        with self._sessions() as s:
            q = select(Agent).order_by(Agent.id)
            if after is not None:
                q = q.where(Agent.id > after)
            filtered = mode is not None or place_id is not None or state is not None
            if limit is not None and not filtered:
                q = q.limit(limit)
            out = []
            for a in s.scalars(q):
                shown = self._agent_public(a, now)
                if ((mode is None or shown.mode == mode)
                        and (place_id is None or shown.place_id == place_id)
                        and (state is None or shown.state == state)):
                    out.append(shown)
                    if limit is not None and len(out) >= limit:
                        break
            return out

    def place_positions(self, place_id: int) -> list[PositionPublic]:
        """Where each agent in the place says it stands (those that gave a position), by id;
        NotFound for no such place."""
        self.get_place(place_id)
        return [PositionPublic(agent_id=a.id, state=a.state, x=a.x, y=a.y, theta=a.theta,
                               last_seen=a.last_seen)
                for a in self.list_agents(place_id=place_id)
                if a.x is not None and a.y is not None]

    def get_agent(self, agent_id: int) -> AgentPublic:
        now = self.clock()
        with self._sessions() as s:
            a = s.get(Agent, agent_id)
            if a is None:
                raise NotFound(f"no agent {agent_id}")
            return self._agent_public(a, now)

    def find_agent(self, name: str) -> AgentPublic:
        now = self.clock()
        with self._sessions() as s:
            a = s.scalars(select(Agent).where(Agent.name == name)).first()
            if a is None:
                raise NotFound(f"no agent named {name!r}")
            return self._agent_public(a, now)

    def put_state_fast(self, agent_id: int, body: AgentStateIn) -> AgentPublic | None:
        """The hot path of a state report (10 Hz per agent), without the database: accepted
        into the state store (``pike_server.live``: written in the next flush) when this
        process heard from the agent lately (so it is not lost, and its row is cached) and
        knows the place; None when the database must decide (``put_state``).

        The answer's commanded state is as fresh as this process knows it (commands given
        through any server process reach it through the hub and every flush)."""
        last = self._touched.get(agent_id)
        fresh_s = min(TOUCH_INTERVAL_S, self.settings.agent_timeout_s / 2)
        if last is None or self._local() - last > fresh_s or not self.live.calibrated():
            return None
        row = self.live.row(agent_id)
        if row is None or (body.place_id is not None and not self.live.knows_place(body.place_id)):
            return None
        entry = self.live.accept(agent_id, _state_values(body))
        self._touched[agent_id] = entry.heard
        self.metrics.state_updates.inc()
        fields = dict.fromkeys(STATE_FIELDS) | entry.shown
        public = self._shown(agent_id, row, fields, entry.last_seen, entry.last_seen)
        if self.hub.has_event_feeds():
            # the other processes hear of it from the flush (hub.states_flushed)
            self.hub.event({"type": "agent", "agent": public.model_dump(mode="json")},
                           relay=False)
        return public

    def agent_events(self, agent_ids: list[int]) -> list[dict[str, Any]]:
        """``{"type": "agent"}`` events for these agents as stored (another process wrote
        their states)."""
        now = self.clock()
        with self._sessions() as s:
            agents = s.scalars(select(Agent).where(Agent.id.in_(agent_ids)).order_by(Agent.id))
            return [{"type": "agent", "agent": self._agent_public(a, now).model_dump(mode="json")}
                    for a in agents]

    def _agent_message(self, agent_id: int, msg: dict[str, Any]) -> None:
        """A message for one agent, from this process or (through the relay) another: a
        revocation through any server ends this process's trust in the token at once, not
        at its next check of the database (``TOUCH_INTERVAL_S``)."""
        if msg.get("type") == "revoked":
            self._forget_agent(agent_id)
            self.refused[agent_id] = str(msg.get("detail") or REVOKED_DETAIL)
            self.live.forget(agent_id)

    def _forget_agent(self, agent_id: int) -> None:
        """This process stops taking the agent's token (revoked through another process)."""
        self._tokens = {k: v for k, v in self._tokens.items() if v[0] != agent_id}
        self._touched.pop(agent_id, None)

    def put_state(self, agent_id: int, body: AgentStateIn) -> AgentPublic:
        """Record what the agent reports about itself, and that it was heard from.

        In memory when it can (``put_state_fast``); otherwise one transaction: a conditional
        lapse of the leases of an agent that was lost, then one UPDATE ... RETURNING, after
        which the state store knows the agent and its place and takes the next reports."""
        fast = self.put_state_fast(agent_id, body)
        if fast is not None:
            return fast
        now = self.clock()
        local_now = self._local()
        values: dict[str, Any] = {**_state_values(body), "last_seen": self._at(now)}
        try:
            with self.tx() as s:
                self._lapse_if_lost(s, agent_id, now)
                row = s.execute(
                    update(Agent).where(Agent.id == agent_id).values(**values)
                    .returning(*Agent.__table__.c),
                    execution_options={"synchronize_session": False},
                ).first()
        except IntegrityError:
            raise InvalidInput(f"place_id {body.place_id} does not exist") from None
        if row is None:
            raise NotFound(f"no agent {agent_id}")
        self.live.remember(row, now, local_now)
        self._touched[agent_id] = local_now
        public = self._agent_public(row, now)  # type: ignore[arg-type]
        self.metrics.state_updates.inc()
        self.hub.event({"type": "agent", "agent": public.model_dump(mode="json")})
        return public

    def report_state(self, agent_id: int, body: AgentStateIn) -> AgentPublic:
        """A state report from an already authenticated session."""
        return self.put_state(agent_id, body)

    def heard_from(self, agent_id: int) -> None:
        """``touch`` at most every TOUCH_INTERVAL_S per agent and process."""
        last = self._touched.get(agent_id)
        if last is None or self._local() - last > TOUCH_INTERVAL_S:
            self.touch(agent_id)

    def _release_all(self, s: Session, agent_id: int, now: float) -> None:
        s.execute(
            update(Lease)
            .where(Lease.holder_id == agent_id)
            .values(holder_id=None, expires_at=self._at(now)),
            execution_options={"synchronize_session": False},
        )

    def _command_locked(self, s: Session, a: Agent, command: domain.Command, now: float,
                        by_order: bool = False) -> CommandPublic:
        if domain.resume_refused(a.commanded, command) and not by_order:
            raise Halted(
                f"agent {a.name!r} is halted: its mode ended and it holds nothing, so there is "
                f"nothing to resume; give it a new job (POST /api/v1/agents/{a.id}/orders, "
                f"pike order {a.name} explore|navigate|refine)"
            )
        outcome = domain.apply_command(a.commanded, a.command_version, command)
        if outcome.changed:
            a.commanded = outcome.state
            a.command_version = outcome.version
            if command == "halt":
                a.mode = "idle"
                self._release_all(s, a.id, now)
        return CommandPublic(
            agent_id=a.id,
            name=a.name,
            command=command,
            state=outcome.state,
            command_version=outcome.version,
            changed=outcome.changed,
        )

    def _announce_command(self, result: CommandPublic) -> None:
        msg = {
            "type": "command",
            "command": result.command,
            "state": result.state,
            "version": result.command_version,
        }
        self.hub.to_agent(result.agent_id, msg)
        self.hub.event({**msg, "agent_id": result.agent_id, "name": result.name})

    def command(self, agent_id: int, command: domain.Command) -> CommandPublic:
        """Pause, resume or halt one agent; repeating a command changes nothing."""
        now = self.clock()
        with self.tx() as s:
            a = s.get(Agent, agent_id, with_for_update={"key_share": True})
            if a is None:
                raise NotFound(f"no agent {agent_id}")
            result = self._command_locked(s, a, command, now)
        if result.changed:
            self.metrics.commands.labels(command).inc()
            log.info("agent %s: %s -> %s", result.name, command, result.state)
        self._announce_command(result)
        return result

    def command_all(self, command: domain.Command) -> CommandsPublic:
        """The same command for every registered agent."""
        now = self.clock()
        with self.tx() as s:
            agents = s.scalars(
                select(Agent).order_by(Agent.id).with_for_update(key_share=True)
            ).all()
            # resume --all leaves halted agents halted (each needs an order); shown unchanged
            results = [
                self._unchanged(a) if domain.resume_refused(a.commanded, command)
                else self._command_locked(s, a, command, now)
                for a in agents
            ]
        for r in results:
            if r.changed:
                self.metrics.commands.labels(command).inc()
            self._announce_command(r)
        return CommandsPublic(command=command, agents=results)

    @staticmethod
    def _unchanged(a: Agent) -> CommandPublic:
        return CommandPublic(agent_id=a.id, name=a.name, command="resume", state=a.commanded,
                             command_version=a.command_version, changed=False)

    # --- orders ---------------------------------------------------------------------------
    def _order_goal(self, s: Session, body: OrderIn) -> Place | None:
        """The order's goal place (by id for an integer, by exact name for a string)."""
        if body.goal is None:
            if body.mode == "navigate":
                raise InvalidInput("goal: navigate needs a goal place (its id or name)")
            return None
        if body.mode == "explore":
            raise InvalidInput("goal: explore takes no goal (it maps whatever it finds)")
        if isinstance(body.goal, int):
            place = s.get(Place, body.goal)
            if place is None:
                raise InvalidInput(f"goal: no place with id {body.goal}")
            return place
        place = s.scalars(select(Place).where(Place.name == body.goal)).first()
        if place is None:
            raise InvalidInput(f"goal: no place named {body.goal!r}")
        return place

    def order(self, agent_id: int, body: OrderIn) -> OrderPublic:
        """Give an agent a new job; it ends what it does and takes this one up. An order is
        the operator's explicit word that the agent may work again, so it lifts a halt (the
        only way out of one: a halted agent has nothing to resume)."""
        now = self.clock()
        with self.tx() as s:
            a = s.get(Agent, agent_id, with_for_update={"key_share": True})
            if a is None:
                raise NotFound(f"no agent {agent_id}")
            place = self._order_goal(s, body)
            a.order_mode = body.mode
            a.order_goal = None if place is None else place.id
            a.order_version = (a.order_version or 0) + 1
            lifted = (
                self._command_locked(s, a, "resume", now, by_order=True)
                if a.commanded == "halted" else None
            )
            result = OrderPublic(agent_id=a.id, name=a.name, mode=body.mode,
                                 goal=a.order_goal, goal_name=None if place is None else place.name,
                                 version=a.order_version, state=a.commanded)
        log.info("agent %s: order %s %s (version %d)", result.name, result.mode,
                 result.goal_name or "-", result.version)
        if lifted is not None:
            self._announce_command(lifted)
        msg = self._order_msg(result.mode, result.goal, result.goal_name, result.version)
        self.hub.to_agent(agent_id, msg)
        self.hub.event({**msg, "agent_id": agent_id, "name": result.name})
        return result

    @staticmethod
    def _order_msg(mode: str, goal: int | None, goal_name: str | None, version: int
                   ) -> dict[str, Any]:
        return {"type": "order", "mode": mode, "goal": goal, "goal_name": goal_name,
                "version": version}

    def current_order(self, agent_id: int) -> dict[str, Any] | None:
        """The agent's latest order as its session sends it (None: never given one)."""
        with self._sessions() as s:
            a = s.get(Agent, agent_id)
            if a is None:
                raise NotFound(f"no agent {agent_id}")
            if not a.order_version or a.order_mode is None:
                return None
            goal_name = None
            if a.order_goal is not None:
                p = s.get(Place, a.order_goal)
                goal_name = None if p is None else p.name
            return self._order_msg(a.order_mode, a.order_goal, goal_name, a.order_version)

    def session_poll(self, agent_id: int) -> SessionPoll:
        """The agent's commanded state and the watched places with a version it has not seen."""
        poll = self.session_polls([agent_id]).get(agent_id)
        if poll is None:
            raise NotFound(f"no agent {agent_id}")
        return poll

    def session_polls(self, agent_ids: list[int]) -> dict[int, SessionPoll]:
        """``session_poll`` for many agents in two queries a ``POLL_BATCH`` of them (what one
        process's websocket sessions ask every ``poll_interval_s``); agents that do not exist
        are left out."""
        out: dict[int, SessionPoll] = {}
        # Per watched place, the newest version via the (place_id, version) unique index:
        # cheap however long the map library grows.
        latest = (
            select(func.max(MapVersion.version))
            .where(MapVersion.place_id == MapWatch.place_id)
            .correlate(MapWatch)
            .scalar_subquery()
        )
        for i in range(0, len(agent_ids), POLL_BATCH):
            ids = agent_ids[i:i + POLL_BATCH]
            with self._sessions() as s:
                rows = s.execute(
                    select(Agent.id, Agent.commanded, Agent.command_version,
                           Agent.order_version, Agent.token_hash.startswith(REVOKED_PREFIX),
                           and_(Agent.token_expires_at.is_not(None),
                                Agent.token_expires_at <= self._now_sql()))
                    .where(Agent.id.in_(ids))
                ).tuples().all()
                watched = s.execute(
                    select(MapWatch.agent_id, MapWatch.place_id, MapWatch.seen_version, latest)
                    .where(MapWatch.agent_id.in_(ids))
                    .order_by(MapWatch.agent_id, MapWatch.place_id)
                ).tuples().all()
            newer: dict[int, list[tuple[int, int]]] = {}
            for a, p, seen, v in watched:
                if v is not None and v > seen:
                    newer.setdefault(int(a), []).append((int(p), int(v)))
            for a, commanded, version, order, revoked, expired in rows:
                refused = (REVOKED_DETAIL if revoked else
                           "this agent's token has expired: register the agent anew"
                           if expired else None)
                if refused is not None:
                    self.refused[int(a)] = refused
                out[int(a)] = SessionPoll(commanded, version, newer.get(int(a), []),
                                          int(order or 0), refused)
        return out

    # --- places and maps ------------------------------------------------------------------
    def _place_public(self, s: Session, p: Place, now: float) -> PlacePublic:
        latest = s.scalar(select(func.max(MapVersion.version)).where(MapVersion.place_id == p.id))
        lease = self._leases(s, "place", [p.id], now).get(p.id)
        return PlacePublic(
            id=p.id,
            name=p.name,
            gps=None if p.gps_lat is None else GpsPublic(lat=p.gps_lat, lon=p.gps_lon or 0.0),
            flags=list(p.flags or []),
            features=dict(p.features or {}),
            latest_version=latest,
            lease=lease,
            created_at=domain.to_datetime(p.created_at),  # type: ignore[arg-type]
        )

    def create_place(self, caller: Caller, body: PlaceCreate) -> PlacePublic:
        """A new place (and its free refinement token); NameTaken when the name exists."""
        self.quotas.take("places", f"{caller.role} {caller.agent_id}",
                         self.settings.rate_places_per_min)
        now = self.clock()

        def write(s: Session) -> Place:
            p = Place(
                name=body.name,
                gps_lat=body.gps.lat if body.gps else None,
                gps_lon=body.gps.lon if body.gps else None,
                flags=list(body.flags),
                features=dict(body.features),
                created_by=caller.agent_id,
                created_at=now,
            )
            s.add(p)
            s.flush()
            s.add(_unheld("place", p.id))
            return p

        return self._place_written(body.name, now, write)

    def rename_place(self, caller: Caller, place_id: int, body: PlaceUpdate) -> PlacePublic:
        """Rename a place: the operator, or the agent that holds its refinement token (it
        names the places it maps, "room-4", "corridor-2"); NameTaken when the name exists."""
        now = self.clock()

        def write(s: Session) -> Place:
            p = s.get(Place, place_id)
            if p is None:
                raise NotFound(f"no place {place_id}")
            if not caller.is_operator:
                lease = self._leases(s, "place", [place_id], now).get(place_id)
                if lease is None or lease.holder != caller.agent_id:
                    raise Forbidden(f"only the operator or the holder of place "
                                    f"{place_id}'s token may rename it")
            p.name = body.name
            return p

        return self._place_written(body.name, now, write)

    def _place_written(self, name: str, now: float, write: Callable[[Session], Place]
                       ) -> PlacePublic:
        """``write`` a place in one transaction (a taken ``name`` is NameTaken), then tell
        the operator feeds of it as it now is."""
        try:
            with self.tx() as s:
                p = write(s)
                s.flush()
                public = self._place_public(s, p, now)
        except IntegrityError:
            raise NameTaken(f"a place named {name!r} exists") from None
        self.hub.event({"type": "place", "place": public.model_dump(mode="json")})
        return public

    def list_places(self, name: str | None = None, after: int | None = None,
                    limit: int | None = None) -> list[PlacePublic]:
        now = self.clock()
        with self._sessions() as s:
            q = select(Place).order_by(Place.id)
            if name is not None:
                q = q.where(Place.name == name)
            if after is not None:
                q = q.where(Place.id > after)
            if limit is not None:
                q = q.limit(limit)
            places = s.scalars(q).all()
            latest = dict(
                s.execute(
                    select(MapVersion.place_id, func.max(MapVersion.version)).group_by(
                        MapVersion.place_id
                    )
                ).tuples().all()
            )
            leases = self._leases(s, "place", None, now)
            return [
                PlacePublic(
                    id=p.id,
                    name=p.name,
                    gps=None if p.gps_lat is None else GpsPublic(lat=p.gps_lat,
                                                                  lon=p.gps_lon or 0.0),
                    flags=list(p.flags or []),
                    features=dict(p.features or {}),
                    latest_version=latest.get(p.id),
                    lease=leases.get(p.id),
                    created_at=domain.to_datetime(p.created_at),  # type: ignore[arg-type]
                )
                for p in places
            ]

    def get_place(self, place_id: int) -> PlacePublic:
        now = self.clock()
        with self._sessions() as s:
            p = s.get(Place, place_id)
            if p is None:
                raise NotFound(f"no place {place_id}")
            return self._place_public(s, p, now)

    def find_place(self, ref: str) -> PlacePublic:
        """A place by id or by name."""
        now = self.clock()
        with self._sessions() as s:
            p = s.scalars(select(Place).where(Place.name == ref)).first()
            if p is None and ref.isdigit() and len(ref) < 10:
                p = s.get(Place, int(ref))
            if p is None:
                raise NotFound(f"no place {ref!r}")
            return self._place_public(s, p, now)

    def _check_grid(self, body: GridIn) -> OccupancyGrid:
        if body.width > self.settings.max_map_side or body.height > self.settings.max_map_side:
            raise InvalidInput(f"grid sides are at most {self.settings.max_map_side} cells")
        if body.width * body.height > self.settings.max_map_cells:
            raise InvalidInput(f"grid holds at most {self.settings.max_map_cells} cells")
        try:
            base64.b64decode(body.data, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise InvalidInput(f"data is not base64: {exc}") from None
        try:
            grid = OccupancyGrid.from_wire(body.model_dump(exclude={"fencing"}))
        except GridError as exc:
            raise InvalidInput(str(exc)) from None
        reason = self._outside(grid)
        if reason:
            raise InvalidInput(reason)
        # the library keeps one resolution, so that every place's maps merge
        return merge.resample(grid, self.settings.map_resolution_m)

    def _outside(self, grid: OccupancyGrid) -> str | None:
        """Why ``grid`` reaches too far from its place's frame origin (None: it does not)."""
        reach = self.settings.max_place_extent_m
        x0, y0 = grid.origin
        x1 = x0 + grid.cols * grid.resolution_m
        y1 = y0 + grid.rows * grid.resolution_m
        if max(abs(x0), abs(y0), abs(x1), abs(y1)) > reach:
            return (f"a place map lies within {reach:g} m of its frame's origin; this one spans "
                    f"x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} m")
        return None

    def _check_reach(self, **coords: float | None) -> None:
        """A gateway's pose in either place's frame lies within the place's reach."""
        reach = self.settings.max_place_extent_m
        for name, v in coords.items():
            if v is not None and abs(v) > reach:
                raise InvalidInput(f"{name} {v:g} m lies more than {reach:g} m from its "
                                   "place's frame origin")

    def post_map(self, place_id: int, agent_id: int, body: GridIn) -> MapCreated:
        """Append a map version, if the writer holds the place's token with this fencing."""
        who, per = f"agent {agent_id}", self.settings
        if self.quotas.wait_s("map versions", who, per.rate_map_versions_per_min) == 0:
            self.quotas.take("map bytes", who, per.rate_map_bytes_per_min, len(body.data))
        self.quotas.take("map versions", who, per.rate_map_versions_per_min)
        grid = self._check_grid(body)
        cells = zlib.compress(grid.to_int8().tobytes(), 6)
        now = self.clock()
        with self.tx() as s:
            found = s.execute(
                select(Lease.holder_id, Lease.fencing, Lease.expires_at > self._at(now))
                .where(Lease.kind == "place", Lease.resource_id == place_id)
                .with_for_update(key_share=True)
            ).first()
            if found is None:
                raise NotFound(f"no place {place_id}")
            holder, fencing, live = found
            if holder != agent_id or not live:
                self.metrics.stale_writes.inc()
                raise StaleFencing(
                    f"fencing {body.fencing} is stale: you do not hold place {place_id}'s token"
                )
            if fencing != body.fencing:
                self.metrics.stale_writes.inc()
                raise StaleFencing(
                    f"fencing {body.fencing} is stale: the current grant is {fencing}"
                )
            last = s.scalar(
                select(func.max(MapVersion.version)).where(MapVersion.place_id == place_id)
            )
            version = (last or 0) + 1
            s.add(
                MapVersion(
                    place_id=place_id,
                    version=version,
                    resolution=grid.resolution_m,
                    origin_x=grid.origin[0],
                    origin_y=grid.origin[1],
                    yaw=grid.yaw,
                    width=grid.cols,
                    height=grid.rows,
                    cells=cells,
                    author_id=agent_id,
                    fencing=body.fencing,
                    created_at=now,
                )
            )
            s.flush()
            s.execute(
                update(MapWatch)
                .where(MapWatch.agent_id == agent_id, MapWatch.place_id == place_id)
                .values(seen_version=version),
                execution_options={"synchronize_session": False},
            )
            watchers = s.scalars(
                select(MapWatch.agent_id).where(
                    MapWatch.place_id == place_id,
                    MapWatch.seen_version < version,
                    MapWatch.agent_id != agent_id,
                )
            ).all()
        self.metrics.map_versions.inc()
        msg = {"type": "map_updated", "place_id": place_id, "version": version}
        for w in watchers:
            self.hub.to_agent(w, msg)
        self.hub.event({**msg, "author": agent_id})
        return MapCreated(place_id=place_id, version=version)

    def _map_info(self, m: MapVersion, author: str | None) -> dict[str, Any]:
        return {
            "place_id": m.place_id,
            "version": m.version,
            "resolution": m.resolution,
            "origin": [m.origin_x, m.origin_y, m.yaw],
            "width": m.width,
            "height": m.height,
            "author": author,
            "author_id": m.author_id,
            "fencing": m.fencing,
            "created_at": domain.to_datetime(m.created_at),
        }

    def list_maps(self, place_id: int, after: int | None = None, limit: int | None = None,
                  author: int | None = None) -> list[MapInfo]:
        """The place's versions oldest first (after version ``after``, at most ``limit``,
        by one author)."""
        with self._sessions() as s:
            if s.get(Place, place_id) is None:
                raise NotFound(f"no place {place_id}")
            q = (
                select(MapVersion, Agent.name)
                .outerjoin(Agent, Agent.id == MapVersion.author_id)
                .where(MapVersion.place_id == place_id)
                .order_by(MapVersion.version)
            )
            if after is not None:
                q = q.where(MapVersion.version > after)
            if author is not None:
                q = q.where(MapVersion.author_id == author)
            rows = s.execute(q.limit(limit) if limit is not None else q).tuples()
            return [MapInfo(**self._map_info(m, name)) for m, name in rows]

    def get_map(self, place_id: int, version: int | None, watcher: int | None
                ) -> tuple[MapPublic, OccupancyGrid]:
        """One version (None: the newest); an agent fetching it is told of newer ones."""
        with self._sessions() as s:
            q = (
                select(MapVersion, Agent.name)
                .outerjoin(Agent, Agent.id == MapVersion.author_id)
                .where(MapVersion.place_id == place_id)
            )
            q = q.order_by(MapVersion.version.desc()) if version is None else q.where(
                MapVersion.version == version
            )
            row = s.execute(q.limit(1)).tuples().first()
        if row is None:
            what = "no maps" if version is None else f"no version {version}"
            raise NotFound(f"place {place_id} has {what}")
        m, author = row
        if watcher is not None:
            self._watch(watcher, place_id, m.version)
        raw, grid = _decode(m)
        public = MapPublic(**self._map_info(m, author), data=base64.b64encode(raw).decode("ascii"))
        return public, grid

    def building_map(self) -> tuple[BuildingMapPublic, OccupancyGrid]:
        """Every place's map merged into one (paper 2.4): laid out through linked gateways,
        refined by grid matching; a place mapped by several agents is their maps fused
        (each author's newest version). Merged again only where a new version or a link
        changes it (``mapcache``).

        A place whose stored maps cannot be read, reach too far from its frame's origin, or
        would stretch the building map past ``max_building_cells`` is left out, with a
        warning in the answer: one bad place never spoils the map for everyone."""
        built = self.map_cache.get()
        return built.public, built.grid

    @property
    def building_merges(self) -> int:
        """How many times this process merged the building map (the cache's misses)."""
        return self.map_cache.stats.merges

    def _watch(self, agent_id: int, place_id: int, version: int) -> None:
        with self.tx() as s:
            dialect = s.get_bind().dialect.name
            ins: Any = (postgresql.insert if dialect == "postgresql" else sqlite.insert)(MapWatch)
            stmt = ins.values(agent_id=agent_id, place_id=place_id, seen_version=version)
            stmt = stmt.on_conflict_do_update(
                index_elements=[MapWatch.agent_id, MapWatch.place_id],
                set_={
                    "seen_version": case(
                        (stmt.excluded.seen_version > MapWatch.seen_version,
                         stmt.excluded.seen_version),
                        else_=MapWatch.seen_version,
                    )
                },
            )
            s.execute(stmt)

    # --- gateways --------------------------------------------------------------------------
    def create_gateway(self, caller: Caller, body: GatewayCreate) -> GatewayPublic:
        """A doorway between place_a and place_b (or not yet known space)."""
        self._check_reach(x=body.x, y=body.y, x_b=body.x_b, y_b=body.y_b)
        now = self.clock()
        with self.tx() as s:
            for pid in (body.place_a, body.place_b):
                if pid is not None and s.get(Place, pid) is None:
                    raise InvalidInput(f"place {pid} does not exist")
            if body.place_b is not None and body.place_b == body.place_a:
                raise InvalidInput("a gateway joins two different places")
            g = Gateway(
                place_a=body.place_a,
                place_b=body.place_b,
                x=body.x,
                y=body.y,
                width=body.width,
                x_b=body.x_b,
                y_b=body.y_b,
                direction=body.direction,
                confidence=body.confidence,
                created_by=caller.agent_id,
                created_at=now,
            )
            s.add(g)
            s.flush()
            s.add(_unheld("gateway", g.id))
            public = self._gateway_public(g, None)
        self.hub.event({"type": "gateway", "gateway": public.model_dump(mode="json")})
        return public

    def link_gateway(self, agent_id: int, gateway_id: int, body: GatewayLink) -> GatewayPublic:
        """Record the place beyond a doorway. Only the agent holding the doorway's live
        reservation may (it has just crossed); a gateway links once (conditional update)."""
        self._check_reach(x_b=body.x_b, y_b=body.y_b)
        now = self.clock()
        with self.tx() as s:
            g = s.get(Gateway, gateway_id)
            if g is None:
                raise NotFound(f"no gateway {gateway_id}")
            if s.get(Place, body.place_b) is None:
                raise InvalidInput(f"place {body.place_b} does not exist")
            if body.place_b == g.place_a:
                raise InvalidInput("a gateway joins two different places")
            held = self._leases(s, "gateway", [gateway_id], now).get(gateway_id)
            if held is None or held.holder != agent_id:
                raise Forbidden(f"link gateway {gateway_id} while you hold its reservation")
            done = s.execute(
                update(Gateway)
                .where(Gateway.id == gateway_id, Gateway.place_b.is_(None))
                .values(place_b=body.place_b, x_b=body.x_b, y_b=body.y_b)
                .returning(Gateway.id),
                execution_options={"synchronize_session": False},
            ).first()
            if done is None:
                raise Conflict(f"gateway {gateway_id} already leads to a known place")
            s.refresh(g)
            public = self._gateway_public(g, held, self._failures(s, [gateway_id]).get(
                gateway_id, []))
        self.hub.event({"type": "gateway", "gateway": public.model_dump(mode="json")})
        return public

    def report_gateway_failure(self, agent_id: int, gateway_id: int, body: GatewayFailureIn
                               ) -> GatewayPublic:
        """An agent could not cross a doorway: its latest reason is kept (one row per agent
        and gateway, a repeat updates it and counts), and the gateway shows as impassable
        while nobody has linked it, until the operator clears it."""
        now = self.clock()
        with self.tx() as s:
            g = s.get(Gateway, gateway_id)
            if g is None:
                raise NotFound(f"no gateway {gateway_id}")
            dialect = s.get_bind().dialect.name
            ins: Any = (postgresql.insert if dialect == "postgresql" else sqlite.insert)(
                GatewayFailure)
            stmt = ins.values(gateway_id=gateway_id, agent_id=agent_id, reason=body.reason,
                              count=1, first_at=now, at=now)
            s.execute(stmt.on_conflict_do_update(
                index_elements=[GatewayFailure.gateway_id, GatewayFailure.agent_id],
                set_={"reason": stmt.excluded.reason, "at": stmt.excluded.at,
                      "count": GatewayFailure.count + 1},
            ))
            public = self._gateway_public_in(s, g, now)
        log.warning("agent %d could not cross gateway %d: %s", agent_id, gateway_id,
                    body.reason)
        self.hub.event({"type": "gateway", "event": "failed", "agent_id": agent_id,
                        "reason": body.reason, "gateway": public.model_dump(mode="json")})
        return public

    def clear_gateway_failures(self, gateway_id: int) -> GatewayPublic:
        """The operator forgets a doorway's failed crossings (the door was opened, the
        obstacle moved): it is no longer impassable and the fleet may try it again."""
        now = self.clock()
        with self.tx() as s:
            g = s.get(Gateway, gateway_id)
            if g is None:
                raise NotFound(f"no gateway {gateway_id}")
            cleared = len(s.execute(
                delete(GatewayFailure).where(GatewayFailure.gateway_id == gateway_id)
                .returning(GatewayFailure.agent_id),
                execution_options={"synchronize_session": False},
            ).all())
            public = self._gateway_public_in(s, g, now)
        if cleared:
            log.info("operator cleared %d failed crossings of gateway %d", cleared, gateway_id)
            self.hub.event({"type": "gateway", "event": "cleared",
                            "gateway": public.model_dump(mode="json")})
        return public

    def _failures(self, s: Session, ids: list[int]
                  ) -> dict[int, list[tuple[GatewayFailure, str]]]:
        """The failed crossings of these gateways with their agents' names, newest first."""
        if not ids:
            return {}
        rows = s.execute(
            select(GatewayFailure, Agent.name)
            .join(Agent, Agent.id == GatewayFailure.agent_id)
            .where(GatewayFailure.gateway_id.in_(ids))
            .order_by(GatewayFailure.gateway_id, GatewayFailure.at.desc(),
                      GatewayFailure.agent_id)
        ).tuples()
        out: dict[int, list[tuple[GatewayFailure, str]]] = {}
        for f, name in rows:
            out.setdefault(f.gateway_id, []).append((f, name))
        return out

    def _gateway_public_in(self, s: Session, g: Gateway, now: float) -> GatewayPublic:
        """One gateway as it stands in this transaction."""
        s.refresh(g)
        held = self._leases(s, "gateway", [g.id], now).get(g.id)
        return self._gateway_public(g, held, self._failures(s, [g.id]).get(g.id, []))

    @staticmethod
    def _gateway_public(g: Gateway, reservation: LeasePublic | None,
                        failures: list[tuple[GatewayFailure, str]] | None = None
                        ) -> GatewayPublic:
        failures = failures or []
        shown = [
            GatewayFailurePublic(
                agent_id=f.agent_id, agent=name, reason=f.reason, count=f.count,
                first_at=_when(f.first_at), at=_when(f.at))
            for f, name in failures[:FAILURES_SHOWN]
        ]
        impassable = bool(failures) and g.place_b is None
        return GatewayPublic(
            id=g.id,
            place_a=g.place_a,
            place_b=g.place_b,
            x=g.x,
            y=g.y,
            width=g.width,
            x_b=g.x_b,
            y_b=g.y_b,
            direction=g.direction,
            confidence=g.confidence,
            reservation=reservation,
            impassable=impassable,
            impassable_reason=failures[0][0].reason if impassable else None,
            failed_agents=len(failures),
            failures=shown,
        )

    def list_gateways(self, place_id: int | None = None, after: int | None = None,
                      limit: int | None = None, impassable: bool | None = None
                      ) -> list[GatewayPublic]:
        """Gateways by id (of one place; ``impassable``: only those that are, or are not),
        each with its reservation and failed crossings."""
        now = self.clock()
        with self._sessions() as s:
            q = select(Gateway).order_by(Gateway.id)
            if place_id is not None:
                q = q.where(or_(Gateway.place_a == place_id, Gateway.place_b == place_id))
            if impassable is not None:
                failed = and_(Gateway.place_b.is_(None),
                              exists().where(GatewayFailure.gateway_id == Gateway.id))
                q = q.where(failed if impassable else ~failed)
            if after is not None:
                q = q.where(Gateway.id > after)
            if limit is not None:
                q = q.limit(limit)
            gateways = s.scalars(q).all()
            ids = [g.id for g in gateways]
            leases = self._leases(s, "gateway", ids, now)
            failures = self._failures(s, ids)
            return [self._gateway_public(g, leases.get(g.id), failures.get(g.id))
                    for g in gateways]

    # --- leases ----------------------------------------------------------------------------
    def _conflict(self, kind: LeaseKind, holder: LeasePublic | None, resource_id: int,
                  beside: int | None = None) -> Exception:
        """The refusal of a claim on ``resource_id`` that ``holder`` holds (or, ``beside``,
        holds the gateway beside it: see ``shared.doorways``)."""
        shown = holder.model_dump(mode="json") if holder else {}
        extra = {k: shown.get(k) for k in ("holder", "holder_name", "expires_at")}
        if kind == "place":
            return PlaceLeased(f"place {resource_id} is being refined by another agent", **extra)
        if beside is not None:
            return GatewayBusy(
                f"gateway {beside} beside gateway {resource_id} (in its wall, within "
                f"{BESIDE_M} m) is reserved by another agent: they are reserved as one",
                **extra)
        return GatewayBusy(f"gateway {resource_id} is reserved by another agent", **extra)

    def _ttl(self, kind: LeaseKind) -> float:
        return self.settings.lease_ttl_s if kind == "place" else self.settings.reservation_ttl_s

    def acquire(self, kind: LeaseKind, resource_id: int, agent_id: int) -> LeaseGrant:
        """Grant the lease if it is free, expired or held by a lost agent (or by the caller).

        Exactly one of any number of concurrent claims wins: the conditional UPDATE below is
        the whole decision, and the database applies it to the row one claim at a time.
        """
        now = self.clock()
        ttl = self._ttl(kind)
        conflict: Exception = PlaceLeased("taken")
        with self.tx() as s:
            me = s.get(Agent, agent_id, with_for_update={"key_share": True})
            if me is None:
                raise NotFound(f"no agent {agent_id}")
            if me.commanded == "halted":
                raise Halted("a halted agent gets no new leases; resume it first")
            beside = self._reserved_beside(s, resource_id, agent_id, now) \
                if kind == "gateway" else None
            if beside is not None:
                other, held = beside
                self.metrics.lease_conflicts.labels(kind).inc()
                raise self._conflict(kind, held, resource_id, beside=other)
            lost = select(Agent.id).where(
                or_(Agent.last_seen.is_(None), Agent.last_seen < self._cutoff(now))
            )
            at = self._at(now)
            row = s.execute(
                update(Lease)
                .where(
                    Lease.kind == kind,
                    Lease.resource_id == resource_id,
                    or_(
                        Lease.holder_id.is_(None),
                        Lease.expires_at <= at,
                        Lease.holder_id == agent_id,
                        Lease.holder_id.in_(lost),
                    ),
                )
                .values(holder_id=agent_id, fencing=Lease.fencing + 1, expires_at=at + ttl,
                        granted_at=at)
                .returning(Lease.fencing, Lease.expires_at),
                execution_options={"synchronize_session": False},
            ).first()
            if row is None:
                current = self._leases(s, kind, [resource_id], now)
                if resource_id not in current:
                    raise NotFound(f"no {kind} {resource_id}")
                conflict = self._conflict(kind, current[resource_id], resource_id)
        if row is None:
            self.metrics.lease_conflicts.labels(kind).inc()
            raise conflict
        self.metrics.leases_granted.labels(kind).inc()
        return self._granted("granted", kind, resource_id, agent_id, row[0], row[1], ttl)

    def _reserved_beside(self, s: Session, gateway_id: int, agent_id: int, now: float
                         ) -> tuple[int, LeasePublic] | None:
        """A gateway beside gateway ``gateway_id`` in one of its places' frames
        (``shared.doorways.beside``: in its wall, within 2 m along it), reserved by another
        agent, with the reservation; None when there is none. Doorways beside each other are
        reserved as one: a robot whose belief is a door's spacing off along the wall crosses
        the doorway beside the one it holds, and there would meet a robot holding that one.
        The places' rows are locked first (in id order), so that of two claims on doorways
        beside each other one decides after the other has (SQLite: BEGIN IMMEDIATE)."""
        g = s.get(Gateway, gateway_id)
        if g is None:
            return None  # the claim itself answers NotFound
        points = {g.place_a: (g.x, g.y)}
        if g.place_b is not None and g.x_b is not None and g.y_b is not None:
            points[g.place_b] = (g.x_b, g.y_b)
        places = sorted(points)
        s.execute(select(Place.id).where(Place.id.in_(places)).order_by(Place.id)
                  .with_for_update()).all()
        near: list[int] = []
        for h in s.scalars(select(Gateway).where(
                Gateway.id != gateway_id,
                or_(Gateway.place_a.in_(places), Gateway.place_b.in_(places)))):
            # the frames of two places share their axes: one direction serves in both
            direction = g.direction if g.direction is not None else h.direction
            for place, (x, y) in points.items():
                at = ((h.x, h.y) if h.place_a == place else
                      (h.x_b, h.y_b) if h.place_b == place else (None, None))
                if at[0] is None or at[1] is None:
                    continue
                if beside(at[0] - x, at[1] - y, direction):
                    near.append(h.id)
                    break
        if not near:
            return None
        for hid, held in sorted(self._leases(s, "gateway", near, now).items()):
            if held is not None and held.holder != agent_id:
                return hid, held
        return None

    def _granted(self, event: str, kind: LeaseKind, resource_id: int, agent_id: int,
                 fencing: Any, expires_at: Any, ttl: float) -> LeaseGrant:
        when = domain.to_datetime(float(expires_at))
        assert when is not None
        grant = LeaseGrant(kind=kind, resource_id=resource_id, holder=agent_id,
                           fencing=int(fencing), expires_at=when, ttl_s=ttl)
        self.hub.event({"type": "lease", "event": event, **grant.model_dump(mode="json")})
        return grant

    def renew(self, kind: LeaseKind, resource_id: int, agent_id: int) -> LeaseGrant:
        """Extend the caller's live lease by its TTL; LeaseExpired once it lapsed."""
        now = self.clock()
        ttl = self._ttl(kind)
        conflict: Exception = LeaseExpired("lapsed")
        with self.tx() as s:
            row = s.execute(
                update(Lease)
                .where(
                    Lease.kind == kind,
                    Lease.resource_id == resource_id,
                    Lease.holder_id == agent_id,
                    Lease.expires_at > self._at(now),
                )
                .values(expires_at=self._at(now) + ttl)
                .returning(Lease.fencing, Lease.expires_at),
                execution_options={"synchronize_session": False},
            ).first()
            if row is None:
                current = self._leases(s, kind, [resource_id], now)
                if resource_id not in current:
                    raise NotFound(f"no {kind} {resource_id}")
                held = current[resource_id]
                if held is not None and held.holder != agent_id:
                    conflict = self._conflict(kind, held, resource_id)
                else:
                    conflict = LeaseExpired(f"your lease on {kind} {resource_id} lapsed")
        if row is None:
            raise conflict
        return self._granted("renewed", kind, resource_id, agent_id, row[0], row[1], ttl)

    def release(self, kind: LeaseKind, resource_id: int, agent_id: int) -> None:
        """Give the lease up; a release by anyone but the holder is ignored (stale release)."""
        now = self.clock()
        with self.tx() as s:
            if s.get(Lease, (kind, resource_id)) is None:
                raise NotFound(f"no {kind} {resource_id}")
            done = s.execute(
                update(Lease)
                .where(
                    Lease.kind == kind,
                    Lease.resource_id == resource_id,
                    Lease.holder_id == agent_id,
                )
                .values(holder_id=None, expires_at=self._at(now))
                .returning(Lease.fencing),
                execution_options={"synchronize_session": False},
            ).first()
        if done is not None:
            self.hub.event({"type": "lease", "event": "released", "kind": kind,
                            "resource_id": resource_id, "holder": None})

    def list_leases(self, agent_id: int | None = None) -> list[LeasePublic]:
        """Every live lease and reservation (an agent sees only its own)."""
        now = self.clock()
        with self._sessions() as s:
            q = (
                select(Lease, Agent)
                .join(Agent, Agent.id == Lease.holder_id)
                .where(self._held(now))
                .order_by(Lease.kind, Lease.resource_id)
            )
            if agent_id is not None:
                q = q.where(Lease.holder_id == agent_id)
            out = [self._lease_public(lease, a, True) for lease, a in s.execute(q).tuples()]
        return [x for x in out if x is not None]

    def revoke_lease(self, kind: LeaseKind, resource_id: int) -> LeasePublic | None:
        """The operator takes a lease or reservation back from whoever holds it (the
        holder's next renewal or write is refused; its fencing number is stale from the next
        grant on). The lease as it was, or None when nobody held it."""
        now = self.clock()
        with self.tx() as s:
            found = s.execute(
                select(Lease, Agent, self._held(now))
                .outerjoin(Agent, Agent.id == Lease.holder_id)
                .where(Lease.kind == kind, Lease.resource_id == resource_id)
                .with_for_update(of=Lease)
            ).tuples().first()
            if found is None:
                raise NotFound(f"no {kind} {resource_id}")
            lease, holder, held = found
            was = self._lease_public(lease, holder, bool(held))
            lease.holder_id = None
            lease.expires_at = now
        if was is not None:
            log.info("operator revoked %s %d from agent %s", kind, resource_id, was.holder_name)
            msg = {"type": "lease", "event": "revoked", "kind": kind,
                   "resource_id": resource_id, "holder": None}
            self.hub.event(msg)
            self.hub.to_agent(int(was.holder or 0), msg)
        return was

    def revoke_agent(self, agent_id: int) -> AgentPublic:
        """The agent's token stops working (401 on every route, on every server within
        TOUCH_INTERVAL_S, here at once) and what it held is released; it must be registered
        anew under another name to come back."""
        now = self.clock()
        with self.tx() as s:
            a = s.get(Agent, agent_id, with_for_update={"key_share": True})
            if a is None:
                raise NotFound(f"no agent {agent_id}")
            # a value no token hashes to (hashes are 64 hex digits), unique per agent
            a.token_hash = f"{REVOKED_PREFIX}{agent_id}"
            self._release_all(s, agent_id, now)
            public = self._agent_public(a, now)
        self._tokens = {k: v for k, v in self._tokens.items() if v[0] != agent_id}
        self._touched.pop(agent_id, None)
        self.refused[agent_id] = REVOKED_DETAIL
        self.live.forget(agent_id)
        log.info("operator revoked the token of agent %s", public.name)
        # its open sessions, here and on every server, are closed (4401): it must stop
        self.hub.to_agent(agent_id, {"type": "revoked", "detail": REVOKED_DETAIL})
        self.hub.event({"type": "agent", "agent": public.model_dump(mode="json")})
        return public

    # --- live views ------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """Everything an operator's live feed starts from."""
        return {
            "type": "snapshot",
            "agents": [a.model_dump(mode="json") for a in self.list_agents()],
            "places": [p.model_dump(mode="json") for p in self.list_places()],
            "gateways": [g.model_dump(mode="json") for g in self.list_gateways()],
            "leases": [x.model_dump(mode="json") for x in self.list_leases()],
            "connected": sorted(self.hub.connected_agents()),
        }

    def check_database(self) -> None:
        """Raise if the database does not answer."""
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))


def _state_values(body: AgentStateIn) -> dict[str, Any]:
    """The fields a state report sets (battery and status only when given)."""
    values: dict[str, Any] = {"mode": body.mode, "place_id": body.place_id, "x": body.x,
                              "y": body.y, "theta": body.theta}
    if body.battery is not None:
        values["battery"] = body.battery
    if body.status is not None:
        values["status"] = dict(body.status)
    return values


def _decode(m: MapVersion) -> tuple[bytes, OccupancyGrid]:
    """A stored version's raw int8 cells and its grid."""
    raw = zlib.decompress(m.cells)
    cells = np.frombuffer(raw, dtype=np.int8).reshape(m.height, m.width)
    return raw, OccupancyGrid.from_int8(cells, m.resolution, (m.origin_x, m.origin_y), m.yaw)


def _when(t: float) -> datetime:
    """Epoch seconds as the API's UTC datetime."""
    when = domain.to_datetime(t)
    assert when is not None
    return when


def _unheld(kind: LeaseKind, resource_id: int) -> Lease:
    """The lease row a new place or gateway starts with: nobody holds it, fencing 0."""
    return Lease(kind=kind, resource_id=resource_id, holder_id=None, fencing=0,
                 expires_at=0.0, granted_at=0.0)
