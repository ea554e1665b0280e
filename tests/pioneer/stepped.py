"""The driver against the emulator on a stepped clock (simulated time, no wall-clock ticks):
``PioneerRobot`` over the emulator's ``SteppedPort``, which advances the simulation one SIP
period whenever the driver as a whole waits for the robot: its reader thread waits to read,
and its caller waits for a SIP (or has not started its reader yet). Each SIP's answer then
reaches the robot before the next SIP, however loaded the machine: a motion's outcome is the
emulator's physics and the driver's control law, the same on every run."""

from __future__ import annotations

import threading
from typing import Any

from aike_agent.robot.pioneer import PioneerConfig, PioneerRobot
from aike_agent.robot.pioneer.emulator import PioneerEmulator, SteppedPort

#: A bound on a hang only (wall seconds): nothing here is timed.
HANG_S = 60.0


class _WatchedCondition(threading.Condition):
    """The driver's SIP condition, telling the port when a caller waits for a SIP: a waiter
    counts from ``wait`` until a ``notify_all`` (a new SIP, or a fault) wakes it."""

    def __init__(self, port: SteppedPort) -> None:
        super().__init__()
        self.port = port
        self.waiters: set[object] = set()

    def wait(self, timeout: float | None = None) -> bool:
        me = object()
        self.waiters.add(me)
        self.port.nudge()
        try:
            # the step comes by event order, not by this limit (the driver's own, passed on:
            # wall-clock: its SIP waits' hang bound, answer_timeout_s + 1 = HANG_S + 1 here)
            return super().wait(timeout)
        finally:
            self.waiters.discard(me)

    def notify_all(self) -> None:
        self.waiters.clear()  # woken: each is busy with the SIP until it waits again
        super().notify_all()


class SteppedRobot(PioneerRobot):
    """A ``PioneerRobot`` whose port steps the emulator when all of it waits for the robot."""

    def __init__(self, port: Any, url: str, config: PioneerConfig | None = None) -> None:
        super().__init__(port, url, config)
        self._cond = _WatchedCondition(port)
        port.client_waits = self._waits

    def _waits(self) -> bool:
        # before the reader thread starts the caller reads the port itself (the sync), and a
        # read that finds nothing is the caller waiting
        return self._thread is None or bool(self._cond.waiters)  # type: ignore[attr-defined]


def stepped_robot(emu: PioneerEmulator, **config: Any) -> tuple[SteppedRobot, SteppedPort]:
    """Connect a driver to ``emu`` on a stepped clock; its wall-clock fault limits are hang
    bounds (a stepped robot never goes silent unless a fault makes it)."""
    config.setdefault("answer_timeout_s", HANG_S)
    config.setdefault("sync_timeout_s", HANG_S)
    # simulated time moves by event order, never by the read timeout (pyserial's, as on any
    # wall-clock: port): it only paces the driver's reader while the driver's caller is busy
    port = SteppedPort(emu, timeout=PioneerConfig.read_timeout_s, hang_s=HANG_S)
    robot = SteppedRobot.attach(port, "stepped://emulator", PioneerConfig(**config))
    assert isinstance(robot, SteppedRobot)
    return robot, port
