"""The agent's right to move, and the guard that keeps the robot still without it.

Safety lives below the behaviours (as nav2's collision monitor sits under every controller):
whatever a mode wants, :class:`GuardedRobot` lets the robot move only while

* the operator's commanded state is *running* (not paused, not halted, no new order waiting);
* the server link is live: the server *answered* a message the agent sent at most
  ``Deadlines.link_s`` ago (an ``ack`` to a state message, an HTTP answer); a websocket
  ``send()`` that succeeds proves nothing (it only fills a kernel buffer);
* every refinement token the agent holds was confirmed by the server (granted or renewed) at
  most ``Deadlines.lease_s`` ago, and every gateway reservation at most ``Deadlines.doorway_s``
  ago (a robot in a doorway must know the doorway is still its own).

A proof is dated by when its request was *sent* (the server cannot have answered for a later
moment), on an injected clock: ``time.monotonic`` on a robot, the simulator's clock in tests.
A lease or reservation the server says is gone (lapsed, taken) is lost for good: the mode ends
(:class:`RightLost`). Motion under way stops at once: the robot's own ``interrupt`` hook (the
simulator polls it every centimetre), and a watchdog thread that calls ``stop()`` for robots
without one.

Exceptions raised from a robot call unwind whatever behaviour made it::

    Stop                 the mode must end now
    ├── HaltedError      the operator halted the agent
    ├── Revoked          the server takes the agent's token no more (revoked, expired):
    │                    nothing it does will be answered again, so it never moves again
    ├── RightLost        a lease or reservation is gone for good
    └── Preempted        a new order waits
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from aike_agent.robot.base import MoveResult, Robot, SonarReading
from aike_agent.robot.corrected import CorrectedRobot

Clock = Callable[[], float]


class Stop(Exception):
    """The current mode must end now (base of the reasons below)."""


class HaltedError(Stop):
    """The operator halted the agent: leave the mode."""


class Revoked(Stop):
    """The server refuses the agent's token (the operator revoked it, or it expired): the
    agent has no right to move any more, nor will it get one; it must end."""


class RightLost(Stop):
    """A lease or reservation the agent worked under is gone (lapsed, or taken by another)."""


class Preempted(Stop):
    """The operator gave a new order: end this mode, take that one up."""


@dataclass(frozen=True)
class Deadlines:
    """How old (seconds, on the agent's clock) the newest server answer may be for motion."""

    #: any answer from the server: the link is live.
    link_s: float = 3.0
    #: the renewal answer of each held gateway reservation (the robot may be in a doorway).
    doorway_s: float = 2.0
    #: the renewal answer of each held refinement token (place lease).
    lease_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("link_s", "doorway_s", "lease_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"deadline {name} must be a positive number of seconds")


@dataclass(frozen=True)
class Order:
    """An operator's order as the session delivers it."""

    mode: str
    goal: int | None
    goal_name: str | None
    version: int

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> Order | None:
        """The order in a session message, or None when it is not a well-formed one."""
        mode, version, goal = msg.get("mode"), msg.get("version"), msg.get("goal")
        if mode not in ("explore", "navigate", "refine") or not isinstance(version, int):
            return None
        if goal is not None and not isinstance(goal, int):
            return None
        name = msg.get("goal_name")
        return cls(str(mode), goal, name if isinstance(name, str) else None, version)


@dataclass
class Control:
    """The commanded state, the right to move and a waiting order; thread-safe.

    ``interrupt()`` says whether motion must stop now; ``checkpoint()`` holds while it may not
    move (paused, link or lease stale) and raises a :class:`Stop` when the mode must end."""

    clock: Clock = time.monotonic
    deadlines: Deadlines = field(default_factory=Deadlines)
    state: str = "running"
    _heard_at: float | None = None
    _leases: dict[int, float] = field(default_factory=dict)
    _reservations: dict[int, float] = field(default_factory=dict)
    _lost: str | None = None
    _revoked: str | None = None
    _order: Order | None = None
    #: why a checkpoint holds the agent still right now (None: it is not holding).
    holding: str | None = None
    _cv: threading.Condition = field(default_factory=threading.Condition)

    # --- what the server says --------------------------------------------------------------
    def set(self, state: str) -> None:
        """The commanded state (running / paused / halted)."""
        with self._cv:
            self.state = state
            self._cv.notify_all()

    def heard(self, sent_at: float) -> None:
        """The server answered a message sent at ``sent_at``: the link was live then."""
        with self._cv:
            if self._heard_at is None or sent_at > self._heard_at:
                self._heard_at = sent_at
            self._cv.notify_all()

    def held(self, kind: str, resource_id: int, sent_at: float) -> None:
        """A lease (``place``) or reservation (``gateway``) granted or renewed by an answer to
        a request sent at ``sent_at``."""
        with self._cv:
            table = self._leases if kind == "place" else self._reservations
            table[resource_id] = max(sent_at, table.get(resource_id, -math.inf))
            if self._heard_at is None or sent_at > self._heard_at:
                self._heard_at = sent_at
            self._cv.notify_all()

    def released(self, kind: str, resource_id: int) -> None:
        """The agent gave it back (or never held it): no proof needed for it any more."""
        with self._cv:
            (self._leases if kind == "place" else self._reservations).pop(resource_id, None)
            self._cv.notify_all()

    def lost(self, kind: str, resource_id: int, why: str) -> None:
        """The server says the lease or reservation is gone: the mode must end."""
        with self._cv:
            (self._leases if kind == "place" else self._reservations).pop(resource_id, None)
            what = "refinement token of place" if kind == "place" else "reservation of gateway"
            self._lost = self._lost or f"lost the {what} {resource_id}: {why}"
            self._cv.notify_all()

    def revoke(self, why: str) -> None:
        """The server refuses the agent's token: no motion from now on, for good (a new
        mode does not lift it); the mode ends at once."""
        with self._cv:
            self._revoked = self._revoked or why
            self._cv.notify_all()

    @property
    def revoked(self) -> str | None:
        """Why the server refuses the agent's token (None: it does not)."""
        with self._cv:
            return self._revoked

    def order(self, order: Order) -> None:
        """A new order waits: the current mode ends at its next checkpoint."""
        with self._cv:
            self._order = order
            self._cv.notify_all()

    def take_order(self) -> Order | None:
        """The waiting order, if any (it waits no more)."""
        with self._cv:
            order, self._order = self._order, None
            return order

    def wait_for_order(self, timeout_s: float) -> Order | None:
        """The next order, once one waits and the agent is not halted (an order lifts a
        halt on the server, which says so first); None after ``timeout_s`` (wall time)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._order is None or self.state == "halted" or self._revoked is not None:
                if self._revoked is not None:
                    return None  # an agent whose token is refused takes up no order
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)
            order, self._order = self._order, None
            return order

    def new_mode(self) -> None:
        """A mode starts: what the last one lost does not stop this one."""
        with self._cv:
            self._lost = None

    @property
    def heard_at(self) -> float | None:
        """When (agent clock) the newest message the server answered was sent."""
        with self._cv:
            return self._heard_at

    def confirmed_at(self, kind: str, resource_id: int) -> float | None:
        """When (agent clock) the request that last confirmed a held lease (``place``) or
        reservation (``gateway``) was sent; None when none is held."""
        with self._cv:
            return (self._leases if kind == "place" else self._reservations).get(resource_id)

    @property
    def pending_order(self) -> Order | None:
        with self._cv:
            return self._order

    # --- what the agent may do ---------------------------------------------------------------
    def why_still(self) -> str | None:
        """Why the robot may not move now (None: it may)."""
        with self._cv:
            return self._why_still_locked(self.clock())

    def _why_still_locked(self, now: float) -> str | None:
        if self._revoked is not None:
            return self._revoked
        if self.state != "running":
            return self.state
        if self._lost is not None:
            return self._lost
        if self._order is not None:
            return "a new order"
        d = self.deadlines
        if self._heard_at is None or now - self._heard_at > d.link_s:
            return "no answer from the server"
        for pid, at in self._leases.items():
            if now - at > d.lease_s:
                return f"the token of place {pid} is not confirmed"
        for gid, at in self._reservations.items():
            if now - at > d.doorway_s:
                return f"the reservation of gateway {gid} is not confirmed"
        return None

    def interrupt(self) -> bool:
        """True when motion must stop now."""
        return self.why_still() is not None

    def _raise_if_over(self) -> None:
        if self._revoked is not None:
            raise Revoked(self._revoked)
        if self.state == "halted":
            raise HaltedError()
        if self._lost is not None:
            raise RightLost(self._lost)
        if self._order is not None:
            raise Preempted()

    def checkpoint(self, timeout_s: float | None = None) -> None:
        """Hold while the robot may not move; raise :class:`Stop` when the mode must end.
        With ``timeout_s``, return after that long (wall time) even when still held."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cv:
            try:
                while True:
                    self._raise_if_over()
                    why = self._why_still_locked(self.clock())
                    if why is None:
                        return
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return
                    self.holding = why
                    self._cv.wait(0.1 if left is None else min(left, 0.1))
            finally:
                self.holding = None

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (wall time: another robot or agent needs it), raising
        :class:`Stop` at once when the mode must end meanwhile."""
        deadline = time.monotonic() + seconds
        with self._cv:
            while True:
                self._raise_if_over()
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._cv.wait(left)

    def over(self) -> bool:
        """Whether the mode must end (revoked, halted, a right lost, a new order)."""
        with self._cv:
            try:
                self._raise_if_over()
            except Stop:
                return True
            return False


#: How often the watchdog looks at the right while a motion is under way (wall seconds).
WATCHDOG_PERIOD_S = 0.05


class GuardedRobot(CorrectedRobot):
    """The robot as every behaviour sees it: dead reckoning with corrections, and no motion
    (nor sensing for a scan) without the right to move. Each call first passes the
    ``control``'s checkpoint (holding while paused or stale, raising :class:`Stop` when the
    mode must end); motion under way stops the moment ``control.interrupt()`` turns true."""

    def __init__(self, inner: Robot, control: Control) -> None:
        super().__init__(inner)
        self.control = control
        self._moving = threading.Event()
        self._closed = threading.Event()
        if hasattr(inner, "interrupt"):
            inner.interrupt = control.interrupt  # polled during motion (the simulator)
            self._watchdog: threading.Thread | None = None
        else:  # a robot that does not poll: stop it from outside
            self._watchdog = threading.Thread(target=self._watch, daemon=True,
                                              name="aike-motion-guard")
            self._watchdog.start()

    def _watch(self) -> None:
        while not self._closed.wait(WATCHDOG_PERIOD_S):
            if self._moving.is_set() and self.control.interrupt():
                self.inner.stop()

    def sense(self) -> list[SonarReading]:
        self.control.checkpoint()
        return self.inner.sense()

    def move(self, distance_m: float) -> MoveResult:
        self.control.checkpoint()
        self._moving.set()
        try:
            return self.inner.move(distance_m)
        finally:
            self._moving.clear()

    def rotate(self, angle_rad: float) -> float:
        self.control.checkpoint()
        self._moving.set()
        try:
            return self.inner.rotate(angle_rad)
        finally:
            self._moving.clear()

    def close(self) -> None:
        self._closed.set()
        super().close()


__all__ = [
    "Control",
    "Deadlines",
    "GuardedRobot",
    "HaltedError",
    "Order",
    "Preempted",
    "Revoked",
    "RightLost",
    "Stop",
]
