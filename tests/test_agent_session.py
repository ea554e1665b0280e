"""The agent's server session (aike_agent/session.py) against a stub server: a reservation given
back while its renewal is in flight is not taken for one lost (the renewal's answer, "lapsed",
came from the release itself). Proved by event order, with no timing window: the stub's
renewal answers only once the release has either reached the server (it overtook the renewal:
the renewal answers "lapsed") or is seen waiting for the renewal to end (the agent's heartbeat
lock found held); no server timing is asserted."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta
from typing import Any

from aike_agent.agent import FleetAgent
from aike_agent.client import Lease
from aike_agent.robot.sim import SimRobot
from shared.errors import LeaseExpired
from shared.rosmap import load_world

#: A bound on a hung test only: nothing asserts how long anything took.
HANG_S = 60.0


class WatchedLock:
    """A lock that tells when a thread found it held and had to wait (``contended``): the
    event that proves a caller is queued behind the holder, with no clock."""

    def __init__(self, contended: threading.Event) -> None:
        self._lock = threading.Lock()
        self.contended = contended

    def __enter__(self) -> WatchedLock:
        if not self._lock.acquire(blocking=False):
            self.contended.set()
            self._lock.acquire()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._lock.release()


class StubServer:
    """Just what a heartbeat and a release call. A renewal answers once the release has come
    (then "lapsed": the reservation was given back meanwhile) or is queued behind it
    (``settled``, set by the agent's lock or by the release); which came first is recorded."""

    def __init__(self) -> None:
        self.renewing = threading.Event()
        self.released = threading.Event()
        self.settled = threading.Event()  # the release arrived, or waits behind the renewal
        self.calls: list[str] = []
        self.seen_by_renewal: str | None = None

    def put_state(self, *_a: Any, **_kw: Any) -> None:
        self.calls.append("state")

    def renew_lease(self, pid: int) -> Lease:  # no lease is held here
        raise AssertionError(f"no lease {pid} to renew")

    def renew_reservation(self, gid: int) -> Lease:
        self.calls.append("renew")
        self.renewing.set()
        if not self.settled.wait(HANG_S):
            self.seen_by_renewal = "nothing (hung)"
            raise AssertionError("the release neither came nor waited")
        if self.released.is_set():
            self.seen_by_renewal = "release"
            raise LeaseExpired(f"your lease on gateway {gid} lapsed")
        self.seen_by_renewal = "release waiting"
        return Lease("gateway", gid, 1, datetime.now(UTC) + timedelta(seconds=15.0), 15.0)

    def release_gateway(self, gid: int) -> None:
        self.calls.append("release")
        self.released.set()
        self.settled.set()


def test_a_reservation_given_back_during_its_renewal_is_not_lost() -> None:
    stub = StubServer()
    agent = FleetAgent(stub, 1, "giver", SimRobot(load_world("gateway"), seed=0),  # type: ignore[arg-type]
                       clock=lambda: 0.0)
    agent._beat = WatchedLock(stub.settled)  # type: ignore[assignment]  # noqa: SLF001
    agent.held_reservations.add(5)
    agent.control.held("gateway", 5, 0.0)
    beat = threading.Thread(target=agent.heartbeat, daemon=True)
    beat.start()
    assert stub.renewing.wait(HANG_S), "the heartbeat never renewed"
    # the renewal is in flight (the stub holds its answer): give the reservation back now
    give_back = threading.Thread(target=agent._release_gateway, args=(5,), daemon=True)  # noqa: SLF001
    give_back.start()
    beat.join(HANG_S)
    give_back.join(HANG_S)
    assert not beat.is_alive() and not give_back.is_alive()
    # the release queued behind the renewal in flight (it did not overtake it), so the
    # renewal's answer was a renewal, not a lapse, and the release came after it
    assert stub.seen_by_renewal == "release waiting"
    assert stub.calls == ["state", "renew", "release"]
    assert agent.control.why_still() is None, agent.control.why_still()  # nothing lost
