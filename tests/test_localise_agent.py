"""The localiser and the fleet's hand-out as the agent uses them: a belief gone wrong in a known
place recovered by Monte Carlo localisation against the place's map (from the simulator's
truth), and a gateway whose way there fails tried again before it is reported and left to the
others.
Simulated time only: the heartbeat runs on the robot's clock; no wall-clock bound is asserted.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from aike_agent.agent import ROUTE_ATTEMPTS, FleetAgent, Here
from aike_agent.client import PikeClient
from aike_agent.crossing import DOORWAY_KEEP_OFF_M, DoorwayOccupied
from aike_agent.localise import map_of_world
from aike_agent.modes.explore import CROWDED_M, GATEWAY_TRIES
from aike_agent.robot.base import Pose
from pike_server.demo import ServerThread
from pike_server.schemas import FAILURES_SHOWN
from shared.rosmap import load_world
from tests.simtime import TickingSim
from tests.test_agent import FLEET_KEY, OP_KEY, server  # noqa: F401, F811 - the server fixture

BEAT_S = 0.5  # simulated seconds between heartbeats


def _agent(srv: ServerThread, robot: TickingSim, name: str = "recoverer") -> FleetAgent:
    client = PikeClient(srv.url)
    reg = client.register(name, FLEET_KEY)
    agent = FleetAgent(client, reg.id, name, robot, clock=lambda: robot.clock_s)
    last = [-math.inf]

    def tick(now: float) -> None:  # the heartbeat on simulated time
        if now - last[0] >= BEAT_S:
            last[0] = now
            agent.heartbeat()

    robot.on_tick = tick
    agent.heartbeat()
    return agent


def _room_with_one_gateway(
    agent: FleetAgent, monkeypatch: pytest.MonkeyPatch, traverse: Any = None, cross: Any = None
) -> tuple[int, int]:
    """A place "room" on the server with one unexplored gateway, the agent started in it with
    nobody else mapping (``explore_building`` then ends when that gateway is left); the way
    there (``traverse``) and the crossing (``cross``) replaced where given. Returns (place
    id, gateway id)."""
    pid = agent._create_place("room")  # noqa: SLF001
    gid = int(agent.client.create_gateway(pid, 1.0, 0.0, 0.9)["id"])
    monkeypatch.setattr(agent, "enter_start_place", lambda: Here(pid, (0.0, 0.0)))
    monkeypatch.setattr(agent, "_others_still_mapping", lambda: False)
    monkeypatch.setattr(agent, "traverse", traverse or (lambda route, places=None: None))
    if cross is not None:
        monkeypatch.setattr(agent, "cross_into_new_place", cross)
    return pid, gid


def _truth_place(agent: FleetAgent, world: Any, name: str) -> int:
    """A place whose map is the world's truth, in the world's frame; the agent in it, where
    its robot stands (its odometry starts at (0, 0) there, so the frame lies at -start)."""
    pid = agent._create_place(name)  # noqa: SLF001
    agent._lease(pid)  # noqa: SLF001
    agent.client.post_map(pid, map_of_world(world), agent._fencing[pid])  # noqa: SLF001
    agent._release_lease(pid)  # noqa: SLF001
    start = agent.robot.true_pose
    agent.here = Here(pid, (-start.x, -start.y))
    return pid


def _error(agent: FleetAgent, truth: Pose) -> float:
    x, y, _ = agent.pose_in_place()
    return math.hypot(x - truth.x, y - truth.y)


@pytest.mark.parametrize(("world_name", "seed"), [("l-place", 1), ("complex", 2)])
def test_a_belief_half_a_metre_off_is_recovered_against_the_place_map(
    server: ServerThread, world_name: str, seed: int  # noqa: F811 - the fixture
) -> None:
    world = load_world(world_name)
    robot = TickingSim(world, seed=seed)
    agent = _agent(server, robot)
    try:
        _truth_place(agent, world, "truth")
        assert _error(agent, robot.true_pose) < 0.05
        robot_belief_off = (0.45, -0.3)
        agent.robot.correct(*robot_belief_off)
        assert _error(agent, robot.true_pose) > 0.5
        assert agent.recover()
        assert _error(agent, robot.true_pose) < 0.1, agent.pose_in_place()
        assert any("recovered" in e for e in agent.events)
    finally:
        agent.client.close()


def test_a_gateway_whose_way_fails_is_tried_again_then_reported_and_left_to_the_others(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch  # noqa: F811 - the fixture
) -> None:
    # the way to a gateway fails (the belief off in the place the agent is in): the agent
    # recovers its pose and tries again; only after ROUTE_ATTEMPTS failures does it leave the
    # gateway to the others (before, the first failure dropped it: three agents each failing
    # once left a room unexplored), and it tells PIKE why: a fleet whose agents each gave a
    # way up in silence called the building done with the gateway neither explored nor shown
    # impassable (bench_building, office_c: two gateways left so)
    robot = TickingSim(load_world("gateway"), seed=3)
    agent = _agent(server, robot)
    other = _agent(server, TickingSim(load_world("gateway"), seed=4), "other")
    op = PikeClient(server.url, OP_KEY)
    tries: list[int] = []
    recoveries: list[int] = []

    def traverse(route: list[Any], places: Any = None) -> None:
        tries.append(len(route))
        raise ValueError("gateway 3: blocked at every offset")

    try:
        pid, gid = _room_with_one_gateway(agent, monkeypatch, traverse=traverse)
        monkeypatch.setattr(agent, "recover", lambda: recoveries.append(1) or True)
        agent.explore_building()  # ends: the one gateway is left
        assert len(tries) == ROUTE_ATTEMPTS
        assert len(recoveries) == ROUTE_ATTEMPTS
        assert agent.route_failures == {gid: ROUTE_ATTEMPTS}
        (g,) = op.gateways(pid)
        assert g["place_b"] is None and g["impassable"]
        assert g["impassable_reason"] == "could not get to it: gateway 3: blocked at every offset"
        assert [(f["agent_id"], f["count"]) for f in g["failures"]] == [(agent.agent_id, 1)]
        assert agent.next_unexplored() is None
        # another agent has not failed at it: it is still work for that one
        other.here = Here(pid, (0.0, 0.0))
        plan = other.next_unexplored()
        assert plan is not None and int(plan[1]["id"]) == gid
    finally:
        other.client.close()
        op.close()
        agent.client.close()


def test_a_doorway_that_stays_occupied_is_reported_with_why_after_route_attempts(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch  # noqa: F811 - the fixture
) -> None:
    # something stands in the doorway each time the agent comes to cross it: not the
    # doorway's fault, so it is tried again; after ROUTE_ATTEMPTS it is left to the others
    # with the reason on the server (before: left in the agent's memory alone, and a fleet
    # could end with the doorway neither explored nor explained)
    robot = TickingSim(load_world("gateway"), seed=3)
    agent = _agent(server, robot)
    op = PikeClient(server.url, OP_KEY)
    tries: list[int] = []

    def cross(g: dict[str, Any]) -> None:
        tries.append(int(g["id"]))
        raise DoorwayOccupied(f"gateway {g['id']}: something stays in the doorway")

    try:
        pid, gid = _room_with_one_gateway(agent, monkeypatch, cross=cross)
        agent.explore_building()  # ends: the one gateway is left
        assert tries == [gid] * ROUTE_ATTEMPTS
        (g,) = op.gateways(pid)
        assert g["impassable"]
        assert g["impassable_reason"] == f"gateway {gid}: something stays in the doorway"
        assert g["reservation"] is None and agent.held_reservations == set()
        assert agent.skipped == set()
    finally:
        op.close()
        agent.client.close()


@pytest.mark.parametrize(("start", "moves"), [((8.1, 0.13), True), ((6.0, 0.8), False)])
def test_a_robot_with_nothing_to_do_waits_out_of_the_doorways(
    server: ServerThread, start: tuple[float, float], moves: bool  # noqa: F811 - the fixture
) -> None:
    # the office corridor (the place map is the world's truth, in its frame) and its door at
    # (8.4, -0.1), 1.0 m wide, in the south wall: a robot left standing 0.23 m from the door's
    # line (where one that gave a gateway up idled while another crossed that door) drives out
    # of its doorway band before it waits; one standing clear of every doorway stays put
    world = load_world("office")
    robot = TickingSim(world, start, seed=4)
    agent = _agent(server, robot)
    try:
        pid = _truth_place(agent, world, "corridor")
        agent.client.create_gateway(pid, 8.4, -0.1, 1.0, direction=-math.pi / 2)
        assert agent.park_clear_of_doorways() is moves
        p = robot.true_pose
        if moves:
            # out of the band the robots keep off (DOORWAY_KEEP_OFF_M about the line,
            # DOORWAY_KEEP_ALONG_M past the jambs), and still in the corridor
            assert abs(p.y + 0.1) >= DOORWAY_KEEP_OFF_M - 0.05 or abs(p.x - 8.4) >= 0.6, p
            assert p.y > -0.1
        else:
            assert math.hypot(p.x - start[0], p.y - start[1]) < 1e-6
    finally:
        agent.client.close()


def test_a_gateway_that_cannot_be_crossed_is_reported_to_pike_and_left_until_cleared(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch  # noqa: F811 - the fixture
) -> None:
    # the crossing itself fails (no doorway felt where the map has one): the agent tells PIKE
    # why while it still holds the reservation, gives the doorway back and leaves it (no
    # other robot stood by: see the next test); the dashboard and the other agents see it as
    # impassable, and when the operator clears it (the door was opened) the agent takes it
    # up again
    robot = TickingSim(load_world("gateway"), seed=3)
    agent = _agent(server, robot)
    op = PikeClient(server.url, OP_KEY)
    held_when_reported: list[set[int]] = []
    try:
        report = agent.client.report_gateway_failure

        def reported(g: int, why: str) -> dict[str, Any]:
            held_when_reported.append(set(agent.held_reservations))
            return report(g, why)

        def cross(g: dict[str, Any]) -> None:
            raise ValueError("no doorway felt at (1.00, 0.00)")

        pid, gid = _room_with_one_gateway(agent, monkeypatch, cross=cross)
        monkeypatch.setattr(agent.client, "report_gateway_failure", reported)
        agent.explore_building()  # ends: the one gateway is left
        assert held_when_reported == [{gid}]
        (g,) = op.gateways(pid)
        assert g["impassable"] and g["impassable_reason"] == "no doorway felt at (1.00, 0.00)"
        assert [(f["agent_id"], f["count"]) for f in g["failures"]] == [(agent.agent_id, 1)]
        assert g["reservation"] is None and agent.held_reservations == set()
        assert agent.skipped == set()  # PIKE holds it, not the agent's memory
        op.clear_gateway_failures(gid)
        plan = agent.next_unexplored()
        assert plan is not None and int(plan[1]["id"]) == gid
    finally:
        op.close()
        agent.client.close()


def test_a_gateway_failed_beside_another_robot_is_tried_again_after_the_others(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch  # noqa: F811 - the fixture
) -> None:
    # a crossing that failed with another robot within CROWDED_M of the doorway shows little
    # (its echoes hide the opening, it stands in the way): the agent tries once more, after
    # every gateway it has not failed at, and gives up after GATEWAY_TRIES; one that failed
    # with nobody by is left at once
    robot = TickingSim(load_world("gateway"), seed=3)
    agent = _agent(server, robot)
    try:
        pid = agent._create_place("room")  # noqa: SLF001
        agent.here = Here(pid, (0.0, 0.0))
        x, y, _ = agent.pose_in_place()
        near = int(agent.client.create_gateway(pid, x + 1.0, y, 0.9)["id"])
        far = int(agent.client.create_gateway(pid, x + 4.0 + CROWDED_M, y, 0.9)["id"])
        other = (x + 1.0 + 0.9 * CROWDED_M, y)  # within CROWDED_M of near only
        monkeypatch.setattr(agent, "_others_here", lambda: [other])

        def gateway(gid: int) -> dict[str, Any]:
            return next(g for g in agent.client.gateways(pid) if int(g["id"]) == gid)

        def planned() -> int | None:
            plan = agent.next_unexplored()
            return None if plan is None else int(plan[1]["id"])

        assert planned() == near
        agent._report_impassable(gateway(near), "no doorway felt")  # noqa: SLF001
        assert planned() == far  # the failed one waits, though nearer
        agent._report_impassable(gateway(far), "no doorway felt")  # noqa: SLF001
        assert planned() == near  # far failed with nobody by: left; near tried again
        for _ in range(GATEWAY_TRIES - 1):
            agent._report_impassable(gateway(near), "no doorway felt")  # noqa: SLF001
        assert planned() is None
        assert [f["count"] for f in gateway(near)["failures"]] == [GATEWAY_TRIES]
    finally:
        agent.client.close()


def test_a_gateway_many_agents_failed_at_counts_as_failed_where_the_list_leaves_this_one_out(
    server: ServerThread  # noqa: F811 - the fixture
) -> None:
    # the server lists the latest FAILURES_SHOWN agents' failures of a gateway; an agent left
    # out of that list cannot tell whether it failed there too, so it counts the gateway as
    # failed once rather than stepping into a doorway that many robots could not cross
    robot = TickingSim(load_world("gateway"), seed=3)
    agent = _agent(server, robot)
    try:
        others = [{"agent_id": agent.agent_id + 100 + i, "count": 1}
                  for i in range(FAILURES_SHOWN)]
        listed = {"failures": others, "failed_agents": FAILURES_SHOWN + 1}
        assert agent.failed_crossings(listed) == 1
        assert agent.failed_crossings({**listed, "failed_agents": FAILURES_SHOWN}) == 0
        mine = {"failures": [{"agent_id": agent.agent_id, "count": 2}, *others[1:]],
                "failed_agents": FAILURES_SHOWN + 1}
        assert agent.failed_crossings(mine) == 2
        assert agent.failed_crossings({"failures": [], "failed_agents": 0}) == 0
    finally:
        agent.client.close()
