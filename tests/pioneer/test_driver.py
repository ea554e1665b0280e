"""The driver against the emulator, over TCP and over a pseudo-terminal, and on a stepped clock
(simulated time: tests/pioneer/stepped.py) where a test bounds how closely a motion ends. On
the stepped clock a SIP's answer reaches the robot before the next SIP whatever the machine's
load, so a motion ends where the driver's control law and the emulator's physics put it: at
rest within the driver's own tolerances (``PioneerConfig.dist_tolerance_mm``,
``angle_tolerance_deg``) on its odometry, and the emulator's true pose agrees with that
odometry to within an odometry unit (no noise). On the wall clock a late SIP or command moves
the end, so the tests there assert what the transport carries, not how closely it ends."""

from __future__ import annotations

import math

import pytest
import serial

from aike_agent.robot.base import PIONEER1_SONARS, RobotError, normalize_angle, scan_full_turn
from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.driver import turn_goal

from .conftest import HANG_S, wait_until


def test_connect_over_tcp_reads_name_class_subclass_and_picks_pioneer1_units(
    make_emulator, connect
):
    emu = make_emulator()
    robot = connect(emu.url)
    assert (robot.info.name, robot.info.robot_class, robot.info.subclass) == (
        "AIKE emulator", "Pioneer", "pion1m",
    )
    assert robot.table is p.PIONEER1 and not robot.mobilesim
    assert robot.sonars == PIONEER1_SONARS
    assert robot.battery_v == pytest.approx(13.0)
    pose = robot.odometry()
    assert (pose.x, pose.y, pose.theta) == pytest.approx((0.0, 0.0, math.pi / 2))
    assert emu.motors_enabled and emu.sonar_on


def test_sense_gives_one_fresh_reading_per_sonar_at_the_wall_distances(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url)
    before = robot.clock_s
    readings = robot.sense()
    assert [r.index for r in readings] == list(range(7))
    assert all(r.time_s > before for r in readings)
    # facing north in a room whose inner walls are at 0.1 and 5.9 m, from (3, 3)
    assert readings[3].range_m == pytest.approx(5.9 - 3.0 - 0.13, abs=0.02)
    assert readings[0].range_m == pytest.approx(3.0 - 0.1 - 0.1, abs=0.02)  # west
    assert readings[6].range_m == pytest.approx(5.9 - 3.0 - 0.1, abs=0.02)  # east
    latest = robot.latest_sonar()
    assert all(r is not None for r in latest)


def _tol_m(robot) -> float:
    """The driver's distance tolerance (m): a move ends at rest within it, on its odometry."""
    return robot.config.dist_tolerance_mm / 1000.0


def _unit_m(robot) -> float:
    """One odometry unit (m): how far the SIP's pose and the true pose may differ."""
    return robot.table.dist_conv / 1000.0


def test_move_drives_the_distance_by_odometry_and_the_robot_follows(stepped):
    emu, robot, _ = stepped()
    tol = _tol_m(robot)
    result = robot.move(1.0)
    assert not result.stalled
    assert result.distance_m == pytest.approx(1.0, abs=tol)
    pose = robot.odometry()
    assert (pose.x, pose.y) == pytest.approx((0.0, result.distance_m), abs=_unit_m(robot))
    # the robot really went there: the simulated truth is the odometry (no noise), 3 m north
    truth = emu.sim.true_pose
    assert (truth.x, truth.y) == pytest.approx((3.0, 3.0 + pose.y), abs=_unit_m(robot))
    back = robot.move(-0.5)
    assert back.distance_m == pytest.approx(-0.5, abs=tol)
    assert not emu.motors_running


@pytest.mark.parametrize("deg", [90.0, -45.0, 200.0])
def test_rotate_turns_by_odometry(stepped, deg):
    emu, robot, _ = stepped()
    tol = robot.config.angle_tolerance_deg
    turned = robot.rotate(math.radians(deg))
    assert math.degrees(turned) == pytest.approx(deg, abs=tol)
    expected = math.pi / 2 + math.radians(deg)
    err = normalize_angle(robot.odometry().theta - expected)
    assert abs(math.degrees(err)) <= tol
    # and the robot turned as its odometry says (to within a heading unit)
    truth = normalize_angle(emu.sim.true_pose.theta - expected)
    assert abs(math.degrees(truth - err)) <= math.degrees(robot.table.angle_conv)
    assert not emu.motors_running


def test_move_into_a_wall_stalls_and_stops_the_motors(make_emulator, connect):
    emu = make_emulator(start=(3.0, 5.0))
    robot = connect(emu.url)
    result = robot.move(2.0)
    assert result.stalled
    assert 0.4 < result.distance_m < 0.8  # the wall is 0.9 m ahead, the body 0.22 m
    assert wait_until(lambda: emu.stops >= 1) and not emu.motors_running


def test_full_turn_scan_through_the_driver(stepped):
    _, robot, _ = stepped()
    rays = scan_full_turn(robot, steps=8, readings=1)
    assert len(rays) == 8 * 7
    assert sum(r.range_m is not None for r in rays) > 40
    err = normalize_angle(robot.odometry().theta - math.pi / 2)
    # each turn aims at the last one's goal plus its step, and ends at rest within the
    # driver's angle tolerance of it: the full turn closes within that tolerance (the steps'
    # errors do not add up)
    assert abs(math.degrees(err)) <= robot.config.angle_tolerance_deg


def _carried_exactly(robot, emu) -> None:
    """At rest, the driver's odometry is the robot's own (the SIPs came across whole), to
    within an odometry unit: what a transport must carry, however late its bytes come."""
    assert wait_until(lambda: not emu.motors_running)
    sips = robot.decoder.sip_count
    assert wait_until(lambda: robot.decoder.sip_count > sips)  # a SIP sent at rest
    pose, own = robot.odometry(), emu.sim.odometry()
    assert (pose.x, pose.y) == pytest.approx((own.x, own.y), abs=_unit_m(robot))
    assert abs(normalize_angle(pose.theta - own.theta)) <= robot.table.angle_conv


def test_driver_over_a_pty_connects_moves_rotates_and_senses(make_emulator, connect):
    # the pty as a transport (the emulator on the wall clock): how closely a motion ends is
    # the stepped tests' (above); here, that the motions happen and their SIPs come whole
    emu = make_emulator(pty=True, tcp=False)
    assert emu.pty_path is not None
    robot = connect(emu.pty_path)
    assert robot.info.subclass == "pion1m"
    assert len(robot.sense()) == 7
    moved = robot.move(0.5)
    assert not moved.stalled and moved.distance_m > 0.25  # forward, most of the way
    _carried_exactly(robot, emu)
    assert math.degrees(robot.rotate(math.radians(-90))) < -45  # clockwise, most of it
    _carried_exactly(robot, emu)
    robot.close()
    assert emu.closes == 1


def test_robot_left_open_by_a_crashed_client_is_closed_and_resynced(make_emulator, connect):
    emu = make_emulator(pty=True, tcp=False)
    # a client that syncs and opens, then dies without CLOSE: the robot keeps streaming SIPs.
    # It reads each SYNC echo whole (the read ends when the bytes are there; the limit is a
    # hang bound), so no echo is left on the line for the driver to take for its own
    port = serial.serial_for_url(emu.pty_path, baudrate=9600, timeout=HANG_S)
    echoes = [b"\x00", b"\x01", p.encode_sync2(emu.name, "Pioneer", emu.model)]
    for cmd, echo in zip((0, 1, 2), echoes, strict=True):
        port.write(p.encode_command(cmd))
        assert port.read(len(p.frame(echo))) == p.frame(echo)
    port.write(p.encode_command(p.Command.OPEN))
    assert wait_until(lambda: emu.sips_sent > 3)
    port.close()
    robot = connect(emu.pty_path)
    assert emu.closes == 1  # the driver saw SIPs while syncing and closed the old session
    assert robot.move(0.3).distance_m > 0.15  # it drives (how closely: the stepped tests)
    _carried_exactly(robot, emu)


def test_mobilesim_flavour_mm_per_s_wheel_speeds_tail_and_sim_exit(stepped):
    emu, robot, port = stepped(flavour="mobilesim", model="pion1x")
    assert robot.mobilesim and robot.table is p.PIONEER1
    robot.vel(200)
    # 200 mm/s at the emulator's 500 mm/s^2: reached within half a second (5 SIPs)
    assert port.run_until(lambda: abs(robot.wheel_velocities_mm_s()[0] - 200) < 1.0, 6)
    sip = robot.last_sip
    assert sip is not None and sip.type == p.SIP_STOPPED and sip.battery_x10 == 130
    assert len(sip.sonars) == 7  # every sonar in every SIP
    robot.stop()
    tol = robot.config.angle_tolerance_deg
    assert math.degrees(robot.rotate(math.radians(30))) == pytest.approx(30, abs=tol)
    robot.sim_exit()
    assert emu.exit_requested.is_set()  # acted on as it arrived


def test_p3dx_units_sixteen_sonars_and_the_move_command(stepped):
    _, robot, port = stepped(model="p3dx")
    assert robot.table is p.P3DX and len(robot.sonars) == 16
    readings = robot.sense()
    assert len(readings) == 16
    assert readings[3].range_m == pytest.approx(5.9 - 3.0 - 0.166, abs=0.05)
    assert robot.move(0.8).distance_m == pytest.approx(0.8, abs=_tol_m(robot))
    start = robot.odometry().y
    robot.move_mm(300)
    # the robot's own MOVE ends within 2 mm (the emulator's MOVE deadband) and an odometry
    # unit of the 300 mm, well within 30 SIPs (3 s) at 500 mm/s^2
    assert port.run_until(lambda: robot.odometry().y - start > 0.298 - _unit_m(robot), 30)
    tol = robot.config.angle_tolerance_deg
    assert math.degrees(robot.rotate(math.radians(-60))) == pytest.approx(-60, abs=tol)


def test_pioneer1_has_no_move_command(make_emulator, connect):
    robot = connect(make_emulator().url)
    with pytest.raises(RobotError, match="no MOVE"):
        robot.move_mm(100)


def test_head_and_dhead_turn_with_the_robots_own_controller(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url)
    robot.dhead(90)
    assert wait_until(lambda: abs(robot.odometry().theta - math.pi) < 0.02)
    robot.head(0)  # the robot's own frame: 0 is where it faced at the start
    assert wait_until(lambda: abs(robot.odometry().theta - math.pi / 2) < 0.02)


def test_keepalive_holds_off_the_watchdog_while_idle(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url)
    robot.vel(100)
    assert wait_until(lambda: robot.clock_s > 4.0)  # twice the robot's watchdog
    assert robot.keepalives > 0 and emu.watchdog_trips == 0 and emu.motors_running
    robot.stop()


def test_watchdog_stops_a_robot_whose_client_goes_quiet(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url, keepalive_s=100.0)
    robot.vel(100)
    assert wait_until(lambda: emu.watchdog_trips >= 1)
    assert not emu.motors_running


def test_close_sends_stop_then_close(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url)
    robot.vel(150)
    robot.close()
    assert wait_until(lambda: emu.closes == 1)
    cmds = [c for _, c, _ in emu.commands if c != p.Command.PULSE]
    assert cmds[-2:] == [p.Command.STOP, p.Command.CLOSE]
    assert not emu.motors_running
    robot.close()  # idempotent
    with pytest.raises(RobotError, match="closed"):
        robot.sense()


def test_context_manager_closes(make_emulator):
    from aike_agent.robot.pioneer import PioneerRobot

    emu = make_emulator()
    with PioneerRobot.connect(emu.url) as robot:
        robot.sense()
    assert wait_until(lambda: emu.closes == 1)


def test_odometry_through_the_emulator_survives_counter_wraps(stepped):
    # raw counters start just below the 15-bit wrap and the heading near +-180 degrees
    emu, robot, _ = stepped(start=(1.0, 3.0), raw_origin=(32700, 32760, 510))
    tol = robot.config.angle_tolerance_deg
    assert math.degrees(robot.rotate(math.radians(-90))) == pytest.approx(-90, abs=tol)
    total = 0.0
    for _ in range(2):
        total += robot.move(1.8).distance_m  # each crosses a wrap (1.66 m on a Pioneer 1)
    pose, own = robot.odometry(), emu.sim.odometry()
    assert total == pytest.approx(3.6, abs=2 * _tol_m(robot))  # two moves, each within it
    # a wrap lost or doubled would be 1.66 m off; the decoded pose is the robot's own
    assert (pose.x, pose.y) == pytest.approx((own.x, own.y), abs=_unit_m(robot))
    assert emu.sim.true_pose.x == pytest.approx(1.0 + pose.x, abs=_unit_m(robot))
    # along the heading the turn left (within its tolerance of east)
    assert pose.x == pytest.approx(total, abs=total * (1 - math.cos(math.radians(tol))))


def test_a_repeated_turn_continues_from_the_last_goal_any_other_from_the_pose():
    step = math.radians(15.0)
    chain = math.radians(5.0)
    # the next step of a scan: from the goal, so the steps' errors do not add up
    assert turn_goal(0.01, step, 0.0, step, chain) == pytest.approx(step)
    assert turn_goal(step + 0.01, step, step, step, chain) == pytest.approx(2 * step)
    # a turn by another angle (a caller turning from its odometry to a heading): from the pose
    assert turn_goal(step + 0.01, -0.5, step, step, chain) == pytest.approx(step + 0.01 - 0.5)
    # far from the last goal (something moved the robot), or no last turn: from the pose
    assert turn_goal(step + 0.2, step, step, step, chain) == pytest.approx(2 * step + 0.2)
    assert turn_goal(0.3, step, None, None, chain) == pytest.approx(0.3 + step)


def test_a_turn_to_a_heading_from_the_odometry_reaches_it_after_a_scan_step(stepped):
    # the explorer turns by (heading - odometry) after a scan: the robot must end at that
    # heading, not at the last scan goal plus the turn (which repeats the scan's error)
    emu, robot, port = stepped()
    robot.rotate(math.radians(45.0))
    emu.sim.step(0.0, math.radians(3.0), 1.0)  # a push of 3 degrees between the two turns
    before = robot.odometry().theta
    assert port.run_until(lambda: robot.odometry().theta - before > math.radians(2.0), 1)
    target = math.pi / 2 - math.radians(90.0)
    robot.rotate(normalize_angle(target - robot.odometry().theta))
    err = normalize_angle(robot.odometry().theta - target)
    assert abs(math.degrees(err)) <= robot.config.angle_tolerance_deg
    assert not emu.motors_running


def test_an_idle_driver_keeps_a_fast_simulator_hearing_from_it(stepped):
    # AMRISim at 10x: a SIP every 100 ms covering 1 s, and a watchdog counting simulated
    # seconds (2 s). Before the driver has measured the step (no motion yet) it pulses as if
    # each SIP were a second, not the 0.1 s of real time (which let 5 s pass between commands)
    emu, robot, _ = stepped(flavour="amrisim", model="pion1x", time_scale=10.0)
    assert emu.sip_period_s == pytest.approx(1.0)
    assert robot.step_s is None
    opened = emu.sim_time_s
    for _ in range(6):
        robot.sense()
    now = emu.sim_time_s
    assert now - opened >= 5.0
    times = [opened, *(t for t, _, _ in list(emu.commands) if t >= opened), now]
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    # a command after every SIP (each a simulated second): never the watchdog's 2 s
    assert max(gaps) <= emu.sip_period_s + 1e-9 < emu.watchdog_s
