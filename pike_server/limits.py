"""Per-credential rate limits and quotas: token buckets on an injected clock.

Each (what, who) pair has a bucket holding up to a minute's allowance, refilled continuously
at that allowance per minute; a request takes its cost (1, or its bytes) or is refused with
the seconds until the bucket would hold it (answered 429 with ``Retry-After``). The buckets
live in this process: with several server processes each enforces its own share (a limit is
then at most the number of processes times the setting), which bounds abuse without a
database write per request.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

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
        if cost > per_minute:
            raise TooManyRequests(f"{what}: {cost:g} at once is over the {per_minute:g} a "
                                  "minute allowed", retry_after_s=60)
        key = (what, who)
        with self._lock:
            now = self.clock()
            level = self._level(key, per_minute, now)
            if level < cost:
                wait = (cost - level) * 60.0 / per_minute
                raise TooManyRequests(f"{what}: over {per_minute:g} a minute; try again in "
                                      f"{wait:.1f} s", retry_after_s=max(1, math.ceil(wait)))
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
