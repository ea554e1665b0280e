"""Faults injected by the emulator: the driver never crashes, never leaves the motors running,
and reports the fault as a clear RobotError."""

from __future__ import annotations

import _thread
import collections
import math
import signal

import pytest

from aike_agent.robot.base import RobotError
from aike_agent.robot.pioneer import PioneerConfig, PioneerRobot
from aike_agent.robot.pioneer.emulator import Faults
from aike_agent.robot.pioneer.protocol import Command

from .conftest import wait_until

#: The driver's limit for a silent robot in the test about one: a hang bound (see
#: conftest.HANG_S), so only a robot that really went silent trips it, never a SIP that a loaded
#: machine delayed. The fault is the limit's expiry; how soon it comes is not under test.
SILENT_S = 10.0


class _OnCommand(collections.deque):
    """The emulator's command log, calling ``action`` (once, in the emulator's thread) when the
    first command that ``when`` accepts arrives: by event order, not by a timer, so the fault
    comes while the motion is surely under way (a timer fires late on a loaded machine, after
    the motion had ended)."""

    def __init__(self, log: collections.deque, when, action) -> None:
        super().__init__(log, maxlen=log.maxlen)
        self.when, self.action, self.fired = when, action, False

    def append(self, item: tuple[float, int, int | bytes | None]) -> None:
        super().append(item)
        _, cmd, arg = item
        if not self.fired and self.when(cmd, arg):
            self.fired = True
            self.action()


def _on(emu, when, action) -> _OnCommand:
    hook = _OnCommand(emu.commands, when, action)
    emu.commands = hook
    return hook


class _Once:
    fired = False


def _on_motion(emu, when, action) -> _Once:
    """Call ``action`` (once, in the emulator's thread, between two steps of its simulation)
    at the first simulated step at which ``when(v_mps, w_radps)`` holds: the motion is under
    way, whatever the load, and any command that started it has been acted on."""
    step, once = emu.sim.step, _Once()

    def stepped(v_mps: float, w_radps: float, dt_s: float) -> bool:
        blocked = step(v_mps, w_radps, dt_s)
        if not once.fired and when(v_mps, w_radps):
            once.fired = True
            action()
        return blocked

    emu.sim.step = stepped
    return once


def _driving(cmd: int, arg: int | bytes | None) -> bool:
    """A forward velocity: a move's first command."""
    return cmd == Command.VEL and bool(arg)



def test_dropped_bytes_corrupt_checksums_and_garbage_are_survived(stepped):
    faults = Faults(drop_byte_p=0.002, corrupt_p=0.1, garbage_p=0.1)
    # on a stepped clock (simulated time): a SYNC echo that lost a byte is tried again after
    # sync_timeout_s (a late one is skipped when it comes): the driver's own default, not the
    # hang bound, or a lost echo costs 60 s
    emu, robot, _ = stepped(faults=faults, seed=3,
                            config={"sync_timeout_s": PioneerConfig.sync_timeout_s})
    assert len(robot.sense()) == 7
    # a motion ends at rest on the reported pose, lost SIPs or not: each SIP carries the
    # whole pose, so within the driver's tolerances (5 mm, 1 degree) of what it asked
    cfg = robot.config
    assert robot.move(0.6).distance_m == pytest.approx(0.6, abs=cfg.dist_tolerance_mm / 1000)
    turned = math.degrees(robot.rotate(math.radians(90)))
    assert turned == pytest.approx(90, abs=cfg.angle_tolerance_deg)
    stats = robot.stats
    assert stats["bad_checksum"] > 0 and stats["garbage_bytes"] > 0
    assert robot.fault is None
    # no damaged packet was taken for data: the odometry is exactly the robot's own, to
    # within an odometry unit (the robot is at rest, so the last whole SIP says where)
    assert not emu.motors_running
    pose, own = robot.odometry(), emu.sim.odometry()
    assert (pose.x, pose.y) == pytest.approx((own.x, own.y), abs=robot.table.dist_conv / 1000)
    assert math.cos(pose.theta - own.theta) >= math.cos(robot.table.angle_conv)


def test_stalled_wheels_end_the_move_with_a_stall_and_stop(make_emulator, connect):
    emu = make_emulator(faults=Faults(stall=True))
    robot = connect(emu.url)
    result = robot.move(1.0)
    assert result.stalled and abs(result.distance_m) < 0.05
    turned = robot.rotate(math.radians(90))
    assert abs(turned) < math.radians(5)
    assert wait_until(lambda: emu.stops >= 2)
    assert not emu.motors_running


def test_robot_that_stops_answering_mid_move_is_stopped_and_reported(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url, answer_timeout_s=SILENT_S)
    hook = _on(emu, _driving, lambda: setattr(emu.faults, "mute", True))
    with pytest.raises(RobotError, match=r"stopped answering \(no SIP for"):
        robot.move(3.0)  # the reader thread's fault, not a waiting call's own give-up
    assert hook.fired  # the robot went silent during the move, after its first command
    # the fault ended the move: the robot got nowhere near the 3 m it was sent
    assert robot.odometry().y < 2.5
    # the driver sent STOP although the robot no longer talks back, after the move's start
    assert wait_until(lambda: emu.stops >= 1) and not emu.motors_running
    cmds = [c for _, c, _ in emu.commands]
    assert Command.STOP in cmds[cmds.index(Command.VEL):]
    with pytest.raises(RobotError, match="stopped answering"):
        robot.sense()
    robot.close()  # never raises
    assert wait_until(lambda: emu.closes == 1)


def test_disconnect_mid_rotate_over_tcp_is_reported(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url)  # answer_timeout_s a hang bound: the loss itself is the event
    hook = _on_motion(emu, lambda v, w: w != 0.0, emu.disconnect)
    with pytest.raises(RobotError, match="lost the connection"):
        robot.rotate(math.radians(720))
    assert hook.fired and not emu.motors_running
    robot.close()
    # the emulator still listens: a new client connects and drives
    again = connect(emu.url)
    assert again.move(0.2).distance_m == pytest.approx(0.2, abs=0.01)


def test_disconnect_mid_move_over_a_pty_is_reported(make_emulator, connect):
    emu = make_emulator(pty=True, tcp=False)
    robot = connect(emu.pty_path)  # answer_timeout_s a hang bound: the loss is the event
    hook = _on_motion(emu, lambda v, w: v > 0.0, emu.disconnect)
    with pytest.raises(RobotError, match="lost the connection"):
        robot.move(3.0)
    assert hook.fired and not emu.motors_running
    robot.close()


def test_silent_robot_fails_to_connect_with_a_clear_error(make_emulator):
    emu = make_emulator(faults=Faults(mute=True))
    with pytest.raises(RobotError, match="no answer from a Pioneer"):
        PioneerRobot.connect(emu.url, PioneerConfig(sync_timeout_s=0.2, sync_tries=3))
    # it gave up after its three tries, each a SYNC0 the silent robot heard
    assert wait_until(lambda: [c for _, c, _ in emu.commands].count(0) == 3)


def test_unopenable_port_fails_with_a_clear_error(tmp_path):
    with pytest.raises(RobotError, match="cannot open"):
        PioneerRobot.connect(str(tmp_path / "ttyUSB9"))
    with pytest.raises(RobotError, match="cannot open"):
        PioneerRobot.connect("socket://127.0.0.1:1")


def test_ctrl_c_during_a_move_stops_the_motors(make_emulator, connect):
    # Ctrl-C as a command line gets it: Python's own handler, whatever a test before this
    # one left installed (interrupt_main does nothing under SIG_IGN or SIG_DFL)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    emu = make_emulator()
    robot = connect(emu.url)
    _on(emu, _driving, _thread.interrupt_main)  # Ctrl-C once the move is under way
    try:
        with pytest.raises(KeyboardInterrupt):
            robot.move(3.0)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert wait_until(lambda: emu.stops >= 1) and not emu.motors_running
    robot.close()
    cmds = [c for _, c, _ in emu.commands]
    assert cmds[-2:] == [29, 2]  # STOP, CLOSE


def test_watchdog_is_only_a_warning_on_mobilesim(make_emulator, connect):
    emu = make_emulator(flavour="mobilesim")
    robot = connect(emu.url, keepalive_s=100.0)
    robot.vel(50)
    assert wait_until(lambda: robot.clock_s > 3.0)
    assert emu.watchdog_trips == 0 and emu.motors_running
    robot.stop()


def test_stop_from_another_thread_ends_a_running_move(make_emulator, connect):
    emu = make_emulator()
    robot = connect(emu.url)
    # e.g. an operator's pause arriving over the websocket: sent from the emulator's thread
    # once the robot has driven 0.2 m (in simulated, not wall, time)
    start_y = emu.sim.true_pose.y
    hook = _on_motion(emu, lambda v, w: emu.sim.true_pose.y - start_y > 0.2, robot.stop)
    result = robot.move(2.0)
    assert hook.fired
    assert 0.2 < result.distance_m < 1.5 and not result.stalled
    assert wait_until(lambda: not emu.motors_running) and emu.stops >= 1
    assert robot.move(0.2).distance_m == pytest.approx(0.2, abs=0.02)  # usable afterwards


def test_loopback_port_syncs_with_itself_but_reports_no_sips():
    # loop:// echoes our own SYNC packets back, like a robot would, but never sends a SIP
    with pytest.raises(RobotError, match="no SIP after OPEN"):
        PioneerRobot.connect("loop://", PioneerConfig(answer_timeout_s=0.3))


def test_unknown_subclass_falls_back_by_name():
    robot = PioneerRobot(None, "test://")
    robot._set_model("robot", "Pioneer", "pion1-custom")
    assert robot.table.name == "pioneer1" and len(robot.sonars) == 7
    robot._set_model("MobileSim", "Pioneer", "p3at")
    assert robot.table.name == "p3dx" and robot.mobilesim and len(robot.sonars) == 16
    robot._set_model("robot", "Pioneer", "p3dx")
    assert robot.table.name == "p3dx" and not robot.mobilesim
