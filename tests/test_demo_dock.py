"""Where ``pike demo`` stands the other robots (issue 10): not where they wall the first in.

The first robot's sonar maps a robot beside it as a wall wider than the robot (a sonar draws
its nearest echo on its cone's axis), so two robots stood on the open sides of a dock in a
room's corner close the first one in with the walls, and its exploration ends after a step
or two. The dock below is one of a development plan (office_c, read by
``benchmarks/bench_realmaps.py`` from ``../shared/maps/ipa`` or ``$AIKE_IPA_DIR``) where that
happened with the earlier rule (the nearest spots, whichever side): there the first robot's
exploration ended ``done`` after 2 steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import pike_server.demo as demo
from aike_agent.explorer import Explorer
from aike_agent.place_map import FLEET_STRATEGY
from aike_agent.robot.shared_world import SharedWorld
from aike_agent.strategies import make_strategy
from pike_server.demo import STAND_APART_M, demo_starts
from shared.grid import OCCUPIED, OccupancyGrid
from shared.rosmap import load_world
from tests.bench_module import load_benchmark

#: The dock: 0.5 m from two walls of a corner of office_c.
CORNER_DOCK = (42.72, 28.22)
#: Steps the first robot gets; one that ends "done" within EARLY steps was walled in.
BUDGET = 12
EARLY = 6


@pytest.fixture(scope="module")
def office_c() -> Any:
    return load_benchmark("bench_realmaps").load_plan("office_c").world


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_robots_set_down_in_a_corner_leave_the_first_a_way_out(office_c: Any, seed: int) -> None:
    starts = demo_starts(office_c, 3, CORNER_DOCK)
    assert starts[0] == CORNER_DOCK and len(starts) == 3
    shared = SharedWorld(office_c)
    robots = [shared.add(f"r{k}", s, seed=seed + k) for k, s in enumerate(starts)]
    result = Explorer(robots[0], make_strategy(FLEET_STRATEGY), max_steps=BUDGET, seed=seed).run()
    assert not (result.stop_reason == "done" and result.steps <= EARLY), (
        f"the first robot stopped after {result.steps} steps with the others at {starts[1:]}")


def _walls_at(grid: OccupancyGrid, spots: list[tuple[float, float]], radius_m: float) -> int:
    """Occupied cells of ``grid`` whose centre lies within ``radius_m`` of one of ``spots``."""
    rows, cols = np.indices(grid.data.shape)
    cx = grid.origin[0] + (cols + 0.5) * grid.resolution_m
    cy = grid.origin[1] + (rows + 0.5) * grid.resolution_m
    return sum(int((grid.data[np.hypot(cx - x, cy - y) < radius_m] == OCCUPIED).sum())
               for x, y in spots)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_robot_told_where_the_others_stand_maps_no_wall_there(
    office_c: Any, seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the others where the earlier rule stood them (the nearest spots, no floor kept): mapped
    # as walls they close the first robot in with the corner's walls, or nearly; told where
    # they stand (as PIKE tells an agent), its explorer leaves their echoes out of the map,
    # and it explores on. Within a robot's radius (0.25 m) of where another stands no wall
    # can be: the others stand at least 0.3 m clear of the plan's walls
    monkeypatch.setattr(demo, "KEEP_SHARE", 0.0)
    starts = demo_starts(office_c, 3, CORNER_DOCK)
    (x0, y0), mates = starts[0], starts[1:]
    others = [(x - x0, y - y0) for x, y in mates]  # the first robot's odometry frame
    results = {}
    for told in (False, True):
        shared = SharedWorld(office_c)
        robots = [shared.add(f"r{k}", s, seed=seed + k) for k, s in enumerate(starts)]
        results[told] = Explorer(robots[0], make_strategy(FLEET_STRATEGY), max_steps=BUDGET,
                                 seed=seed, others=(lambda: others) if told else None).run()
    assert _walls_at(results[False].grid, others, 0.25) > 0  # they do echo, as walls
    assert _walls_at(results[True].grid, others, 0.25) == 0
    told = results[True]
    assert not (told.stop_reason == "done" and told.steps <= EARLY), (
        f"the first robot stopped after {told.steps} steps with the others at {mates}")


@pytest.mark.parametrize("world", ["office", "complex", "l-place"])
def test_the_others_stand_near_the_dock_and_apart(world: str) -> None:
    """The rule changes where they stand only where they would wall the first one in: in the
    built-in worlds they still stand within 2 m of the dock (where they recognise its map)
    and apart from each other."""
    w = load_world(world)
    starts = demo_starts(w, 3)
    assert len(starts) == 3
    for k, (x, y) in enumerate(starts):
        assert w.clearance_ok(x, y, 0.3)
        for sx, sy in starts[:k]:
            assert ((x - sx) ** 2 + (y - sy) ** 2) ** 0.5 >= STAND_APART_M - 0.01
        assert ((x - starts[0][0]) ** 2 + (y - starts[0][1]) ** 2) ** 0.5 <= 2.0
