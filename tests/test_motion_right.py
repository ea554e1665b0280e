"""The agent moves only while it holds the right to (``aike_agent.guard``), measured on the
simulated robot's true motion in simulated time.

Each end-to-end test runs the agent against the real app in-process, its heartbeat driven by
the simulator's clock (one state report every 0.5 s of simulated time, answered before the
simulation goes on) instead of a wall-clock thread, and the agent's clock is the simulator's:
so a deadline and the robot's travel are measured on one clock, and nothing depends on how
fast this machine runs. A fault is made at a chosen simulated moment. The bound each test
asserts is the requirement (issue 14): the robot stands still at most 0.5 s of simulated time
after its deadline, so it travels at most 0.5 s x 0.4 m/s (the Pioneer's top speed) and turns
at most 0.5 s x 100 deg/s after it.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from aike_agent.agent import FleetAgent
from aike_agent.client import AgentSession, PikeClient
from aike_agent.guard import (
    Control,
    Deadlines,
    GuardedRobot,
    HaltedError,
    Order,
    Revoked,
    RightLost,
)
from aike_agent.robot.base import scan_full_turn
from pike_server.settings import Settings
from shared.errors import LeaseExpired, StaleFencing
from shared.grid import FREE, OCCUPIED, OccupancyGrid
from shared.rosmap import load_world
from tests.server.conftest import DEPENDENCY_WARNINGS, FakeClock
from tests.simtime import (
    Freezable,
    TickingSim,
    assert_still_within_bound,
    freeze_in_motion,
    travel_after,
)

with warnings.catch_warnings():
    for _spec in DEPENDENCY_WARNINGS:
        warnings.filterwarnings("ignore", message=_spec.split(":")[1],
                                category=DeprecationWarning)
    from fastapi.testclient import TestClient

    from pike_server.app import create_app

pytestmark = [pytest.mark.filterwarnings(spec) for spec in DEPENDENCY_WARNINGS]

OP_KEY = "op-key-for-motion-tests-0123456789abcdef"
FLEET_KEY = "fleet-key-for-motion-tests-0123456789a"
BEAT_S = 0.5  # simulated seconds between heartbeats


@pytest.fixture
def server_clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def http(tmp_path: Path, server_clock: FakeClock) -> Iterator[Freezable]:
    settings = Settings(data_dir=tmp_path, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True,
                        lease_ttl_s=5.0, reservation_ttl_s=5.0)
    app = create_app(settings, clock=server_clock)
    with Freezable(app) as c:
        yield c
    app.state.pike.engine.dispose()


def _agent(http: TestClient, robot: TickingSim, name: str = "mover", **kw: Any) -> FleetAgent:
    client = PikeClient("http://testserver", http=http)
    reg = client.register(name, FLEET_KEY)
    agent = FleetAgent(client, reg.id, name, robot, clock=lambda: robot.clock_s,
                       deadlines=Deadlines(link_s=2.0, doorway_s=1.5, lease_s=3.0), **kw)
    return agent


def _beat_on_sim_time(agent: FleetAgent, robot: TickingSim,
                      fault: Callable[[float], None] | None = None) -> None:
    last = [-math.inf]

    def tick(now: float) -> None:
        if fault is not None:
            fault(now)
        if now - last[0] >= BEAT_S:
            last[0] = now
            agent.heartbeat()

    robot.on_tick = tick


def _run_until_held(agent: FleetAgent, mode: str, why: str, timeout_s: float = 120.0) -> str:
    """Run the mode in a thread until a checkpoint holds the robot still for ``why`` (an
    event, not a duration), then halt it; the mode's outcome."""
    outcome: dict[str, str] = {}
    t = threading.Thread(target=lambda: outcome.setdefault("r", agent.run(mode)), daemon=True)
    t.start()
    deadline = time.monotonic() + timeout_s  # a bound on a hung test, not a measurement
    while t.is_alive() and (agent.control.holding or "") != why:
        assert time.monotonic() < deadline, "the agent was never held still"
        time.sleep(0.01)
    agent.control.set("halted")
    t.join(timeout_s)
    assert not t.is_alive()
    return outcome["r"]


def test_an_agent_facing_a_server_that_stops_answering_stops_after_its_deadline(
        http: Freezable) -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=1)
    agent = _agent(http, robot)
    _beat_on_sim_time(agent, robot, freeze_in_motion(robot, http, after_s=20.0))
    outcome = _run_until_held(agent, "explore", "no answer from the server")
    assert outcome == "halted"
    heard = agent.control.heard_at
    assert heard is not None and http.frozen
    deadline = heard + agent.control.deadlines.link_s
    # it kept working between the last answer and the deadline (driving, or turning to scan)
    dist, turn, _ = travel_after([x for x in robot.trace if x[0] <= deadline], heard)
    assert dist + turn > 0.05
    # ... and stood still within the bound after the deadline, for good
    assert_still_within_bound(robot.trace, deadline)


class _SilentSocket:
    """A websocket whose server takes every message and never answers (a frozen server:
    the kernel buffers what is sent)."""

    def __init__(self) -> None:
        self.sent: list[str] = []

    def send(self, data: str) -> None:
        self.sent.append(data)

    def recv(self, timeout: float | None = None) -> str:
        time.sleep(min(timeout or 0.05, 0.05))
        raise TimeoutError()

    def close(self) -> None:
        pass


def test_a_websocket_that_takes_every_message_is_no_proof_of_a_live_server(
        http: Freezable) -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=2)
    agent = _agent(http, robot)
    socket = _SilentSocket()
    agent.session = AgentSession("http://testserver", agent.agent_id, "t",
                                 connect=lambda *_a, **_kw: socket).start()
    try:
        assert agent.session.connected.wait(10.0)
        # from a moment in motion, only the websocket takes messages
        _beat_on_sim_time(agent, robot, freeze_in_motion(robot, http, after_s=20.0))
        outcome = _run_until_held(agent, "explore", "no answer from the server")
    finally:
        agent.session.stop()
    assert outcome == "halted"
    states = [m for m in socket.sent if '"state"' in m]
    assert len(states) > 2  # the state went out over the websocket all along
    heard = agent.control.heard_at
    assert heard is not None
    assert_still_within_bound(robot.trace, heard + agent.control.deadlines.link_s)


def test_a_lease_lapsed_and_taken_by_another_agent_stops_the_agent_and_ends_its_mode(
        http: Freezable, server_clock: FakeClock) -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=3)
    agent = _agent(http, robot)
    other = PikeClient("http://testserver", http=http)
    other.register("other", FLEET_KEY)
    taken: dict[str, float] = {}

    def fault(now: float) -> None:
        if now >= 25.0 and not taken and agent.held_leases:
            (pid,) = agent.held_leases
            server_clock.advance(6.0)  # past the 5 s TTL: the lease lapses ...
            other.acquire_lease(pid)  # ... and another agent takes it
            taken["at"] = now

    _beat_on_sim_time(agent, robot, fault)
    outcome = agent.run("explore")  # ends by itself: no halt needed
    assert outcome.startswith("failed: lost the refinement token of place"), outcome
    assert agent.held_leases == set() and agent.held_reservations == set()
    # the next renewal (at most a heartbeat later) heard the lease was gone: stopped there
    assert_still_within_bound(robot.trace, taken["at"] + BEAT_S)
    holders = {x["holder_name"] for x in PikeClient("http://testserver", OP_KEY,
                                                      http=http).leases()}
    assert holders == {"other"}


class _UploadRefused(PikeClient):
    def post_map(self, *_a: Any, **_kw: Any) -> int:
        raise StaleFencing("fencing 1 is not the current holder's")


def test_a_map_upload_with_a_stale_fencing_number_ends_the_mode_cleanly(
        http: Freezable) -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=4)
    client = _UploadRefused("http://testserver", http=http)
    reg = client.register("uploader", FLEET_KEY)
    agent = FleetAgent(client, reg.id, "uploader", robot, clock=lambda: robot.clock_s,
                       max_steps=4)
    _beat_on_sim_time(agent, robot)
    assert agent.run("explore") == "failed: stale_fencing: fencing 1 is not the current holder's"
    assert agent.held_leases == set() and agent.mode == "idle"
    op = PikeClient("http://testserver", OP_KEY, http=http)
    assert op.leases() == []


def test_an_order_is_taken_up_without_a_restart(http: Freezable) -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=5)
    # a place in the library to be refined (its map: a small room's worth of cells)
    other = PikeClient("http://testserver", http=http)
    other.register("mapper", FLEET_KEY)
    hall = int(other.create_place("hall")["id"])
    grid = OccupancyGrid.unknown(30, 30, 0.1, (-1.5, -1.5))
    grid.data[1:-1, 1:-1] = FREE
    grid.data[[0, -1], :] = OCCUPIED
    grid.data[:, [0, -1]] = OCCUPIED
    other.post_map(hall, grid, other.acquire_lease(hall).fencing)
    other.release_lease(hall)
    agent = _agent(http, robot, name="worker", max_steps=6)
    modes: list[str] = []

    def fault(now: float) -> None:
        if now >= 10.0 and not modes:
            # mid-way through exploring: the operator orders the hall refined, as the
            # session delivers an order (the server side: tests/server/test_orders.py)
            modes.append(agent.mode)
            agent.on_message({"type": "order", "mode": "refine", "goal": hall,
                              "goal_name": "hall", "version": 1})

    _beat_on_sim_time(agent, robot, fault)
    assert agent.serve("explore") == "done"
    assert modes == ["exploring"]
    assert [(e["mode"], e["outcome"]) for e in agent.events if "outcome" in e] == [
        ("explore", "preempted"), ("refine", "done")]
    versions = PikeClient("http://testserver", OP_KEY, http=http).maps(hall)
    assert [(v["version"], v["author"]) for v in versions] == [(1, "mapper"), (2, "worker")]


def test_a_revoked_agent_stops_and_its_serve_ends(http: Freezable) -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=6)
    agent = _agent(http, robot, name="revokee")
    op = PikeClient("http://testserver", OP_KEY, http=http)
    revoked: dict[str, float] = {}

    def fault(now: float) -> None:
        if now >= 20.0 and not revoked:
            op.request("POST", f"/agents/{agent.agent_id}/revoke")
            revoked["at"] = now

    _beat_on_sim_time(agent, robot, fault)
    # it waits for orders after its mode (stay), yet ends: no order can reach it any more
    outcome = agent.serve("explore", stay=True)
    assert outcome.startswith("revoked: "), outcome
    assert agent.control.revoked is not None and agent.control.interrupt()
    # the next heartbeat's answer (401) took the right away: still from there on, for good
    assert_still_within_bound(robot.trace, revoked["at"] + BEAT_S)
    assert op.leases() == []


def test_a_revoked_right_to_move_is_not_given_back_by_a_new_mode() -> None:
    c = Control(clock=lambda: 0.0)
    c.heard(0.0)
    assert not c.interrupt()
    c.revoke("the operator revoked this agent's token")
    c.new_mode()
    c.set("running")
    assert c.why_still() == "the operator revoked this agent's token"
    with pytest.raises(Revoked):
        c.checkpoint()
    c.order(Order("explore", None, None, 9))
    assert c.wait_for_order(60.0) is None  # at once: nothing will come


def test_an_order_already_seen_is_not_taken_up_again() -> None:
    c = Control(clock=lambda: 0.0)
    agent = FleetAgent.__new__(FleetAgent)  # only on_message's order handling is used
    agent.name, agent.control, agent.order_seen = "a", c, 3
    agent.robot = GuardedRobot(TickingSim(load_world("gateway"), None), c)
    agent.on_message({"type": "order", "mode": "explore", "goal": None, "version": 3})
    assert c.pending_order is None
    agent.on_message({"type": "order", "mode": "explore", "goal": None, "version": 4})
    assert c.pending_order is not None and c.pending_order.version == 4


# --- the rules, with an injected clock -------------------------------------------------------
class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_motion_needs_a_server_answer_younger_than_the_link_deadline() -> None:
    clock = _Clock()
    c = Control(clock=clock, deadlines=Deadlines(link_s=2.0))
    assert c.why_still() == "no answer from the server"  # nothing heard yet
    c.heard(clock.now)
    assert c.why_still() is None
    clock.now += 2.0
    assert c.why_still() is None
    clock.now += 0.01
    assert c.why_still() == "no answer from the server"
    c.heard(clock.now - 5.0)  # a late answer to an old message proves nothing new
    assert c.interrupt()


def test_a_reservation_not_confirmed_within_the_doorway_deadline_stops_the_robot() -> None:
    clock = _Clock()
    c = Control(clock=clock, deadlines=Deadlines(link_s=10.0, doorway_s=1.5, lease_s=5.0))
    c.held("gateway", 7, clock.now)
    c.held("place", 1, clock.now)
    clock.now += 1.0
    c.heard(clock.now)  # the link is fine ...
    assert c.why_still() is None
    clock.now += 0.6  # ... but the reservation was last confirmed 1.6 s ago
    assert c.why_still() == "the reservation of gateway 7 is not confirmed"
    c.held("gateway", 7, clock.now)
    assert c.why_still() is None
    clock.now += 3.5
    c.heard(clock.now)
    c.held("gateway", 7, clock.now)
    assert c.why_still() == "the token of place 1 is not confirmed"
    c.released("place", 1)
    assert c.why_still() is None


def test_a_renewal_the_server_refuses_ends_the_mode() -> None:
    class Refusing:
        def renew_lease(self, pid: int) -> None:
            raise LeaseExpired(f"place {pid}: lease lapsed")

        def renew_reservation(self, gid: int) -> None:
            raise LeaseExpired(f"gateway {gid}: reservation lapsed")

    clock = _Clock()
    agent = FleetAgent.__new__(FleetAgent)
    agent.name, agent.clock = "a", clock
    agent.control = Control(clock=clock)
    agent.robot = GuardedRobot(TickingSim(load_world("gateway"), None), agent.control)
    agent.client = Refusing()  # type: ignore[assignment]
    agent.held_leases, agent.held_reservations = set(), {4}
    agent.control.heard(clock.now)
    agent.control.held("gateway", 4, clock.now)
    agent.renew_all()  # reservation failures are not swallowed
    assert agent.held_reservations == set()
    assert agent.control.interrupt()
    with pytest.raises(RightLost, match="reservation of gateway 4"):
        agent.control.checkpoint()


def test_halt_ends_a_full_turn_scan_within_one_step() -> None:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=6)
    control = Control(clock=lambda: robot.clock_s)
    control.heard(0.0)
    control.deadlines = Deadlines(link_s=1e9)
    guarded = GuardedRobot(robot, control)
    halted_at: list[float] = []

    def tick(now: float) -> None:
        if now >= 5.0 and not halted_at:
            halted_at.append(now)
            control.set("halted")

    robot.on_tick = tick
    with pytest.raises(HaltedError):
        scan_full_turn(guarded)  # a full turn takes about 25 s of simulated time
    # one sonar reading (0.28 s) or one turn increment at most: well within the 1 s asked
    assert robot.clock_s - halted_at[0] <= 1.0
    assert_still_within_bound(robot.trace, halted_at[0])


def test_a_robot_that_does_not_poll_is_stopped_by_the_watchdog() -> None:
    # a driver like the Pioneer's: move() runs until the goal or until stop() is called
    from aike_agent.robot.base import MoveResult, Pose, Robot, SonarReading

    class Blocking(Robot):
        def __init__(self) -> None:
            self.stopped = threading.Event()
            self.moving = threading.Event()

        def sense(self) -> list[SonarReading]:
            return []

        def move(self, distance_m: float) -> MoveResult:
            self.moving.set()
            assert self.stopped.wait(60.0), "never stopped"  # a hang bound, not a timing
            return MoveResult(0.0, False)

        def rotate(self, angle_rad: float) -> float:
            return 0.0

        def odometry(self) -> Pose:
            return Pose(0.0, 0.0, 0.0)

        @property
        def clock_s(self) -> float:
            return 0.0

        def stop(self) -> None:
            self.stopped.set()

    clock = _Clock()
    control = Control(clock=clock, deadlines=Deadlines(link_s=2.0))
    control.heard(clock.now)
    inner = Blocking()
    guarded = GuardedRobot(inner, control)
    try:
        t = threading.Thread(target=guarded.move, args=(1.0,), daemon=True)
        t.start()
        assert inner.moving.wait(60.0)
        assert not inner.stopped.is_set()  # the right holds: it drives on
        clock.now += 2.5  # no answer for longer than the link deadline
        t.join(60.0)
        assert inner.stopped.is_set() and not t.is_alive()
    finally:
        guarded.close()
