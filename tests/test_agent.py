"""The fleet agent against a real PIKE server in a thread (SQLite, 127.0.0.1): commands obeyed
at once, refinement versions, leases of a dead agent lapsing, route planning, dead-reckoning
corrections, place matching."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from aike_agent.agent import Control, FleetAgent, HaltedError, plan_route
from aike_agent.client import AgentSession, PikeClient
from aike_agent.mapping.planning import free_space
from aike_agent.modes.explore import MATE_SMEAR_M
from aike_agent.robot.base import MoveResult, Pose, RobotError
from aike_agent.robot.corrected import CorrectedRobot
from aike_agent.robot.shared_world import SharedWorld
from aike_agent.robot.sim import SimRobot
from aike_agent.session import SAME_GATEWAY_M, Here
from pike_server.app import create_app
from pike_server.demo import ServerThread
from pike_server.settings import Settings
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.matching import match, transform_point
from shared.rosmap import load_world, world_doors
from tests.server.conftest import DEPENDENCY_WARNINGS
from tests.simtime import TickingSim, assert_still_within_bound, travel_after

#: the named dependency warnings the server tests allow (starlette's TestClient, ...).
pytestmark = [pytest.mark.filterwarnings(spec) for spec in DEPENDENCY_WARNINGS]

OP_KEY = "op-key-for-agent-tests-0123456789abcdef"
FLEET_KEY = "fleet-key-for-agent-tests-0123456789ab"
#: Every wall-clock wait here is a bound on a hang only (it fails when nothing happens at all):
#: what each test asserts is measured in simulated time or by the order of events.
HANG_S = 60.0


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServerThread]:
    # the server's own (wall) clock: leases and reservations keep their default TTLs (30 s,
    # 15 s), far past a heartbeat's period on a loaded machine; a test of a lapse moves a
    # clock of its own instead
    settings = Settings(data_dir=tmp_path, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True)
    srv = ServerThread(create_app(settings)).start()
    yield srv
    srv.stop()


def _agent(server: ServerThread, name: str, robot: SimRobot, session: bool = True) -> FleetAgent:
    # the answer timeout a hang bound too: a first registration timed out at 10 s on a
    # loaded 2-core machine (the server runs in this process, beside the test's threads)
    client = PikeClient(server.url, timeout=HANG_S)
    reg = client.register(name, FLEET_KEY)
    agent = FleetAgent(client, reg.id, name, robot, state_period_s=0.1)
    if session:
        agent.session = AgentSession(
            server.url, reg.id, reg.token, on_message=agent.on_message
        ).start()
        assert agent.session.connected.wait(HANG_S), "the session never connected"
    agent.start()
    return agent


def _close(agent: FleetAgent) -> None:
    agent.stop()
    if agent.session is not None:
        agent.session.stop()
    agent.client.close()


def _wait(pred: object, timeout_s: float = HANG_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():  # type: ignore[operator]
        assert time.monotonic() < deadline, f"nothing happened in {timeout_s:g} s (a hang bound)"
        time.sleep(0.02)


def test_pause_stops_motion_at_once_resume_continues_halt_releases(server: ServerThread) -> None:
    # commands travel over the real websocket; the robot's stop is measured on its own
    # clock (simulated time), from the moment the command took effect in the agent
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=1)
    robot.speed = 8.0  # simulated seconds per wall second: the agent is mid-motion often
    agent = _agent(server, "mover", robot)
    applied: dict[str, float] = {}
    handler = agent.on_message

    def on_message(msg: dict[str, object]) -> None:
        handler(msg)
        if msg.get("type") == "command":
            applied[str(msg.get("state"))] = robot.clock_s  # the command is in force now

    assert agent.session is not None
    agent.session._on_message = on_message  # noqa: SLF001 - observe delivery in the test
    op = PikeClient(server.url, OP_KEY)
    outcome: dict[str, str] = {}
    t = threading.Thread(target=lambda: outcome.setdefault("r", agent.run("explore")))
    t.start()
    try:
        _wait(lambda: robot.clock_s > 20.0)
        op.command(agent.agent_id, "pause")
        _wait(lambda: agent.control.holding == "paused")  # held: nothing moves now
        # stopped within 0.5 s of simulated motion after the pause took effect
        assert_still_within_bound(list(robot.trace), applied["paused"])
        held_at = robot.clock_s
        op.command(agent.agent_id, "resume")
        _wait(lambda: robot.clock_s > held_at + 5.0)
        dist, turn, _ = travel_after(list(robot.trace), held_at)
        assert dist + turn > 0  # it carried on
        op.command(agent.agent_id, "halt")
        t.join(HANG_S)
        assert outcome.get("r") == "halted"
        assert_still_within_bound(list(robot.trace), applied["halted"])
        assert agent.held_leases == set() and agent.held_reservations == set()
        assert all(lease.get("holder") != agent.agent_id for lease in op.leases())
    finally:
        agent.control.set("halted")
        t.join(HANG_S)
        _close(agent)
        op.close()


def test_exploration_uploads_the_place_and_refinement_adds_a_version(server: ServerThread) -> None:
    world = load_world("gateway")
    robot = SimRobot(world, world.default_start, seed=2)
    agent = _agent(server, "mapper", robot, session=False)
    op = PikeClient(server.url, OP_KEY)
    try:
        here = agent.enter_start_place()
        versions = op.maps(here.place_id)
        assert [v["version"] for v in versions] == [1]
        first = op.map(here.place_id, 1)
        assert op.gateways(here.place_id), "the room's doorway was found"
        # while it maps the room again the robot keeps out of its doorway (another robot
        # may be crossing it, holding its reservation): its centre never comes within the
        # doorway's wall and a robot's radius of the doorway's line
        (door,) = world_doors("gateway")
        into_doorway: list[tuple[float, float]] = []
        advance = SimRobot._advance  # noqa: SLF001 - our simulator's own step, watched

        def watched(sim: SimRobot, dt_s: float) -> None:
            advance(sim, dt_s)
            p = sim.true_pose
            along, across = (p.x - door.x, p.y - door.y) if door.horizontal else (
                p.y - door.y, p.x - door.x)
            if abs(along) < door.width / 2 and abs(across) < 0.1 + robot.radius_m - 0.05:
                into_doorway.append((p.x, p.y))

        SimRobot._advance = watched  # type: ignore[method-assign]  # noqa: SLF001
        try:
            assert agent.run("refine", "start") == "done"
        finally:
            SimRobot._advance = advance  # type: ignore[method-assign]  # noqa: SLF001
        assert into_doorway == []
        versions = op.maps(here.place_id)
        assert [v["version"] for v in versions] == [1, 2]
        # the old version is kept exactly as it was
        again = op.map(here.place_id, 1)
        assert np.array_equal(again.grid.data, first.grid.data)
        assert op.map(here.place_id).version == 2
        assert agent.held_leases == set()
    finally:
        _close(agent)
        op.close()


def test_a_dead_agents_lease_lapses_and_another_takes_the_work(db_url: str,
                                                              tmp_path: Path) -> None:
    # the server's clock is the test's: the lease is held for exactly its TTL
    from fastapi.testclient import TestClient

    from shared.errors import LeaseError, PlaceLeased
    from tests.server.conftest import FakeClock

    clock = FakeClock()
    settings = Settings(database_url=db_url, data_dir=tmp_path, operator_key=OP_KEY,
                        fleet_key=FLEET_KEY, dev=True, lease_ttl_s=2.0)
    app = create_app(settings, clock=clock)
    with TestClient(app) as http:
        dead, heir = (PikeClient("http://testserver", http=http) for _ in range(2))
        dead.register("dead", FLEET_KEY)
        heir.register("heir", FLEET_KEY)
        place = dead.create_place("room")["id"]
        first = dead.acquire_lease(place)  # then no more renewals: as if the process died
        clock.advance(1.9)
        with pytest.raises(PlaceLeased):
            heir.acquire_lease(place)
        clock.advance(0.2)  # past the TTL
        lease = heir.acquire_lease(place)
        assert lease.fencing > first.fencing
        with pytest.raises(LeaseError):  # held by the heir now: the renewal is refused
            dead.renew_lease(place)
    app.state.pike.engine.dispose()


def test_a_lease_that_lapses_while_the_agent_works_keeps_its_map_out_and_ends_its_mode(
        db_url: str, tmp_path: Path) -> None:
    # the real server on SQLite and on Postgres, its clock the test's; the agent's clock is
    # the simulator's, which also drives its heartbeat. The agent maps the start place, then
    # stops renewing before its upload (a stalled process): past the lease's TTL another
    # agent takes the place. The server refuses the stale holder's map (its fencing number is
    # not the live grant's), nothing of it is stored, and the mode ends with that reason,
    # holding nothing. (Found before: ``run()`` let StaleFencing escape.)
    from fastapi.testclient import TestClient

    from tests.server.conftest import FakeClock

    clock = FakeClock()
    settings = Settings(database_url=db_url, data_dir=tmp_path, operator_key=OP_KEY,
                        fleet_key=FLEET_KEY, dev=True, lease_ttl_s=30.0)
    app = create_app(settings, clock=clock)
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=3)
    with TestClient(app) as http:
        client = PikeClient("http://testserver", http=http)
        reg = client.register("stalled", FLEET_KEY)
        heir = PikeClient("http://testserver", http=http)
        heir.register("heir", FLEET_KEY)
        op = PikeClient("http://testserver", OP_KEY, http=http)
        agent = FleetAgent(client, reg.id, "stalled", robot, clock=lambda: robot.clock_s,
                           max_steps=4)
        beat = [-math.inf]

        def tick(now: float) -> None:  # a heartbeat every 0.5 s of simulated time
            if now - beat[0] >= 0.5:
                beat[0] = now
                agent.heartbeat()

        robot.on_tick = tick
        upload = client.post_map
        stalled: list[int] = []

        def stalled_upload(place: int, grid: OccupancyGrid, fencing: int) -> int:
            robot.on_tick = None  # no more renewals ...
            clock.advance(31.0)  # ... past the TTL: the lease lapses ...
            heir.acquire_lease(place)  # ... and another agent takes the place
            stalled.append(place)
            return upload(place, grid, fencing)

        client.post_map = stalled_upload  # type: ignore[method-assign]
        outcome = agent.run("explore")
        assert outcome.startswith("failed: stale_fencing"), outcome
        assert agent.held_leases == set() and agent.held_reservations == set()
        (place,) = stalled
        assert op.maps(place) == []  # the stale holder's map was not stored
        assert {x["holder_name"] for x in op.leases()} == {"heir"}
        for c in (client, heir, op):
            c.close()
    app.state.pike.engine.dispose()


def test_control_pause_holds_resume_frees_halt_raises() -> None:
    c = Control(clock=lambda: 0.0)
    c.heard(0.0)
    assert not c.interrupt()
    c.set("paused")
    assert c.interrupt()
    passed = threading.Event()

    def worker() -> None:
        c.checkpoint()
        passed.set()

    t = threading.Thread(target=worker, daemon=True)
    t.start()
    while c.holding != "paused":  # the checkpoint holds (an event, not a duration)
        assert t.is_alive()
        time.sleep(0.01)
    assert not passed.is_set()
    c.set("running")
    t.join(HANG_S)
    assert passed.is_set()
    c.set("halted")
    with pytest.raises(HaltedError):
        c.checkpoint()


def test_plan_route_goes_through_linked_gateways_only() -> None:
    g = [
        {"id": 1, "place_a": 1, "place_b": 2, "x": 0, "y": 0, "x_b": 0, "y_b": 0},
        {"id": 2, "place_a": 2, "place_b": 3, "x": 0, "y": 0, "x_b": 0, "y_b": 0},
        {"id": 3, "place_a": 1, "place_b": None, "x": 0, "y": 0, "x_b": None, "y_b": None},
        {"id": 4, "place_a": 3, "place_b": 4, "x": 0, "y": 0, "x_b": 0, "y_b": 0},
    ]
    route = plan_route(1, 4, g)
    assert route is not None
    assert [(gw["id"], into) for gw, into in route] == [(1, 2), (2, 3), (4, 4)]
    assert plan_route(4, 1, g) is not None  # either way through a gateway
    assert plan_route(1, 1, g) == []
    assert plan_route(1, 5, g) is None


def test_corrected_odometry_moves_and_turns_the_belief() -> None:
    world = load_world("gateway")
    inner = SimRobot(world, world.default_start, noise="none")
    robot = CorrectedRobot(inner)
    inner.move(0.5)
    assert robot.odometry() == inner.odometry()
    robot.correct(0.1, -0.2, math.radians(5))
    p = robot.odometry()
    assert (p.x, p.y) == pytest.approx((0.1, 0.3))
    assert p.theta == pytest.approx(math.pi / 2 + math.radians(5))
    # motion after the correction is seen through it: north becomes 5 degrees west of north
    inner.move(1.0)
    q = robot.odometry()
    assert q.x - p.x == pytest.approx(-math.sin(math.radians(5)), abs=1e-6)
    assert q.y - p.y == pytest.approx(math.cos(math.radians(5)), abs=1e-6)
    assert isinstance(robot.true_pose, Pose)  # the simulator's truth shows through


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_matching_finds_where_a_piece_of_a_place_lies(turns: int) -> None:
    rng = np.random.default_rng(turns)
    data = rng.choice([0.0, 0.5, 1.0], size=(50, 70)).astype(np.float32)
    place = OccupancyGrid(data, 0.1, (-2.0, -1.5))
    piece = data[12:32, 30:52]
    partial = OccupancyGrid(np.rot90(piece, -turns).copy(), 0.1, (0.3, -0.4))
    m = match(partial, place)
    assert m.score == pytest.approx(1.0)
    assert m.quarter_turns == turns
    # the centre of the piece's first cell lands on the place cell it was cut from
    r, c = {
        0: (0, 0),
        1: (piece.shape[1] - 1, 0),
        2: (piece.shape[0] - 1, piece.shape[1] - 1),
        3: (0, piece.shape[0] - 1),
    }[turns]
    x, y = partial.cell_to_world(r, c)
    assert transform_point(m, x, y) == pytest.approx(place.cell_to_world(12, 30), abs=1e-6)


def test_matching_near_a_pose_stays_in_its_window() -> None:
    rng = np.random.default_rng(9)
    data = rng.choice([0.0, 0.5, 1.0], size=(40, 60)).astype(np.float32)
    place = OccupancyGrid(data, 0.1, (0.0, 0.0))
    partial = OccupancyGrid(data[10:25, 20:35].copy(), 0.1, (0.0, 0.0))
    free = match(partial, place, rotations=False)
    assert (free.dx, free.dy) == pytest.approx((2.0, 1.0))
    near = match(partial, place, rotations=False, near=(0.0, 0.0), window_m=0.5)
    assert abs(near.dx) <= 0.5 + 1e-9 and abs(near.dy) <= 0.5 + 1e-9


class _FailingRobot(SimRobot):
    """A simulated robot whose wheels stop answering after a few moves."""

    moves = 0

    def move(self, distance_m: float) -> MoveResult:
        self.moves += 1
        if self.moves > 3:
            raise RobotError("no SIP from the robot for 2 s")
        return super().move(distance_m)


def test_a_robot_fault_ends_the_mode_and_is_reported_to_pike(server: ServerThread) -> None:
    world = load_world("gateway")
    robot = _FailingRobot(world, world.default_start, seed=5)
    agent = _agent(server, "faulty", robot, session=False)
    op = PikeClient(server.url, OP_KEY)
    try:
        outcome = agent.run("explore")
        assert outcome.startswith("failed: robot fault")
        assert agent.held_leases == set() and agent.held_reservations == set()
        shown = op.agent(agent.agent_id)
        assert "no SIP" in str(shown.get("status"))
    finally:
        _close(agent)
        op.close()


def test_aike_run_registers_keeps_its_token_and_explores(
    server: ServerThread, tmp_path: Path
) -> None:
    """``aike run`` as a user runs it: the first start registers with the fleet key and keeps
    the token (mode 0600); the next start needs no key; the mode runs to its end."""
    import json
    import os
    import subprocess
    import sys

    state = tmp_path / "state"
    base = [
        sys.executable,
        "-m",
        "aike_agent.cli",
        "run",
        "--server",
        server.url,
        "--name",
        "runner",
        "--robot",
        "sim:gateway",
        "--mode",
        "explore",
        "--state-dir",
        str(state),
    ]
    env = {k: v for k, v in os.environ.items() if k != "PIKE_FLEET_KEY"}
    first = subprocess.run(
        [*base, "--fleet-key", FLEET_KEY], capture_output=True, text=True, timeout=240, env=env
    )
    assert first.returncode == 0, first.stderr
    cred = state / "runner.json"
    assert cred.stat().st_mode & 0o777 == 0o600
    saved = json.loads(cred.read_text())
    assert saved["name"] == "runner" and saved["token"]
    op = PikeClient(server.url, OP_KEY)
    try:
        places = op.places()
        assert places[0]["name"] == "start"  # and the space beyond its doorway, once crossed
        assert all(op.maps(p["id"]) for p in places)
        again = subprocess.run(
            [
                *base[:-6],
                "--robot",
                "sim:gateway",
                "--mode",
                "refine",
                "--goal",
                "start",
                "--state-dir",
                str(state),
            ],
            capture_output=True,
            text=True,
            timeout=240,
            env=env,
        )
        assert again.returncode == 0, again.stderr
        assert len(op.maps(op.places()[0]["id"])) == 2
        assert len(op.agents()) == 1  # the same agent, not a second registration
    finally:
        op.close()
    no_key = subprocess.run(
        [
            *base[:6],
            "--name",
            "stranger",
            "--robot",
            "sim:gateway",
            "--mode",
            "explore",
            "--state-dir",
            str(state),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert no_key.returncode == 2
    assert "fleet-key" in no_key.stderr and "Traceback" not in no_key.stderr


def test_an_agent_without_work_sees_others_still_mapping(server: ServerThread) -> None:
    """Agents see only their own leases in /leases, yet must know that another agent is still
    mapping (and may find more doorways): places and gateways show their holders."""
    shared = SharedWorld(load_world("gateway"))
    idle = _agent(server, "idle", shared.add("i", (1.0, 1.0), seed=6), session=False)
    busy = _agent(server, "busy", shared.add("b", (2.5, 1.0), seed=7), session=False)
    try:
        assert not idle._others_still_mapping()  # noqa: SLF001
        place = busy.client.create_place("hall")["id"]
        busy.client.acquire_lease(place)
        assert idle._others_still_mapping()  # noqa: SLF001
        busy.client.release_lease(place)
        gid = busy.client.create_gateway(place, 1.0, 1.0, 0.9)["id"]
        busy.client.reserve_gateway(gid)
        assert idle._others_still_mapping()  # noqa: SLF001
        assert not busy._others_still_mapping()  # noqa: SLF001 - its own holds do not count
    finally:
        _close(idle)
        _close(busy)


def test_a_bad_start_pose_or_step_budget_is_one_clear_line(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "aike_agent.cli", "run", "--server", "http://127.0.0.1:9",
           "--name", "docked", "--robot", "sim:gateway", "--mode", "explore",
           "--start-pose", "one,two", "--state-dir", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=dict(os.environ))
    assert done.returncode == 2
    assert "--start-pose" in done.stderr and "Traceback" not in done.stderr
    done = subprocess.run([*cmd[:-4], "--max-steps", "0", *cmd[-2:]], capture_output=True,
                          text=True, timeout=60, env=dict(os.environ))
    assert done.returncode == 2
    assert "--max-steps must be at least 1" in done.stderr and "Traceback" not in done.stderr


def test_a_docked_agent_knows_where_it_stands_in_the_start_place(server: ServerThread) -> None:
    # the first robot maps the start place; the second, set down 0.7 m east of the first
    # (the dock's layout: the demo stands its robots 0.6 m apart and more), takes its pose in
    # that place from the layout, not from matching
    world = load_world("gateway")
    shared = SharedWorld(world)
    first_at = world.default_start
    assert first_at is not None
    second_at = (first_at[0] + 0.7, first_at[1])
    first = _agent(server, "dock-1", shared.add("dock-1", first_at, seed=1))
    first.start_pose = (0.0, 0.0)
    first.max_steps = 8
    second = _agent(server, "dock-2", shared.add("dock-2", second_at, seed=2))
    second.start_pose = (0.7, 0.0)
    try:
        first.here = first.enter_start_place()
        second.here = second.enter_start_place()
        assert second.here.place_id == first.here.place_id
        x, y, _ = second.pose_in_place()
        assert (x, y) == pytest.approx((0.7, 0.0), abs=1e-6)
        assert not any("localised" in e for e in second.events)  # no matching was needed
        # before it leaves, the second looks around from the dock: its version of the
        # place fills in what the first map did not know and changes nothing it did, but
        # for the wall the first robot's sonar drew on the second one (MATE_SMEAR_M)
        pid = first.here.place_id
        v1 = second.client.map(pid, 1)
        v2 = second.client.map(pid, 2)
        assert v2.author == "dock-2"
        known = np.argwhere(v1.grid.data != UNKNOWN)
        assert len(known) and (v2.grid.data != UNKNOWN).sum() > len(known)
        mate_m = second.robot.radius_m + MATE_SMEAR_M
        drawn_on_it = 0
        for r, c in known:
            px, py = v1.grid.cell_to_world(r, c)
            r2, c2 = v2.grid.world_to_cell(px, py)
            if math.hypot(px - 0.7, py) <= mate_m and v1.grid.data[r, c] == OCCUPIED:
                drawn_on_it += 1
                # the first robot mapped the second as a wall: gone (the world's walls are
                # 1 m from the dock here, 0.8 m from any cell this near the second)
                assert v2.grid.data[r2, c2] == FREE, (px, py)
            else:
                assert v2.grid.data[r2, c2] == v1.grid.data[r, c]
        assert drawn_on_it > 0  # the case this looks at: the first robot saw the second
        r2, c2 = v2.grid.world_to_cell(0.7, 0.0)
        assert v2.grid.data[r2, c2] == FREE  # where it stands
        assert [e["cells"] for e in second.events if "surveyed" in e][0] > 0
        assert not second.held_leases  # the place's token goes back
    finally:
        _close(first)
        _close(second)


def test_navigating_in_an_unknown_building_explores_it_first(server: ServerThread) -> None:
    # nothing is mapped: the agent explores (the start place and what lies beyond its
    # doorway), then goes to the goal, which is now a place of the library
    world = load_world("gateway")
    agent = _agent(server, "newcomer", SimRobot(world, seed=4))
    agent.max_steps = 40
    try:
        assert agent.run("navigate", "start") == "done"
        assert agent.client.maps(agent._place_id_by_name("start"))  # noqa: SLF001
        assert agent.here is not None and agent.here.place_id == agent._place_id_by_name("start")  # noqa: SLF001
    finally:
        _close(agent)


def _world_grid(world: Any) -> tuple[OccupancyGrid, np.ndarray]:
    """A world's walls as a place map on the explorer's 0.1 m lattice in the world's frame
    (the map as a perfect mapper would leave it), and its occupied cells."""
    from shared.accuracy import rasterize
    from shared.grid import OCCUPIED

    shape = (int(world.height_m / 0.1), int(world.width_m / 0.1))
    occ = rasterize(world, 0.1, world.origin, shape)
    grid = OccupancyGrid(np.where(occ, OCCUPIED, FREE).astype(np.float32), 0.1, world.origin)
    return grid, occ


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_a_doorway_is_found_with_the_belief_far_off_along_the_corridor(
    server: ServerThread, sign: float
) -> None:
    # the office corridor, mapped as it is (the truth on the map lattice); the robot
    # believes it stands BELIEF_OFF_M (0.7 m) east or west of where it does, as one far from
    # both ends of a corridor can: the tolerance ``aike_agent.doorway`` states. Feeling along
    # the wall for each of the six doorways (0.8 to 1.0 m wide, north and south) finds it and
    # puts the belief right along the wall.
    from aike_agent.agent import APPROACH_M, Here
    from aike_agent.doorway import BELIEF_OFF_M, DOOR_MAX_M, FEEL_MIN_M
    from shared.rosmap import world_doors

    world = load_world("office")
    grid, occ = _world_grid(world)
    reach = ~occ
    off = sign * BELIEF_OFF_M
    doors = world_doors("office")
    assert len(doors) == 6 and max(d.width for d in doors) <= DOOR_MAX_M
    for k, d in enumerate(doors):
        north = d.y > 0.8  # the corridor runs from y = 0 to 1.6
        across = (0.0, 1.0) if north else (0.0, -1.0)
        believed = (d.x - FEEL_MIN_M, d.y - across[1] * APPROACH_M)  # in the corridor
        robot = SimRobot(world, (believed[0] + off, believed[1]), seed=5 + k, heading=0.0)
        agent = _agent(server, f"feeler-{k}", robot, session=False)
        try:
            # the place frame is the world's; odometry starts at the robot's believed pose
            agent.here = Here(1, (-believed[0], -believed[1]))
            assert agent._feel_for_door(grid, reach, (d.x, d.y), across), d  # noqa: SLF001
            x, _, _ = agent.pose_in_place()
            assert x == pytest.approx(robot.true_pose.x, abs=0.1), d
            # (measured along the run, whichever way it went)
            slip = [e for e in agent.events if "felt_door" in e][0]["slip"]
            assert abs(slip) == pytest.approx(BELIEF_OFF_M, abs=0.15), d
        finally:
            _close(agent)


#: The office corridor's south wall (y = -0.1) has doors at x = 3.5 (0.9 m), 8.4 (1.0 m) and
#: 11.0 (0.8 m): ``shared.rosmap.world_doors("office")``.
SOUTH_DOORS = {3.5: 0.9, 8.4: 1.0, 11.0: 0.8}


def _feel_in_the_corridor(
    server: ServerThread, name: str, door: tuple[float, float], believed_off_m: float,
    beside: list[tuple[int, float, float, float]], false_gap_x: float | None = None,
    neighbours: list[tuple[int, float, float]] | None = None,
    box_x: float | None = None, start_east: bool = False,
) -> tuple[bool | str, SimRobot, float]:
    """Feel for the south-wall doorway ``door`` on the office corridor's true map (with a gap
    in the wall at ``false_gap_x``, as a sonar map can have one), the robot starting
    ``FEEL_MIN_M`` before it by its belief and truly ``believed_off_m`` east of that. The
    answer (or the refusal's message), the robot, and where it then believes it stands along
    the corridor (x); ``start_east``: ``FEEL_MIN_M`` past it. With ``box_x``, a box the map
    does not hold (as another robot) stands at that x on the robot's way along the wall."""
    from aike_agent.agent import APPROACH_M, Here
    from aike_agent.doorway import FEEL_MIN_M

    world = load_world("office")
    grid, occ = _world_grid(world)
    if box_x is not None:  # 0.4 m square, on the line the run drives along
        r0, c0 = world.cell_of(box_x - 0.2, door[1] + APPROACH_M - 0.2)
        r1, c1 = world.cell_of(box_x + 0.2, door[1] + APPROACH_M + 0.2)
        world.occupied[min(r0, r1):max(r0, r1) + 1, c0:c1 + 1] = True
    if false_gap_x is not None:  # the wall's cells 0.45 m either side of it: free in the map
        for x in np.arange(false_gap_x - 0.4, false_gap_x + 0.45, 0.1):
            for y in (-0.2, -0.1, 0.0):
                r, c = grid.world_to_cell(float(x), y)
                grid.data[r, c] = FREE
    believed = (door[0] + (FEEL_MIN_M if start_east else -FEEL_MIN_M), door[1] + APPROACH_M)
    robot = SimRobot(world, (believed[0] + believed_off_m, believed[1]), seed=11, heading=0.0)
    agent = _agent(server, name, robot, session=False)
    try:
        agent.here = Here(1, (-believed[0], -believed[1]))
        answer: bool | str
        try:
            answer = agent._feel_for_door(  # noqa: SLF001
                grid, ~occ, door, (0.0, -1.0), beside=beside, neighbours=neighbours
            )
        except ValueError as exc:
            answer = str(exc)
        return answer, robot, agent.pose_in_place()[0]
    finally:
        _close(agent)


def test_a_look_alike_opening_beside_a_surer_doorway_is_not_taken_for_the_new_one(
    server: ServerThread,
) -> None:
    # the look-alike doorway (issue 10): a gap in the sonar map of the corridor's south wall
    # 1.7 m east of the door at x = 3.5, and a robot whose belief is off by just that along
    # the corridor: believing itself before the gap, it stands before the real door. Alone,
    # the felt opening fits the belief (the control: the robot would cross the real door
    # taking it for the gap); with the real door (already crossed) beside it in the wall, the
    # run also reads where that door must be, 1.7 m west of the opening felt, finds wall
    # there, and refuses, the robot still in the corridor
    gap = (5.2, -0.1)
    alone, _, _ = _feel_in_the_corridor(server, "alone", gap, -1.7, [], false_gap_x=gap[0])
    assert alone is True
    refused, robot, _ = _feel_in_the_corridor(
        server, "careful", gap, -1.7, [(1, 3.5, -0.1, SOUTH_DOORS[3.5])], false_gap_x=gap[0])
    assert isinstance(refused, str) and "may be gateway 1's" in refused, refused
    assert robot.true_pose.y > 0.0  # in the corridor (its south wall runs at y = -0.1)


def test_an_opening_felt_nearer_a_doorway_beside_is_taken_for_that_one(
    server: ServerThread,
) -> None:
    # the look-alike with no surer doorway beside (issue 10, seen in CI: a false gateway in
    # the corridor's north wall 1.4 m from a door not yet crossed, the two as confident): a
    # gap in the sonar map of the south wall 1.4 m east of the door at x = 3.5, the robot
    # believing itself before the gap and truly 0.55 m west of that. The opening it feels,
    # the real door, lies 0.85 m from the gap and 0.55 m from the door by its belief: alone,
    # it fits the gap (the control: within FEEL_MAX_SLIP_M, the robot would cross the real
    # door taking it for the gap); with the door beside it in the wall, the opening is most
    # likely the door's (the belief off by less) and the gap is refused
    gap = (4.9, -0.1)
    door = (3, 3.5, -0.1)
    alone, _, _ = _feel_in_the_corridor(server, "alone-2", gap, -0.55, [], false_gap_x=gap[0])
    assert alone is True
    refused, robot, _ = _feel_in_the_corridor(
        server, "nearer", gap, -0.55, [], false_gap_x=gap[0], neighbours=[door])
    assert isinstance(refused, str) and "nearer gateway 3" in refused, refused
    assert robot.true_pose.y > 0.0  # in the corridor
    # the real door with the false gap beside it, the belief 0.3 m off: the opening felt is
    # nearer the door, which is felt and put right as before
    felt, robot, x = _feel_in_the_corridor(
        server, "real", (3.5, -0.1), 0.3, [], false_gap_x=gap[0], neighbours=[(4, *gap)])
    assert felt is True
    assert x == pytest.approx(robot.true_pose.x, abs=0.1)


def test_a_run_along_the_wall_stalled_before_the_opening_is_told_from_no_opening(
    server: ServerThread,
) -> None:
    # something the map does not hold (another robot, waiting to cross or just come through)
    # stands on the run along the wall, by the door at x = 8.4 (the run drives west along
    # the south wall, from east of the door): the run stalls on it before the opening shows.
    # For a new doorway that is RunStalled (the crossing then looks ahead before it drives
    # in, as beside a robot that says where it stands), not "no evidence" (which drove in
    # blind), nor "no doorway felt"; the robot still in the corridor. The control: without
    # the box the same run feels the door
    door = (8.4, -0.1)
    clear, _, _ = _feel_in_the_corridor(server, "clear", door, 0.0, [], start_east=True)
    assert clear is True
    stalled, robot, _ = _feel_in_the_corridor(
        server, "stalled", door, 0.0, [], box_x=8.7, start_east=True)
    assert isinstance(stalled, str) and "stalled" in stalled, stalled
    assert robot.true_pose.y > 0.1  # in the corridor (its south wall runs at y = -0.1)


def test_a_doorway_beside_another_real_one_is_felt_with_it(server: ServerThread) -> None:
    # both openings are where the map has them (the doors at x = 8.4 and 11.0, 2.6 m apart):
    # the run reads both (driving west along the wall, the robot passed the other one), and
    # the belief, 0.5 m off, is put right along the wall
    felt, robot, x = _feel_in_the_corridor(
        server, "both", (11.0, -0.1), 0.5, [(2, 8.4, -0.1, SOUTH_DOORS[8.4])])
    assert felt is True
    assert robot.true_pose.x < 8.4
    assert x == pytest.approx(robot.true_pose.x, abs=0.1)
    assert robot.true_pose.y > 0.0


def test_the_run_along_a_doorways_wall_is_as_long_as_the_wall_leaves_room_for() -> None:
    from aike_agent.doorway import FEEL_MIN_M, FEEL_REACH_M, feel_run

    # room all along: the sonar (0.1 m ahead of the centre) reaches as far either side
    assert feel_run(lambda t: True, 0.1, 0.1) == pytest.approx(
        (FEEL_REACH_M + 0.1, FEEL_REACH_M - 0.1))
    # a wall 1.2 m before the doorway: the run starts there; beyond, it goes its full length
    assert feel_run(lambda t: t > -1.25, 0.1, 0.1) == pytest.approx((1.2, FEEL_REACH_M - 0.1))
    # less than FEEL_MIN_M on one side, or no room square before the doorway: no run
    assert feel_run(lambda t: t < FEEL_MIN_M - 0.05, 0.1, 0.1) is None
    assert feel_run(lambda t: t != 0.0, 0.1, 0.1) is None


def test_a_new_place_mapped_without_a_step_is_mapped_again(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch
) -> None:
    # past the doorway the robot could not make a single move (another robot stood in the
    # way): that map is a scan's worth, not the place; after a pause it maps again, and the
    # second map is the one uploaded
    import aike_agent.agent as agent_mod
    from aike_agent.agent import Here, PlaceResult
    from aike_agent.explorer import ExplorationResult

    monkeypatch.setattr(agent_mod, "EMPTY_MAP_WAIT_S", 0.01)
    agent = _agent(server, "newcomer-2", SimRobot(load_world("gateway"), seed=2), session=False)
    try:
        hall = agent._create_place("empty-hall")  # noqa: SLF001
        agent._lease(hall)  # noqa: SLF001
        blank = OccupancyGrid.unknown(20, 20, 0.1, (-1.0, -1.0))
        agent.client.post_map(hall, blank, agent._fencing[hall])  # noqa: SLF001
        agent._release_lease(hall)  # noqa: SLF001
        gid = int(agent.client.create_gateway(hall, 0.5, 0.0, 0.9)["id"])
        agent.client.reserve_gateway(gid)
        agent.here = Here(hall, agent._odom_xy())  # noqa: SLF001
        monkeypatch.setattr(agent, "_cross", lambda *a, **k: (1.0, 0.0))
        runs: list[int] = []

        def fake_map(here: Here, **_kw: object) -> PlaceResult:
            steps = 0 if len(runs) < 1 else 12
            runs.append(steps)
            grid = OccupancyGrid.unknown(10, 10, 0.1, (-0.5, -0.5))
            grid.data[:, :] = FREE if steps else UNKNOWN
            grid.data[5, 5] = FREE
            res = ExplorationResult(grid, grid, np.zeros((1, 2)), steps, 0.0, 0.0, [])
            return PlaceResult(res, here)

        monkeypatch.setattr(agent, "_map_place", fake_map)
        agent.cross_into_new_place(next(x for x in agent.client.gateways() if x["id"] == gid))
        assert runs == [0, 12]
        new = agent.here.place_id
        assert new != hall
        stored = agent.client.map(new)
        assert int((stored.grid.data == FREE).sum()) == 100  # the second map, not the first
    finally:
        _close(agent)


def test_an_order_over_the_session_is_taken_up_without_a_restart(server: ServerThread) -> None:
    # the whole path: the operator's POST /orders, the server's session, the agent's serve
    world = load_world("gateway")
    robot = SimRobot(world, world.default_start, seed=2)
    agent = _agent(server, "worker", robot)
    agent.max_steps = 6
    op = PikeClient(server.url, OP_KEY)
    done = threading.Event()
    t = threading.Thread(target=agent.serve, args=("explore",),
                         kwargs={"stay": True, "should_exit": done.is_set}, daemon=True)
    t.start()
    try:
        _wait(lambda: any(p["latest_version"] for p in op.places()), 120.0)
        start = next(p for p in op.places() if p["latest_version"])
        assert op.order(agent.agent_id, "refine", start["name"])["version"] == 1
        _wait(lambda: any(e.get("order") == 1 for e in agent.events), 120.0)
        done.set()
        t.join(HANG_S)
        ran = [(e["mode"], e["outcome"], e.get("order")) for e in agent.events if "outcome" in e]
        assert ran[0][0] == "explore" and ran[0][1] in ("done", "preempted")
        assert ran[-1] == ("refine", "done", 1)
        authors = [m["author"] for m in op.maps(start["id"])]
        assert authors[-1] == "worker" and len(authors) >= 2  # the refined version
    finally:
        done.set()
        agent.control.set("halted")
        t.join(HANG_S)
        _close(agent)
        op.close()


def test_a_way_to_a_doorway_keeps_out_of_the_places_other_doorways(server: ServerThread) -> None:
    """The way planned to a reserved doorway never runs through another doorway of the
    place (a robot standing in a doorway it does not hold can meet one crossing it: issue
    14's rule, found by the building test's doorway watch). A 6 × 3 m room whose south wall
    holds two doorways 3 m apart; the robot stands inside, beside the first."""
    res = 0.1
    data = np.full((32, 62), FREE, dtype=np.float32)  # x -0.1..6.1, y -0.1..3.1
    data[:2, :] = data[-1:, :] = data[:, :1] = data[:, -1:] = 1.0  # walls; the south one 0.2 m
    for cx in (1.5, 4.5):  # two 0.9 m doorways in the south wall, and 1 m of the hall beyond
        c0, c1 = int((cx - 0.45 + 0.1) / res), int((cx + 0.45 + 0.1) / res)
        data[:2, c0:c1] = FREE
    grid = OccupancyGrid(np.vstack([np.full((10, 62), FREE, dtype=np.float32), data]), res,
                         (-0.1, -1.1))
    agent = _agent(server, "aike-1", SimRobot(load_world("office"), seed=1), session=False)
    try:
        pid = agent._create_place("two-doors")  # noqa: SLF001 - the agent's own steps, driven
        agent.here = Here(pid, (0.0, 0.0))
        agent.client.create_gateway(pid, 1.5, 0.0, 0.9)
        second = agent.client.create_gateway(pid, 4.5, 0.0, 0.9)
        keep_out = agent._doorways_mask(  # noqa: SLF001
            grid, agent._doorways_here(), but=int(second["id"])  # noqa: SLF001
        )
        rows, cols = np.indices(grid.data.shape)
        xs, ys = grid.origin[0] + (cols + 0.5) * res, grid.origin[1] + (rows + 0.5) * res
        # the first doorway, its wall line ± DOORWAY_KEEP_OFF_M, its width + a margin
        first_zone = (np.abs(ys) < 0.4) & (np.abs(xs - 1.5) < 0.5)
        second_zone = (np.abs(ys) < 0.4) & (np.abs(xs - 4.5) < 0.5)
        assert keep_out[first_zone].all()
        assert not keep_out[second_zone].any()  # the one held is crossed
        found = agent._approach(  # noqa: SLF001
            grid, free_space(grid) & ~keep_out, (1.5, 0.8), (4.5, 0.0)
        )
        assert found is not None
        reach, approach, beyond = found
        assert not reach[first_zone].any()
        assert approach == pytest.approx((4.5, 0.6)) and beyond == pytest.approx((4.5, -0.7))
        # without the rule the robot's reach runs through the first doorway, into the hall
        unruled = agent._approach(grid, free_space(grid), (1.5, 0.8), (4.5, 0.0))  # noqa: SLF001
        assert unruled is not None and unruled[0][first_zone].any()
    finally:
        _close(agent)


def test_a_doorway_another_place_has_unexplored_is_not_registered_again(
    server: ServerThread,
) -> None:
    """A place mapped finds a doorway that a neighbour already has as an unexplored gateway
    (a room's second door onto the corridor): the places laid out by their links put the two
    within ``SAME_GATEWAY_M``, so it is that gateway seen from its far side, not a second
    gateway for one doorway (two reservations: two robots could cross it from its two
    sides). Farther off, it is a doorway of its own."""
    agent = _agent(server, "aike-1", SimRobot(load_world("office"), seed=1), session=False)
    try:
        a = agent._create_place("corridor")  # noqa: SLF001 - the agent's own steps, driven
        b = agent._create_place("room")  # noqa: SLF001
        # the room's frame lies 2 m east of the corridor's (a link: (2, 0) in A is (0, 0) in B)
        agent.client.create_gateway(a, 2.0, 0.0, 0.9, place_b=b, x_b=0.0, y_b=0.0)
        second = int(agent.client.create_gateway(a, 4.0, 1.0, 0.9)["id"])  # (2, 1) in B
        gateways = agent.client.gateways()
        twin = agent._twin_elsewhere  # noqa: SLF001
        assert twin(b, (2.3, 0.9), gateways) == second
        assert twin(b, (2.0 + SAME_GATEWAY_M + 0.05, 1.0), gateways) is None
        assert twin(b, (2.0, 1.0 - SAME_GATEWAY_M - 0.05), gateways) is None
        assert twin(a, (4.0, 1.0), gateways) is None  # its own place's gateway: not a twin
        # once the doorway is crossed and linked it is no longer a twin to keep out
        agent._reserve(second)  # noqa: SLF001
        agent.client.link_gateway(second, b, 2.0, 1.0)
        agent._release_gateway(second)  # noqa: SLF001
        assert twin(b, (2.3, 0.9), agent.client.gateways()) is None
    finally:
        _close(agent)


@pytest.mark.parametrize("seed", [3, 4])
def test_a_new_gateway_is_crossed_between_jambs_never_in_open_floor(
    server: ServerThread, seed: int
) -> None:
    """A new gateway is crossed only where the side sonars, on its wall line, read a
    doorway's jambs no farther apart than its width allows (``JAMB_RATIO``,
    ``JAMB_SLACK_M``). The building test
    once linked a 'gateway' 0.5 m off a room's far wall, 3.2 m from any door: too near the
    wall to feel along, the robot drove across open floor and called it a crossing. Here, in
    the office (the place frame the world's, the map the world's walls, realistic noise): a
    0.9 m gateway 0.5 m north of the south-west room's south wall is refused, the robot back
    on its side; the real 0.9 m doorway of that room is crossed from the corridor. (Where
    the look ahead at an offset shows an echo inside the opening, the wall off to the side
    with the belief off across the gateway, the robot does not drive in there: refused as
    blocked at every offset before any jamb reading.)"""
    from aike_agent.crossing import JAMB_RATIO, JAMB_SLACK_M

    world = load_world("office")
    grid, _ = _world_grid(world)
    door = next(d for d in world_doors("office") if (d.x, d.y) == (3.5, -0.1))
    cases = [
        # (start, gateway, crossed?): in the room 0.8 m west of the false gateway; in the
        # corridor 0.9 m north of the doorway
        ((2.6, -3.3), (3.4, -3.3), False),
        ((door.x, 0.8), (door.x, door.y), True),
    ]
    for k, (start, (gx, gy), crossed) in enumerate(cases):
        robot = SimRobot(world, start, seed=seed + 10 * k, heading=0.0)
        agent = _agent(server, f"jambs-{seed}-{k}", robot, session=False)
        try:
            pid = agent._create_place(f"office-{seed}-{k}")  # noqa: SLF001 - its own steps
            agent.here = Here(pid, (-start[0], -start[1]))  # odometry starts at the truth
            gid = int(agent.client.create_gateway(pid, gx, gy, door.width)["id"])
            agent._reserve(gid)  # noqa: SLF001
            if crossed:
                ux, uy = agent._cross(grid, (gx, gy), gid, width=door.width)  # noqa: SLF001
                assert (ux, uy) == (0.0, -1.0)  # north to south, into the room
                assert robot.true_pose.y < door.y - 0.4  # through the doorway, past its wall
            else:
                with pytest.raises(
                    ValueError, match="open floor, not a doorway|blocked at every offset"
                ) as exc:
                    agent._cross(grid, (gx, gy), gid, width=door.width)  # noqa: SLF001
                if "open floor" in str(exc.value):
                    # the span read: the south wall's 0.5 m and the room's 3 m to the north
                    span = float(str(exc.value).split("(")[1].split(" m apart")[0])
                    assert span > JAMB_RATIO * door.width + JAMB_SLACK_M
                # back on its side of the line it would not cross (west of x = 3.4)
                assert robot.true_pose.x < gx - 0.3
        finally:
            _close(agent)


@pytest.mark.parametrize("known", [False, True])
def test_a_robot_stays_out_of_a_doorway_another_stands_in_and_crosses_once_it_clears(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch, known: bool
) -> None:
    """Before it drives into a doorway another agent reports itself by (or whose opening it
    has just felt), the robot looks ahead with its front sonar and waits while something
    stands in it, whatever its own belief says (a robot lost by a door's spacing along the
    corridor crossed the look-alike door that another robot held: the building test's
    held-out seeds). In the office a second agent's robot stands in the south-west room's
    doorway and says so; the first, holding that gateway (new or crossed before), never
    comes within the doorway's wall band and gives up (``DoorwayOccupied``: the doorway is
    not at fault, nor reported). When the second drives on into the room (on the first
    one's first wait; for a new gateway, before its next try) the first crosses."""
    import aike_agent.crossing as crossing
    from aike_agent.crossing import DoorwayOccupied

    world = load_world("office")
    # the map as the place's mapper left it: the doorway open (no robot in it then)
    grid, _ = _world_grid(world)
    door = next(d for d in world_doors("office") if (d.x, d.y) == (3.5, -0.1))
    monkeypatch.setattr(crossing, "CLEAR_LOOKS", 3)  # fewer looks; the rule is the same
    for k, clears in enumerate((False, True)):
        shared = SharedWorld(world)
        start = (door.x, 0.8)
        robot = shared.add("crosser", start, seed=21 + k, heading=-math.pi / 2)
        other = shared.add("in-doorway", (door.x, door.y), seed=31 + k, heading=-math.pi / 2)
        nearest = [math.inf]  # the crosser's closest approach to the doorway's wall line
        advance = robot._advance  # noqa: SLF001 - our simulator's own step, watched

        def watched(dt_s: float, advance: Any = advance, robot: SimRobot = robot,
                    nearest: list[float] = nearest) -> None:
            advance(dt_s)
            nearest[0] = min(nearest[0], abs(robot.true_pose.y - door.y))

        monkeypatch.setattr(robot, "_advance", watched)
        tag = f"{int(known)}-{k}"
        agent = _agent(server, f"waiter-{tag}", robot, session=False)
        stander = _agent(server, f"stander-{tag}", other, session=False)
        try:
            pid = agent._create_place(f"doorway-{tag}")  # noqa: SLF001 - its own steps, driven
            agent.here = Here(pid, (-start[0], -start[1]))  # odometry starts at the truth
            gid = int(agent.client.create_gateway(pid, door.x, door.y, door.width)["id"])
            # the other agent knows where it stands in the place (the frame is the world's)
            # and reports it, as every agent does
            stander.here = Here(pid, (-door.x, -door.y))
            _wait(lambda pid=pid, agent=agent, stander=stander: any(
                a["agent_id"] == stander.agent_id for a in agent.client.positions(pid)))
            agent._reserve(gid)  # noqa: SLF001
            how = {"known": True} if known else {"width": door.width}
            if not clears:
                with pytest.raises(DoorwayOccupied):
                    agent._cross(grid, (door.x, door.y), gid, **how)  # noqa: SLF001
                # never in the doorway band (0.25 m either side of its wall line) beside it
                assert nearest[0] > 0.25 + robot.radius_m
                continue
            if not known:
                # a new gateway: the feel along the wall finds the opening hidden by the robot
                # the server places there, and the crossing is left for later; once that
                # robot has gone on, the next try crosses
                with pytest.raises(DoorwayOccupied):
                    agent._cross(grid, (door.x, door.y), gid, **how)  # noqa: SLF001
                assert nearest[0] > 0.25 + robot.radius_m
                assert not other.move(1.5).stalled
                _wait(lambda pid=pid, agent=agent: all(
                    a["y"] < door.y - 1.0 for a in agent.client.positions(pid)
                    if a["agent_id"] != agent.agent_id))
                agent._cross(grid, (door.x, door.y), gid, **how)  # noqa: SLF001
                assert robot.true_pose.y < door.y - 0.4  # through the doorway
                continue
            sleep = agent.control.sleep
            waits: list[float] = []

            def on_wait(seconds: float, sleep: Any = sleep, other: SimRobot = other,
                        waits: list[float] = waits) -> None:
                if not waits:
                    assert not other.move(1.5).stalled  # on into the room, out of the way
                waits.append(seconds)
                sleep(seconds)

            monkeypatch.setattr(agent.control, "sleep", on_wait)
            agent._cross(grid, (door.x, door.y), gid, **how)  # noqa: SLF001
            assert waits, "the robot looked before it went in, and waited"
            assert robot.true_pose.y < door.y - 0.4  # through the doorway
        finally:
            _close(agent)
            _close(stander)


@pytest.mark.parametrize("aside", [0.0, 0.2])
def test_a_robot_does_not_drive_into_a_doorway_it_sees_a_robot_in_that_says_nothing(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch, aside: float
) -> None:
    """A robot standing in a doorway that no agent reports there (a robot lost along the
    corridor reports itself where it believes it is: CI saw two robots in one doorway so),
    in the middle or ``aside`` of it. The robot crossing that doorway (crossed before: the
    feel finds the opening beside the other robot, or none, and the crossing falls back on
    the scan match) looks ahead at each offset and drives into none that shows something in
    the doorway: it never runs into the other robot (which driving in blind at the first
    offset did), and the crossing ends refused."""
    world = load_world("office")
    grid, _ = _world_grid(world)
    door = next(d for d in world_doors("office") if (d.x, d.y) == (3.5, -0.1))
    shared = SharedWorld(world)
    start = (door.x, 0.8)
    robot = shared.add("crosser", start, seed=51, heading=-math.pi / 2)
    there = (door.x + aside, door.y)
    shared.add("silent", there, seed=52, heading=-math.pi / 2)
    nearest = [math.inf]  # the closest the two robots' centres came
    advance = robot._advance  # noqa: SLF001 - our simulator's own step, watched

    def watched(dt_s: float) -> None:
        advance(dt_s)
        p = robot.true_pose
        nearest[0] = min(nearest[0], math.hypot(p.x - there[0], p.y - there[1]))

    monkeypatch.setattr(robot, "_advance", watched)
    agent = _agent(server, f"looker-{aside}", robot, session=False)
    try:
        pid = agent._create_place(f"silent-doorway-{aside}")  # noqa: SLF001
        agent.here = Here(pid, (-start[0], -start[1]))  # odometry starts at the truth
        gid = int(agent.client.create_gateway(pid, door.x, door.y, door.width)["id"])
        agent._reserve(gid)  # noqa: SLF001
        # refused: blocked at every offset, or the opening felt and something seen in it
        with pytest.raises(ValueError, match="blocked at every offset|stays in the doorway"):
            agent._cross(grid, (door.x, door.y), gid, known=True,  # noqa: SLF001
                         opening_m=door.width)
        assert nearest[0] > 2 * robot.radius_m + 0.05, nearest  # never touching
    finally:
        _close(agent)


def test_a_scan_for_the_pose_leaves_out_the_echoes_off_other_robots(
        server: ServerThread) -> None:
    """The scans the pose is corrected from (relocalise, recovery) leave out what echoes off
    another robot where it reports it stands: a robot is not a wall, and one by a corridor's
    wall reads as a door's jamb to the wall odometry and the matcher. In the office corridor
    a second agent's robot stands 1 m east of the first, which scans: the plain full-turn
    scan hears it; the scan for the pose keeps every other echo and none off it."""
    from aike_agent.robot.base import scan_full_turn

    world = load_world("office")
    shared = SharedWorld(world)
    start, there = (6.0, 0.8), (7.0, 0.8)
    robot = shared.add("scanner", start, seed=41, noise="none", heading=0.0)
    other = shared.add("standing", there, seed=42, noise="none", heading=0.0)
    agent = _agent(server, "scanner", robot, session=False)
    stander = _agent(server, "standing", other, session=False)
    try:
        pid = agent._create_place("corridor")  # noqa: SLF001 - the agent's own steps, driven
        agent.here = Here(pid, (-start[0], -start[1]))  # the place frame is the world's
        stander.here = Here(pid, (-there[0], -there[1]))
        _wait(lambda: any(a["agent_id"] == stander.agent_id for a in agent.client.positions(pid)))

        def ends(rays: list[Any]) -> list[tuple[float, float]]:
            # echo points, in the world (odometry started at the truth)
            return [(r.x + r.range_m * math.cos(r.bearing) + start[0],
                     r.y + r.range_m * math.sin(r.bearing) + start[1])
                    for r in rays if r.range_m is not None]

        def off_other(p: tuple[float, float]) -> bool:
            return math.hypot(p[0] - there[0], p[1] - there[1]) < 0.55

        plain = ends(scan_full_turn(robot))
        walls = ends(agent._scan_of_walls())  # noqa: SLF001
        assert any(off_other(p) for p in plain)  # the other robot echoes
        assert not any(off_other(p) for p in walls)
        # the rest is kept: the corridor's walls, as the plain scan has them
        assert len(walls) >= len([p for p in plain if not off_other(p)]) - 2
    finally:
        _close(agent)
        _close(stander)


def test_a_way_to_a_doorway_that_stays_blocked_is_not_the_doorways_fault(
        server: ServerThread) -> None:
    """When the way to a new gateway's doorway stays blocked (here two robots the agent
    knows nothing of stand across the office corridor between it and the south-west room's
    doorway), the crossing ends in ``WayBlocked``: a way problem, retried later with the
    pose corrected, not a doorway shown impassable (the building test's lost rooms: every
    agent reported one doorway impassable for 'could not reach' its approach)."""
    from aike_agent.crossing import WayBlocked

    world = load_world("office")
    grid, _ = _world_grid(world)
    door = next(d for d in world_doors("office") if (d.x, d.y) == (3.5, -0.1))
    shared = SharedWorld(world)
    start = (6.5, 0.8)
    robot = shared.add("crosser", start, seed=51, heading=math.pi)
    for k, y in enumerate((0.35, 1.25)):  # 0.46 m between them: too narrow for a Pioneer
        shared.add(f"blocker-{k}", (4.8, y), seed=61 + k)
    agent = _agent(server, "blocked-way", robot, session=False)
    try:
        pid = agent._create_place("corridor")  # noqa: SLF001 - the agent's own steps, driven
        agent.here = Here(pid, (-start[0], -start[1]))  # odometry starts at the truth
        gid = int(agent.client.create_gateway(pid, door.x, door.y, door.width)["id"])
        agent._reserve(gid)  # noqa: SLF001
        with pytest.raises(WayBlocked, match=f"gateway {gid}"):
            agent._cross(grid, (door.x, door.y), gid, width=door.width)  # noqa: SLF001
        assert robot.true_pose.x > 4.8  # it never got past them
    finally:
        _close(agent)
