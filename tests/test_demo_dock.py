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

import pytest

from aike_agent.explorer import Explorer
from aike_agent.place_map import FLEET_STRATEGY
from aike_agent.robot.shared_world import SharedWorld
from aike_agent.strategies import make_strategy
from pike_server.demo import STAND_APART_M, demo_starts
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
