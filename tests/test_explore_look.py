"""Before a place is done the explorer looks at each doubtful gateway (issue 9): one with
nothing seen behind it is either a doorway the sonar passed at an angle or a stretch of wall
whose echoes it missed (the local grid maps a wall only from scans near it; in the real-plan
benchmark most false gateways in rooms were such gaps). One more scan from in front of it
tells them apart, on the simulator's truth.

The place map is the true room's, with the same 0.9 m stretch of its east wall left unmapped
and only a sonar's fringe (0.3 m) seen beyond it: in one world a door is there, in the other
a wall.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aike_agent.explorer import Explorer
from aike_agent.mapping.cleanup import clean_map, crop_known
from aike_agent.mapping.gateways import UNSEEN_CONFIDENCE, place_gateways
from aike_agent.robot.sim import SimRobot
from aike_agent.strategies import make_strategy
from shared.grid import FREE, OCCUPIED
from shared.world import World

RES = 0.05
START = (3.0, 3.0)  # the middle of the west room (world metres)
#: The west room's inside (world metres), its walls 0.1 m thick around it; the east room
#: beyond its east wall.
ROOM = (1.0, 1.0, 5.0, 5.0)
EAST = (5.1, 1.0, 8.0, 5.0)
GAP_Y = (2.6, 3.5)  # the stretch of the east wall (x 5.0-5.1) left out of the map


def _world(door: bool) -> World:
    occ = np.ones((int(6.0 / RES), int(9.0 / RES)), dtype=bool)
    for x0, y0, x1, y1 in (ROOM, EAST):
        occ[int(y0 / RES) : int(y1 / RES), int(x0 / RES) : int(x1 / RES)] = False
    if door:
        occ[int(GAP_Y[0] / RES) : int(GAP_Y[1] / RES), int(5.0 / RES) : int(5.1 / RES)] = False
    return World(occ, RES, (0.0, 0.0), "two rooms")


def _explorer(door: bool, seed: int) -> Explorer:
    """An explorer whose place map is the west room as the true map shows it, but for the
    gap in its east wall with 0.3 m of fringe behind (odometry frame: the start at 0, 0)."""
    robot = SimRobot(_world(door), START, noise="realistic", seed=seed)
    ex = Explorer(robot, make_strategy("aike"), max_steps=None, seed=seed)
    g = ex.grid
    rows, cols = np.indices(g.data.shape)
    x = g.origin[0] + (cols + 0.5) * g.resolution_m + START[0]
    y = g.origin[1] + (rows + 0.5) * g.resolution_m + START[1]
    x0, y0, x1, y1 = ROOM
    inside = (x > x0) & (x < x1) & (y > y0) & (y < y1)
    ring = (x > x0 - 0.1) & (x < x1 + 0.1) & (y > y0 - 0.1) & (y < y1 + 0.1) & ~inside
    g.data[ring] = OCCUPIED
    g.data[inside] = FREE
    gap = (x > x1 - 0.05) & (x < x1 + 0.1 + 0.3) & (y > GAP_Y[0]) & (y < GAP_Y[1])
    g.data[gap] = FREE
    return ex


def _gateways_at_gap(ex: Explorer) -> list:
    cleaned = crop_known(clean_map(ex.grid))
    found = place_gateways(cleaned, ex._final_gateways(cleaned), (0.0, 0.0))  # noqa: SLF001
    gx, gy = ROOM[2] + 0.05 - START[0], sum(GAP_Y) / 2 - START[1]
    return [g for g in found if math.hypot(g.x - gx, g.y - gy) < 0.5]


@pytest.mark.parametrize("seed", range(4))
def test_a_gap_where_the_wall_is_closes_after_a_look(seed: int) -> None:
    ex = _explorer(door=False, seed=seed)
    before = _gateways_at_gap(ex)
    assert before and all(g.confidence <= UNSEEN_CONFIDENCE for g in before), before  # doubtful
    trace: list = []
    steps, final = ex._look_at_doubtful((0.0, 0.0), 0, [], trace)  # noqa: SLF001 - its own step
    assert steps >= 1 and [r.action for r in trace] == ["look"] * steps
    assert _gateways_at_gap(ex) == []  # the wall was mapped: no gateway is left there
    # none doubtful left: the looks hand back the map and gateways the place ends with,
    # the same as found again on the map they leave
    assert final is not None
    cleaned, gateways = final
    again = crop_known(clean_map(ex.grid))
    assert np.array_equal(cleaned.data, again.data) and cleaned.origin == again.origin
    assert gateways == place_gateways(again, ex._final_gateways(again), (0.0, 0.0))  # noqa: SLF001


@pytest.mark.parametrize("seed", range(4))
def test_a_real_door_is_seen_through_after_a_look(seed: int) -> None:
    ex = _explorer(door=True, seed=seed)
    before = _gateways_at_gap(ex)
    assert before and all(g.confidence <= UNSEEN_CONFIDENCE for g in before), before
    ex._look_at_doubtful((0.0, 0.0), 0, [], [])  # noqa: SLF001
    after = _gateways_at_gap(ex)
    assert len(after) == 1, after
    assert after[0].confidence > UNSEEN_CONFIDENCE  # the room beyond was seen through it
