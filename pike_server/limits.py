"""Rate limits and quotas: token buckets, in the database or in this process.

Each (what, who) pair has a bucket holding up to a minute's allowance, refilled continuously
at that allowance per minute; a request takes its cost (1, or its bytes) or is refused with
the seconds until the bucket would hold it (answered 429 with ``Retry-After``).

* :class:`SharedLimiter` keeps the buckets in the database (table ``rate_buckets``): a limit
  holds across every server process on one database (``pike serve --workers N``, or several
  servers on one Postgres). Each take is one conditional upsert, judged by the database's clock
  inside the statement on Postgres. It serves the per-credential limits (registrations,
  places, map versions and bytes), which cost a write anyway.
* :class:`Limiter` keeps them in this process. It serves what must not cost a database write:
  failed authentications per client address (anyone can send those, as fast as they like).
  That limit is per process, so with N server processes an address gets at most N times
  the setting before it is slowed down.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

from sqlalchemy import Engine, case, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.sql.elements import ColumnElement

from pike_server.models import RateBucket
from shared.errors import TooManyRequests

#: buckets kept before full (idle) ones are dropped: memory stays bounded whoever knocks.
MAX_BUCKETS = 10_000


class Limiter:
    """Token buckets keyed by (what, who), all on one clock (seconds)."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self._buckets: dict[tuple[str, str], tuple[float, float]] = {}  # (tokens, at)
        self._lock = threading.Lock()

    def _level(self, key: tuple[str, str], per_minute: float, now: float) -> float:
        tokens, at = self._buckets.get(key, (per_minute, now))
        return min(per_minute, tokens + max(0.0, now - at) * per_minute / 60.0)

    def wait_s(self, what: str, who: str, per_minute: float, cost: float = 1.0) -> float:
        """Seconds until ``cost`` fits in the bucket (0: it fits now); takes nothing."""
        with self._lock:
            level = self._level((what, who), per_minute, self.clock())
        return 0.0 if level >= cost else (cost - level) * 60.0 / per_minute

    def take(self, what: str, who: str, per_minute: float, cost: float = 1.0) -> None:
        """Take ``cost`` from (what, who)'s bucket, or raise TooManyRequests (taking
        nothing) with the seconds to wait. A cost over a whole minute's allowance is
        refused for good, as what it is."""
        _whole_minute(what, per_minute, cost)
        key = (what, who)
        with self._lock:
            now = self.clock()
            level = self._level(key, per_minute, now)
            if level < cost:
                raise _refusal(what, per_minute, cost, level)
            if len(self._buckets) >= MAX_BUCKETS and key not in self._buckets:
                self._prune(now)
            self._buckets[key] = (level - cost, now)

    def _prune(self, now: float) -> None:
        """Forget the buckets idle for a minute or more (refilled: forgetting them changes
        nothing), else the half idle longest."""
        idle = [k for k, (_, at) in self._buckets.items() if now - at >= 60.0]
        if not idle:
            idle = sorted(self._buckets, key=lambda k: self._buckets[k][1])
            idle = idle[: len(idle) // 2]
        for k in idle:
            del self._buckets[k]


def _whole_minute(what: str, per_minute: float, cost: float) -> None:
    """Refuse for good a cost over a whole minute's allowance."""
    if cost > per_minute:
        raise TooManyRequests(f"{what}: {cost:g} at once is over the {per_minute:g} a "
                              "minute allowed", retry_after_s=60)


def _refusal(what: str, per_minute: float, cost: float, level: float) -> TooManyRequests:
    wait = (cost - level) * 60.0 / per_minute
    return TooManyRequests(f"{what}: over {per_minute:g} a minute; try again in {wait:.1f} s",
                           retry_after_s=max(1, math.ceil(wait)))


class SharedLimiter:
    """Token buckets keyed by (what, who) in the database's ``rate_buckets`` table, so that a
    limit holds across server processes. ``at()`` is the moment a statement judges by (the
    database's clock inside the statement on Postgres; ``Pike._at``)."""

    def __init__(self, engine: Engine, at: Callable[[], ColumnElement[float]]) -> None:
        self._engine = engine
        self._at = at
        self._insert: Any = (postgresql.insert if engine.dialect.name == "postgresql"
                             else sqlite.insert)

    @staticmethod
    def _level(per_minute: float, now: ColumnElement[float]) -> ColumnElement[float]:
        """The bucket's level now: what it held, refilled since, at most a minute's worth."""
        refilled = RateBucket.tokens + (now - RateBucket.at) * (per_minute / 60.0)
        return case((refilled > per_minute, per_minute), else_=refilled)

    def wait_s(self, what: str, who: str, per_minute: float, cost: float = 1.0) -> float:
        """Seconds until ``cost`` fits in the bucket (0: it fits now); takes nothing."""
        with self._engine.connect() as conn:
            level = conn.execute(
                select(self._level(per_minute, self._at()))
                .where(RateBucket.what == what, RateBucket.who == who)
            ).scalar()
        level = per_minute if level is None else float(level)
        return 0.0 if level >= cost else (cost - level) * 60.0 / per_minute

    def take(self, what: str, who: str, per_minute: float, cost: float = 1.0) -> None:
        """Take ``cost`` from (what, who)'s bucket in one statement (a new bucket starts
        full), or raise TooManyRequests (taking nothing) with the seconds to wait."""
        _whole_minute(what, per_minute, cost)
        now = self._at()
        level = self._level(per_minute, now)
        stmt = self._insert(RateBucket).values(what=what, who=who, tokens=per_minute - cost,
                                               at=now)
        stmt = stmt.on_conflict_do_update(
            index_elements=[RateBucket.what, RateBucket.who],
            set_={"tokens": level - cost, "at": now},
            where=level >= cost,
        ).returning(RateBucket.tokens)
        with self._engine.begin() as conn:
            taken = conn.execute(stmt).first()
        if taken is None:
            wait = self.wait_s(what, who, per_minute, cost)
            raise _refusal(what, per_minute, cost, cost - wait * per_minute / 60.0)
