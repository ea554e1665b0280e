"""End to end (issue 5): a PIKE server in a thread on SQLite and three simulated agents
exploring the built-in ``office`` at full speed in one shared world. Checked from the
simulator's truth: the places and gateways the fleet reports, that no two robots are ever in
one doorway at once, and the merged building map."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from aike_agent.client import PikeClient
from aike_agent.robot.sim import SimRobot
from pike_server.app import create_app
from pike_server.demo import DemoFleet, ServerThread
from pike_server.settings import Settings
from shared.accuracy import accuracy
from shared.grid import OccupancyGrid
from shared.rosmap import load_world, room_labels, world_doors

#: Server TTLs for these runs (see the ``server`` fixture): liveness bounds, not speed goals.
LIVENESS_TTL_S = 300.0
OP_KEY = "op-key-for-building-tests-0123456789ab"
FLEET_KEY = "fleet-key-for-building-tests-012345678"


#: (door, {robot: its true position}, {agent: (its reservations, the place it believes it is in)})
Conflict = tuple[int, dict[str, tuple[float, float]], dict[str, tuple[list[int], int | None]]]


class DoorwayWatch:
    """Checks, at every motion increment of every robot (each advance of a simulated robot's
    clock), whether two robots stand in one doorway: an event hook, not a sampling thread."""

    def __init__(self, fleet: DemoFleet, doors: list[tuple[float, float, float, bool]]) -> None:
        self.fleet = fleet
        self.doors = doors
        self.checks = 0
        #: (door, robots in it with their true positions, what each agent then held: its
        #: gateway reservations, and the place it believed it was in)
        self.conflicts: list[Conflict] = []
        self._lock = threading.Lock()

    def _inside(self, x: float, y: float, door: tuple[float, float, float, bool]) -> bool:
        dx, dy, width, horizontal = door
        along, across = (x - dx, y - dy) if horizontal else (y - dy, x - dx)
        return abs(along) < width / 2 and abs(across) < 0.25  # the wall's thickness and a bit

    def check(self) -> None:
        shared = getattr(self.fleet, "shared", None)
        if shared is None:
            return
        poses = shared.poses()
        with self._lock:
            self.checks += 1
            for k, door in enumerate(self.doors):
                inside = {
                    n: (round(p.x, 2), round(p.y, 2))
                    for n, p in poses.items()
                    if self._inside(p.x, p.y, door)
                }
                if len(inside) > 1 and len(self.conflicts) < 20:
                    held = {
                        a.name: (sorted(a.held_reservations), a.here and a.here.place_id)
                        for a in self.fleet.agents
                    }
                    self.conflicts.append((k, inside, held))

    def install(self, monkeypatch: pytest.MonkeyPatch) -> DoorwayWatch:
        """Check after every advance of any simulated robot's clock (a robot's pose moves
        increment by increment, each followed by one)."""
        advance = SimRobot._advance  # noqa: SLF001 - our simulator's own step, hooked

        def hooked(robot: SimRobot, dt_s: float) -> None:
            advance(robot, dt_s)
            self.check()

        monkeypatch.setattr(SimRobot, "_advance", hooked)
        return self


def _sides(door: tuple[float, float, float, bool]) -> list[tuple[float, float]]:
    """Two points half a metre either side of a doorway, across it."""
    return [(0.0, -0.5), (0.0, 0.5)] if door[3] else [(-0.5, 0.0), (0.5, 0.0)]


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServerThread]:
    # the TTLs bound how long a dead agent's work waits for another; no agent dies here, and
    # on a loaded machine the threads that renew (three agents, the server and the simulator
    # in one process) can be starved past the defaults: a lease lapsed at load 15 on 2 cores
    settings = Settings(data_dir=tmp_path, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True,
                        lease_ttl_s=LIVENESS_TTL_S, reservation_ttl_s=LIVENESS_TTL_S,
                        agent_timeout_s=LIVENESS_TTL_S)
    srv = ServerThread(create_app(settings)).start()
    yield srv
    srv.stop()


#: The merged map's accuracy over the whole building, at least (measured 0.876-0.894 over the
#: development seeds 0-3 of benchmarks/bench_building.py, when it was set; docs/BUILDING_BENCH.md
#: has 0.895 for development seed 0 and 0.890 for held-out seed 10, at fd89fe4).
MIN_BUILDING_ACCURACY = 0.85
#: The robots' noise seeds this test runs: development seeds 0 and 1 of bench_building.py
#: (DEV_SEEDS) and its first held-out seed, 10 (HELD_OUT_SEEDS[0], the one its standard
#: command runs): a seed no constant of the fleet was chosen on. Until 7930a8c held-out
#: seeds were not run here, because seed 40 failed (below). Seeds 10 and 20 once showed two robots
#: in one doorway under load (a robot lost along the corridor crossing the look-alike door
#: beside the one it held); since the look ahead before a doorway (a174de7) no run has, but
#: in the runs of this test at 4e30775..cb3dfef seed 10 passed 2 of 2, seed 20 3 of 4, seed
#: 30 1 of 1 and seed 40 0 of 4: the NE room never became a place (seed 20: every agent
#: gave up on its doorway, "could not reach"; seed 40: the corridor never registered it: its
#: exploration ended done, and its map has the wall there in two broken one-cell rows, so no
#: row shows the gap between three wall cells each side, the detector's jamb rule). The code
#: must change before they join (issue 16). The run also varies with the threads'
#: timing (who gets a token first, where the others stand): at d4f39dc seeds 0 and 1 lost a
#: room in 1 of 6 runs (three agents each failed its door once, beside the others); since
#: the second try after a crowded failure (9825cc5) 21 of 22 runs of seeds 0 and 1 mapped
#: all 7 rooms, one linked a look-alike (a false gateway crossed at the real door 1.7 m
#: along: the belief off by as much), and seeds 10, 20 and 30 passed 1 of 1, 40 0 of 1.
#: At 019dccc seeds 0 and 1 passed 1 of 1, and in a one-fleet script with this test's room,
#: link and doorway checks (not its accuracy) 30 passed 1 of 1, 40 0 of 1 (6 of 7 rooms); with
#: doorways beside each other reserved as one (fd89fe4) 0 and 1 1 of 1, the script's 10 and
#: 20 1 of 1. In that script before the look-alike check (5ce45be) 1 of 7 runs of seeds 0
#: and 1 linked a look-alike; at c069c09 (that check, fewer false openings felt, robots
#: waiting out of doorways) 6 of 6 were whole, with no look-alike crossing; 40 still 6 of 7.
#: CI at 31254e4 failed once on seed 0: a false gateway in the corridor's north wall 1.4 m
#: from the door at x = 5.0, that door not yet crossed and as confident, was linked through
#: it. Since the opening felt nearer a doorway beside is taken for that one's (dbddd5b) and
#: the dock survey frees the walls the first robot drew on the others (45db40b), the
#: script's runs of seeds 0 and 1 at these two were whole 8 of 8 times; at dbddd5b 10, 20
#: and 30 2 of 2 each; 40 0 of 3 (its NE door: the corridor map has the wall east of it a
#: cell south, and the sliver where the two pieces meet joins room and corridor round it).
#: CI at b25077b failed once on seed 1 (two robots in one doorway); the script's runs at
#: 31d1283 were whole 4 of 4 (seeds 0 and 1), at eac1f35 4 of 5 (seed 0 had two robots in
#: one doorway: one lost a door's spacing along the corridor stood in the doorway another
#: drove into without looking, its opening not felt); since the look before every doorway
#: (274f375) 0 and 1 6 of 6, 10 and 20 1 of 1 each. Seed 40's NE door: the corridor map
#: had the wall east of it a cell south of the wall west of it, so no grid row showed the
#: gap between its jambs; since the fleet's rule reads such a stepped door (7930a8c: jambs
#: in line, in rows next to each other) 0, 1, 10, 20, 30 and 40 were whole 1 of 1 each
#: (and 40 twice more with a looser first version of the rule, which also cut the
#: corridor's west end at a false gap and so failed seed 30 once: two robots in one
#: doorway, one of them in the false place).
SEEDS = (0, 1, 10)


@pytest.mark.timeout(3600)  # a hang bound for a long simulation, not a speed goal
@pytest.mark.parametrize("seed", SEEDS)
def test_three_agents_explore_office_into_places_joined_at_its_doors(
    server: ServerThread, monkeypatch: pytest.MonkeyPatch, seed: int
) -> None:
    world = load_world("office")
    doors = [(d.x, d.y, d.width, d.horizontal) for d in world_doors("office")]
    fleet = DemoFleet(server.url, FLEET_KEY, "office", 3, seed=seed)
    watch = DoorwayWatch(fleet, doors).install(monkeypatch)
    fleet.start()
    op = PikeClient(server.url, OP_KEY)
    try:
        # a bound on a hang only (an agent that never finishes), not on speed
        assert fleet.join(1800.0), "the agents did not finish"
        assert set(fleet.outcomes.values()) == {"done"}, fleet.outcomes
        assert watch.checks > 1000  # every motion increment was looked at
        assert watch.conflicts == [], "two robots in one doorway"

        places = op.places()
        gateways = op.gateways()
        linked = [g for g in gateways if g["place_b"] is not None]
        # each gateway carries the direction across it and its detector's confidence (issue 9)
        assert all(g["direction"] is not None and 0.0 <= g["confidence"] <= 1.0
                   for g in gateways), gateways
        for p in places:
            assert op.maps(p["id"]), f"place {p['name']} has no map"

        building = op._json("GET", "/map")  # noqa: SLF001 - the JSON route as served
        grid = OccupancyGrid.from_wire(building)
        # the start place's frame is the dock's: the first robot's start, whoever mapped it
        sx, sy = fleet.frame_origin
        offsets = {p["place_id"]: (p["x"], p["y"]) for p in building["places"]}
        rooms = room_labels(world, world_doors("office"))

        def room_at(x: float, y: float) -> int:
            r, c = world.cell_of(x + sx, y + sy)
            return int(rooms[r, c])

        # every room (and the corridor) became a place: a place's frame begins in each
        place_room = {pid: room_at(x, y) for pid, (x, y) in offsets.items()}
        door_rooms = [
            {room_at(d[0] + dx - sx, d[1] + dy - sy) for dx, dy in _sides(d)} for d in doors
        ]
        all_rooms = set().union(*door_rooms)
        assert len(all_rooms) == 7 and 0 not in all_rooms
        assert set(place_room.values()) >= all_rooms, (place_room, all_rooms)
        # the gateways join them as the world's doors do: each door joined once, between
        # the places of the two rooms it connects
        joined = []
        for g in linked:
            ox, oy = offsets[g["place_a"]]
            wx, wy = g["x"] + ox + sx, g["y"] + oy + sy
            near = min(
                range(len(doors)), key=lambda k: math.hypot(doors[k][0] - wx, doors[k][1] - wy)
            )
            # doors are at least 2.4 m apart: 0.5 m names one without doubt
            assert math.hypot(doors[near][0] - wx, doors[near][1] - wy) < 0.5, (g, wx, wy)
            assert {place_room[g["place_a"]], place_room[g["place_b"]]} == door_rooms[near], g
            joined.append(near)
        assert sorted(joined) == list(range(len(doors))), joined
        # the merged map, by the paper's metric against the whole building
        place_acc, _ = accuracy(grid, world, (sx, sy))
        building_acc, building_cov = accuracy(grid, world, (sx, sy), building=True)
        assert building_acc >= MIN_BUILDING_ACCURACY, (building_acc, building_cov)
        assert place_acc >= 0.7, place_acc
    finally:
        fleet.stop()
        op.close()


@pytest.mark.timeout(1800)  # a hang bound (start-up and shutdown on a loaded machine)
def test_pike_demo_prints_where_to_look_and_stops_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    """``pike demo`` (what ``make demo`` runs): server and agents start, the URLs are printed,
    the API answers, and Ctrl-C (SIGINT) stops everything with exit status 0."""
    import os
    import signal
    import subprocess
    import sys

    from pike_server.demo import free_port

    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIKE_")}
    env["PIKE_DATA_DIR"] = str(tmp_path)
    env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "pike"),
            "demo",
            "--port",
            str(port),
            "--speed",
            "max",
            "--agents",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 600.0  # a bound on a hang only, not on start-up time
        while time.monotonic() < deadline and "Ctrl-C" not in "".join(lines):
            assert proc.poll() is None, "".join(lines)
            time.sleep(0.1)
        text = "".join(lines)
        assert f"http://127.0.0.1:{port}/api/v1" in text and "/docs" in text, text
        op = PikeClient(
            f"http://127.0.0.1:{port}",
            __import__("json").loads((tmp_path / "keys.json").read_text())["operator_key"],
        )
        try:
            assert len(op.agents()) == 2
        finally:
            op.close()
        proc.send_signal(signal.SIGINT)
        proc.wait(600.0)  # bounds a hang only; how fast it stops is not under test
        reader.join(60.0)
        rest = "".join(lines)
        assert proc.returncode == 0, rest
        assert "Traceback" not in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
        if proc.stdout is not None:
            proc.stdout.close()
