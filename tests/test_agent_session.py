"""The agent's server session (aike_agent/session.py) against a stub server: a reservation given
back while its renewal is in flight is not taken for one lost (the renewal's answer, "lapsed",
came from the release itself). No server timing is asserted: the stub answers in the order the
agent's calls reach it."""

from __future__ import annotations

import threading
from datetime import UTC, datetime, timedelta
from typing import Any

from aike_agent.agent import FleetAgent
from aike_agent.client import Lease
from aike_agent.robot.sim import SimRobot
from shared.errors import LeaseExpired
from shared.rosmap import load_world

#: A bound on a hung test only (how long the stub's renewal waits for a release to overtake
#: it); nothing asserts how long anything took.
HANG_S = 5.0


class StubServer:
    """Just what a heartbeat and a release call: a renewal answers only once a release came
    or ``HANG_S`` passed, and "lapsed" when the reservation was given back meanwhile."""

    def __init__(self) -> None:
        self.renewing = threading.Event()
        self.released = threading.Event()
        self.calls: list[str] = []

    def put_state(self, *_a: Any, **_kw: Any) -> None:
        self.calls.append("state")

    def renew_lease(self, pid: int) -> Lease:  # no lease is held here
        raise AssertionError(f"no lease {pid} to renew")

    def renew_reservation(self, gid: int) -> Lease:
        self.calls.append("renew")
        self.renewing.set()
        if self.released.wait(HANG_S):
            raise LeaseExpired(f"your lease on gateway {gid} lapsed")
        return Lease("gateway", gid, 1, datetime.now(UTC) + timedelta(seconds=15.0), 15.0)

    def release_gateway(self, gid: int) -> None:
        self.calls.append("release")
        self.released.set()


def test_a_reservation_given_back_during_its_renewal_is_not_lost() -> None:
    stub = StubServer()
    agent = FleetAgent(stub, 1, "giver", SimRobot(load_world("gateway"), seed=0),  # type: ignore[arg-type]
                       clock=lambda: 0.0)
    agent.held_reservations.add(5)
    agent.control.held("gateway", 5, 0.0)
    beat = threading.Thread(target=agent.heartbeat, daemon=True)
    beat.start()
    assert stub.renewing.wait(60.0), "the heartbeat never renewed"
    give_back = threading.Thread(target=agent._release_gateway, args=(5,), daemon=True)  # noqa: SLF001
    give_back.start()
    beat.join(60.0)
    give_back.join(60.0)
    assert not beat.is_alive() and not give_back.is_alive()
    # the release waited for the renewal's answer, which was a renewal, not a lapse
    assert stub.calls == ["state", "renew", "release"]
    assert agent.control.why_still() is None, agent.control.why_still()  # nothing lost
