"""Measuring a simulated robot's true motion on its own clock (simulated time), for tests
that bound how far a robot travels after it was told, or ought, to stop."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import httpx

from aike_agent.robot.base import Pose
from aike_agent.robot.sim import MAX_SPEED_MPS, MAX_TURN_RADPS, SimRobot
from tests.server.conftest import DEPENDENCY_WARNINGS

with warnings.catch_warnings():
    for _spec in DEPENDENCY_WARNINGS:
        warnings.filterwarnings("ignore", message=_spec.split(":")[1],
                                category=DeprecationWarning)
    from fastapi.testclient import TestClient

#: The requirement (issue 14): the robot stands still within this long after its deadline.
STOP_WITHIN_S = 0.5


class TickingSim(SimRobot):
    """A simulated Pioneer that records its true pose on every advance of its clock and
    calls ``on_tick`` (the test's heartbeat and fault schedule) as simulated time goes by."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.trace: list[tuple[float, Pose]] = [(0.0, self.true_pose)]
        self.on_tick: Callable[[float], None] | None = None

    def _advance(self, dt_s: float) -> None:
        super()._advance(dt_s)
        self.trace.append((self.clock_s, self.true_pose))
        if self.on_tick is not None:
            self.on_tick(self.clock_s)


def travel_after(trace: list[tuple[float, Pose]], t0: float) -> tuple[float, float, float]:
    """Path length (m), turn (rad) and the last moment of motion, after simulated time t0."""
    dist = turn = 0.0
    last_motion = t0
    prev: Pose | None = None
    for t, p in trace:
        if t < t0:
            prev = p
            continue
        if prev is not None and p != prev:
            dist += math.hypot(p.x - prev.x, p.y - prev.y)
            turn += abs((p.theta - prev.theta + math.pi) % (2 * math.pi) - math.pi)
            last_motion = t
        prev = p
    return dist, turn, last_motion


def assert_still_within_bound(trace: list[tuple[float, Pose]], deadline: float) -> None:
    dist, turn, last_motion = travel_after(trace, deadline)
    assert last_motion - deadline <= STOP_WITHIN_S, (last_motion, deadline)
    assert dist <= STOP_WITHIN_S * MAX_SPEED_MPS + 1e-9
    assert turn <= STOP_WITHIN_S * MAX_TURN_RADPS + 1e-9


class Freezable(TestClient):
    """The app in-process; once ``frozen``, no request gets an answer (as from a server
    stopped with SIGSTOP, or behind a dropped network: the call times out)."""

    frozen = False

    def request(self, *a: Any, **kw: Any) -> httpx.Response:
        if self.frozen:
            raise httpx.ReadTimeout("no answer")
        return super().request(*a, **kw)


def freeze_in_motion(robot: TickingSim, http: Freezable, after_s: float
                     ) -> Callable[[float], None]:
    """A fault schedule: the server stops answering at the first moment after ``after_s``
    of simulated time that the robot is driving (a fault in motion, not at rest)."""
    at: list[float] = []

    def fault(now: float) -> None:
        if not at and now >= after_s and len(robot.trace) > 1:
            (_, p), (_, q) = robot.trace[-2], robot.trace[-1]
            if (p.x, p.y) != (q.x, q.y):
                at.append(now)
                http.frozen = True

    return fault
