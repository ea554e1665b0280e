"""The simulated Pioneer 1: sonar ranges against hand-computed values, incidence, collisions,
turning, the simulated clock, seeded noise and odometry drift."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aike_agent.robot.base import (
    PIONEER1_RADIUS_M,
    PIONEER1_SONARS,
    SONAR_CONE_RAD,
    normalize_angle,
    scan_full_turn,
)
from aike_agent.robot.sim import (
    INCIDENCE_LIMIT_RAD,
    MAX_SPEED_MPS,
    MAX_TURN_RADPS,
    MOTION_SETTLE_S,
    SONAR_CYCLE_S,
    SimRobot,
)
from shared.world import World, WorldError

RES_M = 0.05
WALL_CELLS = 2


def box_world(width_m: float, height_m: float) -> World:
    """A closed room whose free interior is exactly [0, width] x [0, height], walls 0.1 m thick."""
    cols = round(width_m / RES_M) + 2 * WALL_CELLS
    rows = round(height_m / RES_M) + 2 * WALL_CELLS
    occ = np.ones((rows, cols), dtype=bool)
    occ[WALL_CELLS:-WALL_CELLS, WALL_CELLS:-WALL_CELLS] = False
    origin = (-WALL_CELLS * RES_M, -WALL_CELLS * RES_M)
    return World(occ, RES_M, origin, name="box")


def one_wall_world() -> World:
    """A 14 x 8 m open floor with one wall whose face is the line y = 8; every other edge lies
    more than the sonar range (5 m) away from (7, 7)."""
    cols = round(14.0 / RES_M)
    rows = round(8.0 / RES_M) + WALL_CELLS
    occ = np.zeros((rows, cols), dtype=bool)
    occ[-WALL_CELLS:, :] = True
    return World(occ, RES_M, (0.0, 0.0), name="one-wall")


def sensor_xy(x: float, y: float, theta: float, index: int) -> tuple[float, float]:
    """Where sonar ``index`` sits in the world for a robot at (x, y, theta)."""
    sp = PIONEER1_SONARS[index]
    c, s = math.cos(theta), math.sin(theta)
    return x + c * sp.x_m - s * sp.y_m, y + s * sp.x_m + c * sp.y_m


# ------------------------------------------------------------------------------------------
# sonar geometry, noise none


def test_sonar_poses_are_the_pioneer1_ring() -> None:
    assert len(PIONEER1_SONARS) == 7
    assert [round(math.degrees(s.heading_rad)) for s in PIONEER1_SONARS] == [
        90,
        30,
        15,
        0,
        -15,
        -30,
        -90,
    ]
    forward = PIONEER1_SONARS[3]
    assert (forward.x_m, forward.y_m) == pytest.approx((0.13, 0.0))
    assert math.degrees(SONAR_CONE_RAD) == pytest.approx(30.0)


def test_sonar_ranges_in_a_5_by_4_box_match_hand_computed_values() -> None:
    # robot at (2.0, 1.5) facing north in a room whose walls' faces are x=0, x=5, y=0, y=4
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.5), noise="none")
    ranges = robot.sonar_ranges()
    # forward sonar 3: mounted 0.13 m ahead, so at y = 1.63; the north wall is 4 - 1.63 ahead
    assert ranges[3] == pytest.approx(4.0 - 1.63, abs=1e-6)
    # left sonar 0: mounted 0.10 ahead and 0.10 left, so at (1.90, 1.60), looking west
    assert ranges[0] == pytest.approx(1.90, abs=1e-6)
    # right sonar 6: at (2.10, 1.60), looking east to x = 5
    assert ranges[6] == pytest.approx(5.0 - 2.10, abs=1e-6)
    # +30 degree sonar 1: mounted 0.12 ahead and 0.08 left, so at (1.92, 1.62); its axis points
    # 30 degrees west of north. The cone's edge ray, 15 degrees off north, meets the north wall
    # nearest its normal and echoes first: range (4 - 1.62) / cos(15 degrees)
    assert ranges[1] == pytest.approx((4.0 - 1.62) / math.cos(math.radians(15.0)), abs=1e-6)
    # and the -30 degree sonar 5 mirrors it at (2.08, 1.62)
    assert ranges[5] == pytest.approx((4.0 - 1.62) / math.cos(math.radians(15.0)), abs=1e-6)


def test_sonar_ranges_follow_the_heading() -> None:
    # the same box, robot facing east at (2.0, 1.5): the forward sonar sits at (2.13, 1.5)
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.5), noise="none", heading=0.0)
    ranges = robot.sonar_ranges()
    assert ranges[3] == pytest.approx(5.0 - 2.13, abs=1e-6)
    # the left sonar (at (2.10, 1.60)) now looks north, the right one (at (2.10, 1.40)) south
    assert ranges[0] == pytest.approx(4.0 - 1.60, abs=1e-6)
    assert ranges[6] == pytest.approx(1.40, abs=1e-6)


def test_sonar_beyond_range_hears_nothing() -> None:
    # facing south on the one-wall floor: the nearest edge is 7 m away, beyond the 5 m range
    robot = SimRobot(one_wall_world(), start=(7.0, 7.0), noise="none", heading=-math.pi / 2)
    assert robot.sonar_ranges()[3] is None


@pytest.mark.parametrize("off_normal_deg", [0.0, 20.0, 30.0, 37.5])
def test_oblique_beam_echoes_from_the_cone_ray_nearest_the_normal(off_normal_deg: float) -> None:
    # the forward sonar's axis is off_normal_deg from the north wall's normal. Head-on, the
    # axis ray is nearest; otherwise the cone's edge ray, 15 degrees off the axis, is nearest
    # the normal (off - 15 degrees) and echoes first
    theta = math.pi / 2 - math.radians(off_normal_deg)
    robot = SimRobot(one_wall_world(), start=(7.0, 7.0), noise="none", heading=theta)
    _, sy = sensor_xy(7.0, 7.0, theta, 3)
    nearest = math.radians(max(0.0, off_normal_deg - 15.0))
    assert robot.sonar_ranges()[3] == pytest.approx((8.0 - sy) / math.cos(nearest), abs=1e-6)


@pytest.mark.parametrize("off_normal_deg", [42.0, 50.0, 65.0])
def test_beam_more_than_40_degrees_off_the_normal_gets_no_echo(off_normal_deg: float) -> None:
    # even the cone's edge ray meets the wall beyond the incidence limit: silence
    assert math.radians(off_normal_deg) - SONAR_CONE_RAD / 2 > INCIDENCE_LIMIT_RAD
    theta = math.pi / 2 - math.radians(off_normal_deg)
    robot = SimRobot(one_wall_world(), start=(7.0, 7.0), noise="none", heading=theta)
    assert robot.sonar_ranges()[3] is None


# ------------------------------------------------------------------------------------------
# start, collisions, motion


def test_start_inside_a_wall_or_off_the_map_is_refused() -> None:
    world = box_world(5.0, 4.0)
    with pytest.raises(WorldError):
        SimRobot(world, start=(-0.05, 2.0), noise="none")
    with pytest.raises(WorldError):
        SimRobot(world, start=(50.0, 2.0), noise="none")
    with pytest.raises(WorldError):  # free, but the body would overlap the wall
        SimRobot(world, start=(0.1, 2.0), noise="none")


def wall_distance_m(world: World, x: float, y: float) -> float:
    """Exact distance from (x, y) to the nearest occupied pixel of ``world``."""
    res = world.resolution_m
    rr, cc = np.nonzero(world.occupied)
    x0 = world.origin[0] + cc * res
    y0 = world.origin[1] + rr * res
    dx = np.maximum(np.maximum(x0 - x, x - (x0 + res)), 0.0)
    dy = np.maximum(np.maximum(y0 - y, y - (y0 + res)), 0.0)
    return float(np.hypot(dx, dy).min())


def test_move_into_a_wall_stops_short_and_stalls() -> None:
    world = box_world(5.0, 4.0)
    robot = SimRobot(world, start=(2.0, 3.0), noise="none")
    result = robot.move(2.0)
    assert result.stalled
    p = robot.true_pose
    # it stopped next to the north wall (face y = 4), within a 5 cm cell of touching it
    assert 4.0 - PIONEER1_RADIUS_M - RES_M <= p.y <= 4.0 - PIONEER1_RADIUS_M + RES_M / 2
    assert p.x == pytest.approx(2.0)
    # with exact odometry the reported distance is what the body really drove
    assert result.distance_m == pytest.approx(p.y - 3.0)
    assert robot.odometry().y == pytest.approx(p.y - 3.0)


def test_a_stalled_body_does_not_overlap_the_wall() -> None:
    world = box_world(5.0, 4.0)
    robot = SimRobot(world, start=(2.0, 3.0), noise="none")
    assert robot.move(2.0).stalled
    p = robot.true_pose
    assert wall_distance_m(world, p.x, p.y) >= PIONEER1_RADIUS_M - 1e-9
    assert world.clearance_ok(p.x, p.y, PIONEER1_RADIUS_M)


def test_free_move_does_not_stall_and_goes_the_whole_way() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.0), noise="none")
    result = robot.move(1.5)
    assert not result.stalled
    assert result.distance_m == pytest.approx(1.5)
    assert (robot.true_pose.x, robot.true_pose.y) == pytest.approx((2.0, 2.5))
    assert robot.clock_s == pytest.approx(1.5 / MAX_SPEED_MPS + MOTION_SETTLE_S)


def test_backwards_move_into_a_wall_stalls() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 0.6), noise="none")
    result = robot.move(-1.0)
    assert result.stalled
    assert PIONEER1_RADIUS_M - RES_M / 2 <= robot.true_pose.y < 0.6
    assert result.distance_m < 0


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    commands=st.lists(
        st.tuples(st.floats(-math.pi, math.pi), st.floats(-3.0, 3.0)), min_size=1, max_size=12
    ),
)
def test_body_stays_in_the_room_whatever_it_is_told(
    seed: int, commands: list[tuple[float, float]]
) -> None:
    world = box_world(3.0, 2.5)
    robot = SimRobot(world, start=(1.5, 1.2), noise="realistic", seed=seed)
    for turn, dist in commands:
        robot.rotate(turn)
        result = robot.move(dist)
        p = robot.true_pose
        # never through a wall; the body keeps its radius from the walls to within the
        # world's half-pixel (test_a_stalled_body_does_not_overlap_the_wall asks for exact)
        assert 0.0 < p.x < 3.0 and 0.0 < p.y < 2.5, p
        assert wall_distance_m(world, p.x, p.y) >= PIONEER1_RADIUS_M - RES_M / 2 - 1e-9, p
        assert abs(result.distance_m) <= abs(dist) + 1e-9


def test_rotate_turns_in_place_and_takes_pioneer_time() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.5), noise="none")
    measured = robot.rotate(math.pi / 2)
    assert measured == pytest.approx(math.pi / 2)
    p = robot.true_pose
    assert (p.x, p.y) == (2.0, 1.5)
    assert abs(normalize_angle(p.theta - math.pi)) < 1e-9
    assert abs(normalize_angle(robot.odometry().theta - math.pi)) < 1e-9
    assert robot.clock_s == pytest.approx((math.pi / 2) / MAX_TURN_RADPS + MOTION_SETTLE_S)
    # facing west, the forward sonar (now at x = 1.87) sees the west wall
    assert robot.sonar_ranges()[3] == pytest.approx(2.0 - 0.13, abs=1e-6)


def test_sense_gives_one_reading_per_sonar_and_a_sonar_cycle() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.5), noise="none")
    readings = robot.sense()
    assert [r.index for r in readings] == list(range(7))
    assert robot.clock_s == pytest.approx(SONAR_CYCLE_S)
    assert all(r.time_s == pytest.approx(SONAR_CYCLE_S) for r in readings)


def test_step_integrates_velocity_and_reports_a_block() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 3.0), noise="none")
    assert robot.step(0.4, 0.0, 1.0) is False
    assert robot.true_pose.y == pytest.approx(3.4)
    assert robot.odometry().y == pytest.approx(0.4)
    assert robot.step(0.4, 0.0, 1.0) is True  # 3.8 would put the body into the north wall
    assert robot.true_pose.y == pytest.approx(3.4)
    assert robot.clock_s == pytest.approx(2.0)


def test_full_turn_scan_comes_back_to_its_heading_and_sees_all_around() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.5), noise="none")
    rays = scan_full_turn(robot, steps=24, readings=1)
    assert len(rays) == 24 * len(PIONEER1_SONARS)
    assert abs(normalize_angle(robot.true_pose.theta - math.pi / 2)) < 1e-9
    # forward-sonar bearings cover the circle in 15 degree steps
    fwd = sorted(round(math.degrees(r.bearing)) % 360 for r in rays[3 :: len(PIONEER1_SONARS)])
    assert fwd == list(range(0, 360, 15))
    # with exact sensing every reading lies inside the room's diagonal
    assert all(r.range_m is None or 0.1 <= r.range_m <= math.hypot(5.0, 4.0) for r in rays)


# ------------------------------------------------------------------------------------------
# realistic noise: seeded, and drift that is there but small


def _drive_a_square(robot: SimRobot) -> list[float | None]:
    out: list[float | None] = []
    for _ in range(4):
        robot.move(1.0)
        out += robot.sonar_ranges()
        robot.rotate(math.pi / 2)
    return out


def test_realistic_noise_is_reproducible_with_a_seed() -> None:
    world = box_world(5.0, 4.0)
    a = SimRobot(world, start=(1.5, 1.5), noise="realistic", seed=7)
    b = SimRobot(world, start=(1.5, 1.5), noise="realistic", seed=7)
    c = SimRobot(world, start=(1.5, 1.5), noise="realistic", seed=8)
    ra, rb, rc = _drive_a_square(a), _drive_a_square(b), _drive_a_square(c)
    assert ra == rb
    assert a.true_pose == b.true_pose and a.odometry() == b.odometry()
    assert ra != rc


def test_realistic_range_noise_is_about_one_percent() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(2.0, 1.5), noise="realistic", seed=3)
    exact = 4.0 - 1.63
    readings = [robot.sonar_ranges()[3] for _ in range(400)]
    heard = np.array([r for r in readings if r is not None])
    # the expected values are the realistic model's (``NoiseModel.named``): dropout_p 3 %
    # (about 12 of 400 lost); sigma = range_frac x r + range_abs_m = 0.01 x 2.37 + 0.01
    # = 0.034 m, unbiased. The bounds: the mean within 0.01 m (6 standard errors of a mean of
    # ~390, 0.0017 m), the spread within a factor 3 of sigma either way
    assert len(heard) > 300  # dropouts are occasional, not the rule
    assert abs(heard.mean() - exact) < 0.01
    assert 0.005 < heard.std() < 0.1


def test_odometry_drift_with_realistic_noise_is_nonzero_but_small() -> None:
    robot = SimRobot(one_wall_world(), start=(2.0, 3.0), noise="realistic", seed=1, heading=0.0)
    for _ in range(8):  # 4 m east in 0.5 m steps
        assert not robot.move(0.5).stalled
    true_dist = math.hypot(robot.true_pose.x - 2.0, robot.true_pose.y - 3.0)
    odo_dist = math.hypot(robot.odometry().x, robot.odometry().y)
    assert odo_dist == pytest.approx(4.0)
    err = abs(true_dist - odo_dist) / odo_dist
    # the model's distance error is dist_scale 2 % (systematic, its sign drawn per robot)
    # plus dist_jitter 0.5 % a move (random; over 8 moves about 0.2 %): err is near 0.02,
    # and the bounds say only "not exact, not more than 2.5 times the model's scale"
    assert 1e-4 < err < 0.05
    # a full turn in place drifts the heading by about a degree, not tens of degrees
    before = robot.true_pose.theta
    for _ in range(24):
        robot.rotate(2 * math.pi / 24)
    turn_err = abs(normalize_angle(robot.true_pose.theta - before))
    # turn_scale 1/360 of the turn (1 degree a full turn) plus turn_jitter 0.3/360 a turn
    # (over 24 turns of 15 degrees, about 0.06 degrees): about 1 degree, bounded at 3
    assert math.radians(0.05) < turn_err < math.radians(3.0)
    assert abs(normalize_angle(robot.odometry().theta - 0.0)) < 1e-9


def test_noise_none_is_exact() -> None:
    robot = SimRobot(box_world(5.0, 4.0), start=(1.5, 1.5), noise="none")
    _drive_a_square(robot)
    p, o = robot.true_pose, robot.odometry()
    assert (p.x - 1.5, p.y - 1.5) == pytest.approx((o.x, o.y), abs=1e-9)
    assert abs(normalize_angle(p.theta - o.theta)) < 1e-9


def test_unknown_noise_model_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown noise model"):
        SimRobot(box_world(5.0, 4.0), start=(1.5, 1.5), noise="loud")


def test_a_robot_standing_still_hears_another_robot_move_away() -> None:
    # the sonar's wall geometry is cached while a robot stands still; the other robots move
    # on their own and are looked at every time (a stale echo kept a robot waiting before a
    # doorway the other had left). The office corridor: one robot faces south, 0.6 m north of
    # a 0.9 m doorway, the other stands in it (0.22 m radius, its near side 0.25 m from the
    # front sonar, which sits 0.13 m ahead of the centre); then it drives 1.5 m on into the
    # room, and the front sonar hears the room's far side beyond it.
    from aike_agent.robot.shared_world import SharedWorld
    from shared.rosmap import load_world

    shared = SharedWorld(load_world("office"))
    robot = shared.add("looker", (3.5, 0.5), noise="none", heading=-math.pi / 2)
    other = shared.add("in-doorway", (3.5, -0.1), noise="none", heading=-math.pi / 2)
    front = next(s.index for s in robot.sonars if s.heading_rad == 0.0)
    assert robot.sense()[front].range_m == pytest.approx(0.6 - 0.13 - 0.22, abs=0.01)
    assert not other.move(1.5).stalled
    # now the nearest echo ahead is the other robot at 1.5 m farther on
    assert robot.sense()[front].range_m == pytest.approx(0.25 + 1.5, abs=0.01)
