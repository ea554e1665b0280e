"""The localiser (aike_agent/localise.py) on scans recorded from the simulator (seeded).

Each scan is a full-turn scan of a simulated Pioneer 1 with realistic noise; the truth is the
simulator's own pose. No wall time anywhere: every run is a fixed number of scans and moves.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from aike_agent.localise import LocaliseError, Localiser, SonarMap, map_of_world
from aike_agent.robot.base import Pose, scan_full_turn
from aike_agent.robot.sim import SimRobot
from shared.rosmap import load_world
from shared.world import World
from tests.bench_module import load_benchmark

RES = 0.05


def rect_room(alcove: bool) -> World:
    """An 8 m x 4 m room (interior from (0, 0) to (8, 4)), symmetric under a half turn about
    its centre; with ``alcove``, a 1 m wide, 0.8 m deep recess in the north wall near the
    east end breaks the symmetry (unseen from the centre)."""
    cols, rows = int(8.4 / RES), int(5.4 / RES)
    occ = np.ones((rows, cols), dtype=bool)

    def cells(x0: float, y0: float, x1: float, y1: float) -> tuple[slice, slice]:
        def i(v: float) -> int:
            return int(round((v + 0.2) / RES))

        return slice(i(y0), i(y1)), slice(i(x0), i(x1))

    occ[cells(0.0, 0.0, 8.0, 4.0)] = False
    if alcove:
        occ[cells(6.2, 3.99, 7.2, 4.8)] = False
    return World(occ, RES, (-0.2, -0.2), name="room", default_start=(4.0, 2.0))


@cache
def world(name: str) -> World:
    if name == "room":
        return rect_room(alcove=False)
    if name == "room+alcove":
        return rect_room(alcove=True)
    return load_world(name)


@cache
def sonar_map(name: str) -> SonarMap:
    """The place map of a world (its truth on the library's 10 cm lattice); shared between
    tests, so each world's sonar tables are cast once."""
    return SonarMap(map_of_world(world(name)))


def pose_error(est_x: float, est_y: float, est_th: float, truth: Pose) -> tuple[float, float]:
    d_th = abs((est_th - truth.theta + math.pi) % (2 * math.pi) - math.pi)
    return math.hypot(est_x - truth.x, est_y - truth.y), d_th


#: A random turn and a drive the world leaves room for (the benchmark's own random walk).
clear_leg = load_benchmark("bench_localise").clear_leg


def test_expected_readings_match_the_simulators_sonar() -> None:
    """The beam model's expected echo is the simulated sonar's reading: noise-free scans
    agree with the table within 2 cm (median) and every heard beam is expected to echo."""
    from aike_agent.localise import rays_relative

    for name in ("gateway", "l-place"):
        robot = SimRobot(world(name), noise="none", seed=0)
        rays = scan_full_turn(robot)
        fwd, left, bear, z = rays_relative(rays, robot.odometry())
        t = robot.true_pose
        c, s = math.cos(t.theta), math.sin(t.theta)
        echo, _, _ = sonar_map(name).expected(
            t.x + c * fwd - s * left, t.y + s * fwd + c * left, t.theta + bear
        )
        heard = np.isfinite(z)
        assert heard.sum() > 100
        assert np.isfinite(echo[heard]).all()
        assert float(np.median(np.abs(z[heard] - echo[heard]))) < 0.02


def test_converges_from_a_uniform_prior_over_the_place() -> None:
    """Woken anywhere in the L-shaped place (uniform over position and heading): after a
    scan, a move and a second scan the estimate is confident and within 10 cm and 5 deg."""
    w = world("l-place")
    for seed in (0, 1):
        robot = SimRobot(w, start=(1.0, 1.0) if seed == 0 else (2.2, 3.6), seed=seed)
        loc = Localiser({"l": sonar_map("l-place")}, seed=seed)
        loc.start_global()
        loc.update(scan_full_turn(robot), robot.odometry())
        turn, dist = clear_leg(w, robot.true_pose, np.random.default_rng(seed))
        robot.rotate(turn)
        robot.move(dist)
        est = loc.update(scan_full_turn(robot), robot.odometry())
        err, d_th = pose_error(est.x, est.y, est.theta, robot.true_pose)
        assert not est.ambiguous and est.place == "l"
        assert err < 0.10 and d_th < math.radians(5.0)
        assert est.std_xy_m < 0.15  # and it says how sure it is


def test_tracks_a_drifting_robot_better_than_dead_reckoning() -> None:
    """From a known start, over 14 legs with realistic odometry drift, the localiser's pose
    error stays under 10 cm and its median is under half the dead-reckoning error's."""
    w = world("gateway")
    loc_err, dr_err = [], []
    for seed in (0, 1):
        rng = np.random.default_rng(100 + seed)
        robot = SimRobot(w, seed=seed)
        t0 = robot.true_pose
        loc = Localiser({"g": sonar_map("gateway")}, seed=seed)
        loc.start_at("g", t0.x, t0.y, t0.theta, odom=robot.odometry())
        for _ in range(14):
            turn, dist = clear_leg(w, robot.true_pose, rng)
            robot.rotate(turn)
            robot.move(dist)
            est = loc.update(scan_full_turn(robot), robot.odometry())
            truth, odo = robot.true_pose, robot.odometry()
            loc_err.append(pose_error(est.x, est.y, est.theta, truth)[0])
            # dead reckoning: the start plus the odometry (which starts facing north, as the
            # robot does)
            dr_err.append(math.hypot(t0.x + odo.x - truth.x, t0.y + odo.y - truth.y))
    assert max(loc_err) < 0.10
    assert float(np.median(loc_err)) < 0.5 * float(np.median(dr_err))


def test_symmetric_room_answers_ambiguous_not_a_guess() -> None:
    """In a rectangular room nothing tells a pose from its half-turn image: over scans and
    moves the estimate stays ambiguous, with the truth and its mirror image as the two top
    hypotheses at about equal weight, and no move would tell them apart."""
    w = world("room")
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        robot = SimRobot(w, start=(4.0, 2.0), seed=seed)
        loc = Localiser({"room": sonar_map("room")}, seed=seed)
        loc.start_global()
        for _ in range(3):
            est = loc.update(scan_full_turn(robot), robot.odometry())
            t = robot.true_pose
            assert est.ambiguous
            top = est.hypotheses[:2]
            assert len(top) == 2 and all(h.weight > 0.15 for h in top)
            mirror = Pose(8.0 - t.x, 4.0 - t.y, t.theta + math.pi)
            errs = sorted(
                (pose_error(h.x, h.y, h.theta, t)[0], pose_error(h.x, h.y, h.theta, mirror)[0])
                for h in top
            )
            assert errs[0][0] < 0.15 and errs[1][1] < 0.15  # one is the truth, one its image
            move = loc.propose_move(est)
            assert move is None or move.separation_m < 0.05
            turn, dist = clear_leg(w, t, rng)
            robot.rotate(turn)
            robot.move(min(dist, 0.6))


def test_moves_to_tell_hypotheses_apart_then_answers() -> None:
    """The same room with a recess near one end, unseen from the centre: ambiguous at
    first; following ``propose_move`` it sees the recess within four moves and answers,
    confident and right (within 15 cm and 10 deg)."""
    w = world("room+alcove")
    for seed in (0, 1):
        robot = SimRobot(w, start=(4.0, 2.0), seed=seed)
        loc = Localiser({"room": sonar_map("room+alcove")}, seed=seed)
        loc.start_global()
        est = loc.update(scan_full_turn(robot), robot.odometry())
        assert est.ambiguous
        for _ in range(4):
            move = loc.propose_move(est)
            assert move is not None and move.separation_m > 0.05
            robot.rotate(move.turn_rad)
            robot.move(move.distance_m)
            est = loc.update(scan_full_turn(robot), robot.odometry())
            if not est.ambiguous:
                break
        assert not est.ambiguous
        err, d_th = pose_error(est.x, est.y, est.theta, robot.true_pose)
        assert err < 0.15 and d_th < math.radians(10.0)


def test_global_localisation_picks_the_right_place_of_several() -> None:
    """With the library's three places (gateway, l-place, complex), a robot woken in
    l-place or complex is placed in the right one, confidently, within 15 cm."""
    names = ("gateway", "l-place", "complex")
    for k, name in enumerate(("l-place", "complex")):
        robot = SimRobot(world(name), seed=k)
        loc = Localiser({n: sonar_map(n) for n in names}, seed=k)
        loc.start_global()
        est = loc.update(scan_full_turn(robot), robot.odometry())
        for _ in range(3):
            if not est.ambiguous:
                break
            move = loc.propose_move(est)
            assert move is not None
            robot.rotate(move.turn_rad)
            robot.move(move.distance_m)
            est = loc.update(scan_full_turn(robot), robot.odometry())
        assert est.place == name and not est.ambiguous
        assert pose_error(est.x, est.y, est.theta, robot.true_pose)[0] < 0.15


def test_rebase_takes_an_odometry_jump_as_no_motion() -> None:
    """A correction of the odometry's frame (rebase) moves no particle; the next odometry
    change moves them all by it."""
    loc = Localiser({"g": sonar_map("gateway")}, seed=3)
    loc.start_at("g", 1.0, 1.0, math.pi / 2, odom=Pose(0.0, 0.0, math.pi / 2))
    before = loc.x.copy(), loc.y.copy()
    loc.rebase(Pose(5.0, -2.0, 0.3))
    loc.predict(Pose(5.0, -2.0, 0.3))
    assert np.array_equal(loc.x, before[0]) and np.array_equal(loc.y, before[1])
    loc.predict(Pose(5.0 + math.cos(0.3), -2.0 + math.sin(0.3), 0.3))  # 1 m straight ahead
    assert abs(float(np.mean(loc.y - before[1])) - 1.0) < 0.05  # the particles face north


def test_bad_input_is_a_clear_error() -> None:
    with pytest.raises(LocaliseError, match="no maps"):
        Localiser({})
    loc = Localiser({"g": sonar_map("gateway")})
    with pytest.raises(LocaliseError, match="start the localiser"):
        loc.estimate()
    with pytest.raises(LocaliseError, match="no map of place"):
        loc.start_at("nowhere", 0.0, 0.0, 0.0)
    loc.start_at("g", 1.0, 1.0, math.pi / 2)
    with pytest.raises(LocaliseError, match="empty scan"):
        loc.update([], Pose(0.0, 0.0, math.pi / 2))
