"""Wall odometry and feeling for a doorway, on the simulated Pioneer in the built-in office."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from aike_agent.doorway import STEP_M, feel_along_wall, feel_openings
from aike_agent.mapping.wall_odometry import slip_between, wall_coordinates
from aike_agent.robot.base import Pose, scan_full_turn
from aike_agent.robot.corrected import CorrectedRobot
from aike_agent.robot.sim import SimRobot
from shared.rosmap import load_world

OFFICE = load_world("office")
# the office corridor runs east-west between y = -0.1 and y = 1.7 (wall centres); the doors
# in its north wall are at x = 2.6 (0.9 m wide), 5.0 (0.8 m) and 10.4 (1.0 m)
NORTH_DOORS = (2.6, 5.0, 10.4)


def test_the_walls_show_a_heading_error_and_the_slip_it_caused() -> None:
    headings = []
    for seed in range(24):  # no seed was chosen: the first 24, each a few scans
        # a room (no doorway to confuse the walls); the robot believes it faces north, but
        # it faces 3 degrees east of north
        robot = SimRobot(OFFICE, (4.0, -2.0), seed=seed)
        robot.true_pose = Pose(4.0, -2.0, math.pi / 2 - math.radians(3.0))
        before = wall_coordinates(scan_full_turn(robot))
        assert sum(w is not None for w in before) >= 3
        # drive "north" by a metre: the belief goes off to the side, the walls stay put
        p0 = robot.odometry()
        robot.rotate(math.pi / 2 - robot.odometry().theta)
        robot.move(1.0)
        p1 = robot.odometry()
        after = wall_coordinates(scan_full_turn(robot))
        slip = slip_between(before, after, (p1.x - p0.x, p1.y - p0.y))
        assert slip is not None and slip.dtheta is not None
        # the believed drift to the west against the truth (the start is the odometry origin)
        true_dx = robot.true_pose.x - 4.0
        # 0.03 m: one sonar reading's noise at these ranges (the realistic model's sigma,
        # 1 % + 0.01 m, is 0.03 m at 2 m); a wall's coordinate comes from many readings
        assert slip.dx == pytest.approx((p1.x - p0.x) - true_dx, abs=0.03)
        headings.append(math.degrees(slip.dtheta))
    # one move's estimate is noisy (the sonar's range noise); on average it is the 3 degree
    # error: the mean lies within three standard errors of it (the spread measured here)
    mean = sum(headings) / len(headings)
    sd = math.sqrt(sum((h - mean) ** 2 for h in headings) / (len(headings) - 1))
    assert abs(mean - 3.0) < 3 * sd / math.sqrt(len(headings)), (mean, sd)
    assert sd < 3.0  # one estimate is off by degrees, not tens of degrees


def test_a_jump_between_scans_is_not_taken_for_a_slip() -> None:
    before = [1.0, 2.0, -1.0, -2.0]
    after = [1.5, 2.0, -0.5, -2.0]  # east and west walls 0.5 m off: another wall, not a slip
    slip = slip_between(before, after, (0.5, 0.0))
    assert slip is not None and slip.dx == 0.0
    assert slip_between([None] * 4, after, (0.5, 0.0)) is None


@pytest.mark.parametrize("door_x", NORTH_DOORS)
@pytest.mark.parametrize("late", [-0.3, 0.0, 0.3])
def test_feeling_along_the_wall_finds_the_doorway(door_x: float, late: float) -> None:
    # start a metre before the doorway (give or take ``late``), facing east along the
    # corridor's north wall 0.75 m off it
    x0 = door_x - 1.0 + late
    robot = SimRobot(OFFICE, (x0, 0.95), seed=int(door_x), heading=0.0)
    found, whole = feel_along_wall(robot, 2.0, 1.0, left=True)
    assert found is not None and whole
    # measured by odometry from the start: within one step of the run (the opening shows
    # between two readings STEP_M apart) plus the realistic model's 2 % distance-scale error
    # over the run (up to 1.3 m: a metre before the doorway, 0.3 m late)
    assert found == pytest.approx(door_x - x0, abs=STEP_M + 0.02 * 1.3)
    assert robot.true_pose.x < door_x + 0.9  # it stopped once the doorway was behind it


def test_no_opening_in_a_plain_wall() -> None:
    # the corridor's north wall between the first two doors has none
    robot = SimRobot(OFFICE, (3.3, 0.95), seed=0, heading=0.0)
    assert feel_along_wall(robot, 0.9, 0.5, left=True) == (None, True)


def test_missed_echoes_along_a_plain_wall_are_no_opening() -> None:
    # the realistic sonar misses a square-on wall's echo now and then, sometimes two or three
    # readings in a row: along the corridor's north wall from x = 0.4 to 2.0 (no doorway:
    # the first is at 2.6) those runs are not an opening, for any of 120 noise seeds (when
    # two far readings made one, 6 of the first 60 seeds felt one, 0.12 m wide)
    felt = [feel_openings(SimRobot(OFFICE, (0.4, 1.1), seed=s, heading=0.0), 1.6, 5.0, left=True)
            for s in range(120)]
    assert all(f.whole for f in felt)
    assert [f.openings for f in felt if f.openings] == []
    # and the narrowest doorway it must still find, 0.6 m, felt from 0.65 m off its wall line
    # (a doorway cut into the same wall of a copy of the office)
    world = copy.deepcopy(OFFICE)
    for x in np.arange(1.0, 1.6, world.resolution_m / 2):
        for y in np.arange(1.6, 1.85, world.resolution_m / 2):
            r, c = world.cell_of(float(x), float(y))
            world.occupied[r, c] = False
    for s in range(20):
        found, whole = feel_along_wall(SimRobot(world, (0.4, 1.05), seed=s, heading=0.0),
                                       1.6, 0.9, left=True)
        assert whole and found == pytest.approx(0.9, abs=0.1), s


def _heading_error_after_exploring(seed: int, walls: bool) -> float:
    from aike_agent.explorer import Explorer
    from aike_agent.strategies import make_strategy

    inner = SimRobot(OFFICE, seed=seed)
    robot = CorrectedRobot(inner) if walls else inner
    Explorer(robot, make_strategy("aike"), max_steps=60, seed=0).run()
    return abs(math.degrees(
        math.remainder(robot.odometry().theta - inner.true_pose.theta, 2 * math.pi)))


def test_the_explorer_keeps_the_heading_belief_nearer_the_truth_than_dead_reckoning() -> None:
    # the first six seeds (none chosen), each explored with the walls' corrections and by
    # dead reckoning alone: the corrections keep the heading nearer the truth on average.
    # No bound of its own: the old one, 1.5 degrees on seed 3 alone, is broken by seeds 8
    # and 9 (``_heading_error_after_exploring`` gives 1.75 and 1.97 degrees with the walls,
    # 2.43 and 3.98 by dead reckoning, at 9043831).
    walls = [_heading_error_after_exploring(seed, True) for seed in range(6)]
    dead = [_heading_error_after_exploring(seed, False) for seed in range(6)]
    assert sum(walls) / len(walls) < sum(dead) / len(dead), (walls, dead)
