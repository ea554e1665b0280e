"""Navigation (issue 5): one agent explores the office into a library of places; then ten
seeded trials each put a new robot at a random pose in a mapped place and navigate to another
by name. Checked from the simulator's truth: the robot ends in the goal's room. A place flag
calls its handler before the agent leaves that place. The trials are those of
``benchmarks/bench_navigation.py`` (docs/NAVIGATION.md)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from aike_agent.client import PikeClient
from aike_agent.crossing import passed_doorway
from aike_agent.place_graph import first_step, neighbours, plan_route
from pike_server.app import create_app
from pike_server.demo import ServerThread
from pike_server.settings import Settings
from shared.grid import FREE, OCCUPIED, OccupancyGrid

ROOT = Path(__file__).resolve().parent.parent
OP_KEY = "op-key-for-navigation-tests-0123456789"
FLEET_KEY = "fleet-key-for-navigation-tests-012345"


def _bench() -> Any:
    spec = importlib.util.spec_from_file_location(
        "bench_navigation", ROOT / "benchmarks" / "bench_navigation.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_navigation"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(3600)  # a hang bound for a long simulation, not a speed goal
def test_nine_of_ten_seeded_trials_reach_the_named_place(tmp_path: Path) -> None:
    bench = _bench()
    settings = Settings(data_dir=tmp_path, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True)
    srv = ServerThread(create_app(settings)).start()
    op = PikeClient(srv.url, OP_KEY)
    try:
        # the start place carries a flag: whoever leaves it runs the flag's handler first
        start_id = int(op.create_place("start", flags=["elevator"])["id"])
        origin = bench.build_library(srv.url, FLEET_KEY)
        # the library's robots are out of the trials' world, and out of every place on the
        # server: no trial plans round, or drops the echoes near, a robot not there
        assert all(op.positions(int(p["id"])) == [] for p in op.places())
        called: list[tuple[str, int]] = []
        handlers = {"elevator": lambda agent, place_id: called.append((agent.name, place_id))}
        rows = bench.run_trials(srv.url, OP_KEY, FLEET_KEY, 10, origin, handlers=handlers)
        # so is every trial's robot after its trial
        assert all(op.positions(int(p["id"])) == [] for p in op.places())
    finally:
        op.close()
        srv.stop()
    reached = [r for r in rows if r[4]]
    assert len(reached) >= 9, rows
    # every trial that set out from the start place called the handler there, once per
    # departure; no other place has the flag
    left_start = {f"nav-{k}" for k, here, _goal, _outcome, _ok in rows if here == "start"}
    assert left_start, rows
    assert {name for name, _ in called} >= left_start
    assert {pid for _, pid in called} == {start_id}


#: The held-out trials reached, at least: ``bench_navigation.HELD_OUT[0]`` (``held-out-a``: a
#: library three agents mapped with robot seeds 10-12, trials drawn with seed 1), never used
#: to choose a constant. Measured at 45db40b: 8 of 10 (docs/NAVIGATION.md), and 9, 10 and
#: 10 of 10 in three more runs of that set; 6 at 1e9dc0a (the library's threads' timing
#: shapes it, so a run varies). The development trials above reach 9.
MIN_HELD_OUT_REACHED = 7


@pytest.mark.timeout(3600)  # a hang bound for a long simulation, not a speed goal
def test_held_out_trials_reach_the_named_place(tmp_path: Path) -> None:
    bench = _bench()
    held_out = bench.HELD_OUT[0]
    settings = Settings(data_dir=tmp_path, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True)
    srv = ServerThread(create_app(settings)).start()
    try:
        origin = bench.build_library(
            srv.url, FLEET_KEY, held_out.library_agents, held_out.library_seed
        )
        rows = bench.run_trials(
            srv.url, OP_KEY, FLEET_KEY, 10, origin, trial_seed=held_out.trial_seed
        )
    finally:
        srv.stop()
    assert sum(1 for r in rows if r[4]) >= MIN_HELD_OUT_REACHED, rows


def test_a_point_past_a_doorway_lies_in_the_place_beyond_it() -> None:
    # a room entered at its origin, a wall 0.7 m north of it with a doorway at x = 0: a
    # point north of the wall and near the doorway is past it; one inside is not, nor one
    # north of the wall but far along it (another doorway's business)
    res = 0.05
    grid = OccupancyGrid.unknown(80, 120, res, (-3.0, -2.0))
    grid.data[:, :] = FREE
    r, _ = grid.world_to_cell(0.0, 0.7)
    grid.data[r, :] = OCCUPIED
    c0, c1 = grid.world_to_cell(-0.45, 0.7)[1], grid.world_to_cell(0.45, 0.7)[1]
    grid.data[r, c0 : c1 + 1] = FREE
    doors = [(7, 0.0, 0.7)]
    assert passed_doorway(grid, 0.3, 1.4, doors) == 7
    assert passed_doorway(grid, 0.3, 0.2, doors) is None
    assert passed_doorway(grid, 0.0, 0.8, doors) is None  # in the doorway itself
    assert passed_doorway(grid, 2.9, 1.4, doors) is None


def test_look_alikes_are_told_apart_by_the_places_their_doorways_lead_to() -> None:
    def gw(i: int, a: int, b: int | None) -> dict[str, Any]:
        linked = b is not None
        return {"id": i, "place_a": a, "place_b": b, "x": 1.0, "y": 0.0,
                "x_b": 0.0 if linked else None, "y_b": 0.7 if linked else None}

    # a corridor (1) with rooms 2 and 3; room 3 has a doorway to a room never mapped
    gateways = [gw(1, 1, 2), gw(2, 1, 3), gw(3, 3, None)]
    assert neighbours({2, 3}, gateways) == {1}
    assert neighbours({1}, gateways) == {2, 3}
    step = first_step(2, 3, gateways)
    assert step is not None and [(g["id"], into) for g, into in step] == [(1, 1)]
    assert plan_route(2, 3, gateways) is not None
    # at the goal already: any linked doorway of it
    step = first_step(3, 3, gateways)
    assert step is not None and [(g["id"], into) for g, into in step] == [(2, 1)]
    assert first_step(4, 3, gateways) is None


def test_a_place_fitting_nearly_as_well_as_the_best_is_a_look_alike() -> None:
    # the look-alike rule (aike_agent.pose.look_alike_floor): another place whose library
    # match lies within LOCALISE_MARGIN of the best, or scores LOCALISE_SHARE of it, is a
    # look-alike, whichever admits more; one below both is not
    from aike_agent.pose import LOCALISE_MARGIN, LOCALISE_SHARE, look_alike_floor

    for best in (0.05, 0.15, 0.3, 0.5, 0.7, 0.9):
        floor = look_alike_floor(best)
        assert best - LOCALISE_MARGIN >= floor - 1e-12, best  # within the margin: alike
        assert best * LOCALISE_SHARE >= floor - 1e-12, best  # at the share: alike
        below = min(best - LOCALISE_MARGIN, best * LOCALISE_SHARE) - 0.01
        assert below < floor, best  # below both: not
    # a poor best (a robot's map reaching through a doorway): a place a quarter lower is
    # alike, though further below it than the margin
    poor = 0.4
    assert poor - 0.75 * poor > LOCALISE_MARGIN and 0.75 * poor >= look_alike_floor(poor)
    # a best at or below zero: the margin alone (a share of a negative score lies above it)
    assert look_alike_floor(-0.1) == pytest.approx(-0.1 - LOCALISE_MARGIN)


def test_a_place_whose_origin_lies_in_a_doorway_counts_in_the_room_it_opens_into() -> None:
    # bench_navigation.Rooms: two rooms (1 west, 2 east) cut by a wall at x = 2 m with a
    # doorway (label 0) at y = 1 m; 0.1 m cells, row 0 the bottom row
    bench = _bench()
    labels = np.zeros((20, 40), dtype=int)
    labels[:, :20], labels[:, 21:] = 1, 2
    labels[:, 20] = 0  # the wall, and the doorway in it
    labels[8:12, 19:21] = 0  # the doorway's cells, none a room's
    clear = np.full(labels.shape, 1.0)
    rooms = bench.Rooms(labels, clear, (0.0, 0.0), 0.1, 2)
    assert rooms.room(0.5, 0.5) == 1 and rooms.room(3.5, 1.0) == 2
    assert rooms.room(2.0, 1.0) == 0  # in the doorway
    # the origin in the doorway, the place's cells east of it: the room holding most cells
    # within the radius (here the east room: the doorway's cells reach one column into the west)
    assert rooms.room_near(2.0, 1.0) == 2
    assert rooms.room_near(0.5, 0.5) == 1  # in a room: that room
    assert rooms.room_near(-5.0, -5.0) == 0  # far outside: none
    assert len(rooms.starts(1)) == 20 * 20 - 4 and len(rooms.starts(0)) == 0  # 0: no room
    near_walls = bench.Rooms(labels, np.full(labels.shape, 0.4), (0.0, 0.0), 0.1, 2)
    assert len(near_walls.starts(1)) == 0  # a start keeps 0.5 m off the walls
