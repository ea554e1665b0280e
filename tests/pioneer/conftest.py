"""Pioneer test fixtures: a small world, a simulator, an emulator on a free port."""

from __future__ import annotations

import numpy as np
import pytest

from aike_agent.robot.pioneer import PioneerConfig, PioneerRobot
from aike_agent.robot.pioneer.emulator import PioneerEmulator
from aike_agent.robot.sim import SimRobot
from shared.world import World

from .stepped import stepped_robot

TIME_SCALE = 5.0
#: A bound on a hang (wall seconds), never a timing: every wait here is for an event (a SIP, a
#: command the emulator logged, a count reaching a value) and fails only if it never comes.
#: The emulator runs in wall-clock ticks, so how soon it comes depends on the machine's load.
HANG_S = 60.0


def box_world(size_m: float = 6.0, res: float = 0.05) -> World:
    """A closed square room, walls 0.1 m thick: the interior spans [0.1, size - 0.1]."""
    n = round(size_m / res)
    occ = np.zeros((n, n), dtype=bool)
    occ[:2, :] = occ[-2:, :] = occ[:, :2] = occ[:, -2:] = True
    return World(occ, res, name="box", default_start=(size_m / 2, size_m / 2))


@pytest.fixture
def world() -> World:
    return box_world()


@pytest.fixture
def make_emulator(world):
    """Start emulators (TCP on a free port, optionally a pty); all stopped at teardown."""
    started: list[PioneerEmulator] = []

    def make(start=(3.0, 3.0), pty=False, tcp=True, noise="none", **kw) -> PioneerEmulator:
        kw.setdefault("time_scale", TIME_SCALE)
        emu = PioneerEmulator(SimRobot(world, start, noise=noise, seed=1), **kw)
        emu.start(port=0 if tcp else None, pty=pty)
        started.append(emu)
        return emu

    yield make
    for emu in started:
        emu.stop()


@pytest.fixture
def stepped(world):
    """Emulators on a stepped clock (simulated time; see tests/pioneer/stepped.py), each with
    a driver connected: ``make(...) -> (emulator, robot, port)``; closed at teardown."""
    robots: list[PioneerRobot] = []

    def make(start=(3.0, 3.0), noise="none", config=None, **kw):
        emu = PioneerEmulator(SimRobot(world, start, noise=noise, seed=1), **kw)
        robot, port = stepped_robot(emu, **(config or {}))
        robots.append(robot)
        return emu, robot, port

    yield make
    for robot in robots:
        robot.close()


@pytest.fixture
def connect():
    """Connect drivers (closed at teardown). The driver's wall-clock fault limits default to a
    hang bound here: a test that is not about a silent robot must not fail because a loaded
    machine delayed a SIP or an echo; a test about one passes its own limit."""
    robots: list[PioneerRobot] = []

    def conn(url: str, **kw) -> PioneerRobot:
        kw.setdefault("answer_timeout_s", HANG_S)
        kw.setdefault("sync_timeout_s", HANG_S)
        robot = PioneerRobot.connect(url, PioneerConfig(**kw))
        robots.append(robot)
        return robot

    yield conn
    for robot in robots:
        robot.close()


def wait_until(cond, timeout_s: float = HANG_S, poll_s: float = 0.005) -> bool:
    """Poll ``cond`` until true; False only if ``timeout_s`` (wall, a hang bound) passes first.
    Callers assert the event, never how soon it came."""
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return bool(cond())
