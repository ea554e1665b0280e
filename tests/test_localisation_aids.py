"""Wall odometry and feeling for a doorway, on the simulated Pioneer in the built-in office."""

from __future__ import annotations

import math

import pytest

from aike_agent.doorway import feel_along_wall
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
    for seed in range(6):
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
        assert slip.dx == pytest.approx((p1.x - p0.x) - true_dx, abs=0.03)
        headings.append(math.degrees(slip.dtheta))
    # one move's estimate is noisy (the sonar's range noise); on average it is the error
    assert sum(headings) / len(headings) == pytest.approx(3.0, abs=1.0)


def test_a_jump_between_scans_is_not_taken_for_a_slip() -> None:
    before = [1.0, 2.0, -1.0, -2.0]
    after = [1.5, 2.0, -0.5, -2.0]  # east and west walls 0.5 m off: another wall, not a slip
    slip = slip_between(before, after, (0.5, 0.0))
    assert slip is not None and slip.dx == 0.0
    assert slip_between([None] * 4, after, (0.5, 0.0)) is None


@pytest.mark.parametrize("door_x", NORTH_DOORS)
@pytest.mark.parametrize("late", [-0.3, 0.0, 0.25])
def test_feeling_along_the_wall_finds_the_doorway(door_x: float, late: float) -> None:
    # start a metre before the doorway (give or take ``late``), facing east along the
    # corridor's north wall 0.75 m off it
    x0 = door_x - 1.0 + late
    robot = SimRobot(OFFICE, (x0, 0.95), seed=int(door_x), heading=0.0)
    found, whole = feel_along_wall(robot, 2.0, 1.0, left=True)
    assert found is not None and whole
    # measured by odometry from the start: the distance scale error is part of it
    assert found == pytest.approx(door_x - x0, abs=0.06)
    assert robot.true_pose.x < door_x + 0.9  # it stopped once the doorway was behind it


def test_no_opening_in_a_plain_wall() -> None:
    # the corridor's north wall between the first two doors has none
    robot = SimRobot(OFFICE, (3.3, 0.95), seed=0, heading=0.0)
    assert feel_along_wall(robot, 0.9, 0.5, left=True) == (None, True)


def test_the_explorer_keeps_the_heading_belief_near_the_truth() -> None:
    from aike_agent.explorer import Explorer
    from aike_agent.strategies import make_strategy

    robot = CorrectedRobot(SimRobot(OFFICE, seed=3))
    Explorer(robot, make_strategy("aike"), max_steps=60, seed=0).run()
    err = math.degrees(
        math.remainder(robot.odometry().theta - robot.inner.true_pose.theta, 2 * math.pi)
    )
    assert abs(err) < 1.5
