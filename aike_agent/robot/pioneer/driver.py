"""``PioneerRobot``: the ``Robot`` interface over the Pioneer serial protocol (pyserial).

One background thread reads the port: it deframes packets (dropping and counting garbage),
parses SIPs into odometry, the latest reading per sonar and the stall bits, and sends a PULSE
whenever nothing was sent for ``keepalive_s`` so the robot's ~2 s watchdog never fires while we
are alive. If no SIP arrives for ``answer_timeout_s`` (or the port fails) the thread sends STOP,
records a ``RobotError`` and every waiting or later call raises it.

Time: a SIP comes every 100 ms on every Pioneer; a simulator run faster than real time (AMRISim
at 4x or 10x) still sends 10 SIPs a wall second, each covering more simulated motion. Motion
timeouts count SIP cycles (``sip_period_s`` each), so they stay meaningful at any speed; the
dead-robot timeout is wall time. ``clock_s`` is the robot's time as the driver measures it: the
simulated seconds per SIP are learned from the reported velocities and the odometry.

Motion is closed on the odometry received, never timed: each SIP the remaining distance or
angle sets the next command, knowing that a command shows only a few SIPs later (0.2-0.3 s on
AMRISim, learned per session) and that one SIP may cover up to a second of motion (learned, and
assumed until learned). A motion ends on the reported pose, at rest, within tolerance; an
overshoot is driven back. A turn by the same angle as the turn just before it continues that
series from its goal, so a full-turn scan of 24 steps ends where it began, whatever each step's
error; any other turn is from where the robot is, so a caller that turns by the angle from its
odometry to a heading reaches that heading.

Frames: odometry starts at (0, 0) facing ``start_heading_rad`` (pi/2, north, as ``SimRobot``),
whatever the robot's own counters say; see ``protocol.Odometer``.
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import logging
import math
import socket
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

from aike_agent.robot.base import (
    MoveResult,
    Pose,
    Robot,
    RobotError,
    SonarReading,
    normalize_angle,
)
from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.decoder import SipDecoder
from aike_agent.robot.pioneer.protocol import Command, ConversionTable

log = logging.getLogger(__name__)

MAX_PER_SIP = {"mm": 60.0, "deg": 4.0}  # at real time: 600 mm/s, 40 deg/s; at 10x: a tenth
MIN_SAMPLE = {"mm": 10.0, "deg": 4.0}  # runs measurable to a few % (0.05 mm, 0.35 deg units)


@dataclass(frozen=True)
class PioneerConfig:
    """Driver settings; the defaults suit a Pioneer 1 at 9600 baud, MobileSim and AMRISim."""

    baudrate: int = 9600
    start_heading_rad: float = math.pi / 2
    model: str | None = None  # force a conversion table (subclass name) instead of SYNC2's
    sync_timeout_s: float = 1.0  # wall, per SYNC step
    sync_tries: int = 4
    drain_s: float = 0.3
    read_timeout_s: float = 0.05
    sip_period_s: float = 0.1  # robot seconds per SIP at real time
    keepalive_s: float = 0.5  # robot or wall seconds without a command before a PULSE
    answer_timeout_s: float = 2.0  # wall seconds without a SIP before the robot is dead
    max_speed_mm_s: float = 300.0  # clipped to the model's maximum
    max_turn_deg_s: float = 60.0
    min_speed_mm_s: float = 40.0  # the slowest useful command at real time...
    min_turn_deg_s: float = 6.0  # ...lowered when one SIP covers more simulated time
    # until the session has measured it, assume one SIP of a simulator may cover this much
    # motion time (one at 10x): the first motion starts slowly rather than overshoot
    assumed_step_s: float = 1.0
    latency_sips: int = 3  # SIPs until a command shows (0.3 s), until measured
    max_latency_sips: int = 12
    heading_max_deg_s: float = 10.0  # heading hold while driving
    dist_tolerance_mm: float = 5.0
    angle_tolerance_deg: float = 1.0
    chain_turns_deg: float = 5.0  # a repeated turn chains its goal when still within this
    stall_sips: int = 2  # consecutive SIPs with a stall bit before we call it a stall
    no_progress_sips: int = 15  # SIPs commanded (past the latency) without moving: a stall
    settle_sips: int = 10  # SIPs allowed to come to rest after a motion
    sense_timeout_s: float = 3.0  # SIP-cycle seconds to wait for every sonar to fire


@dataclass(frozen=True)
class RobotInfo:
    """What SYNC2 said about the robot."""

    name: str
    robot_class: str
    subclass: str


@dataclass(frozen=True)
class _Snapshot:
    count: int
    x: float
    y: float
    theta: float  # unwrapped
    stalled: bool
    speed_raw: tuple[int, int, int | None]  # left, right, rotvel x10 as on the wire


class PioneerRobot(Robot):
    """A Pioneer (PSOS / P2OS / ARCOS), MobileSim or AMRISim, driven over a serial port or TCP."""

    def __init__(self, port: Any, url: str, config: PioneerConfig | None = None) -> None:
        """Take an open pyserial port; prefer ``PioneerRobot.connect(url)``."""
        self.url = url
        self.config = config or PioneerConfig()
        self._port = port
        self._reader = p.PacketReader()
        self._pending: collections.deque[bytes] = collections.deque()
        self._tx_lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._closing = False
        self.fault: RobotError | None = None
        self.info = RobotInfo("", "", "")
        cfg = self.config
        self._dec = SipDecoder(cfg.start_heading_rad, cfg.sip_period_s, self.max_range_m)
        self._last_sip_wall = time.monotonic()
        self._last_tx_wall = time.monotonic()
        self._last_tx_count = 0
        self.keepalives = 0
        self._last_cmd: dict[int, int | None] = {}
        self._stop_gen = 0  # bumped by stop(): an ongoing move or turn gives up
        # what the session has measured about the robot's timing
        self._step_samples: collections.deque[float] = collections.deque(maxlen=25)
        self._latency_samples: collections.deque[int] = collections.deque(maxlen=8)
        self._clock_s = 0.0
        self._prev_clock_pose: tuple[float, float, float] | None = None
        self._turn_goal: float | None = None  # unwrapped heading the last turn aimed at
        self._turn_angle: float | None = None  # the angle that turn was asked for

    # --- identity --------------------------------------------------------------------------------
    @property
    def table(self) -> ConversionTable:
        """The conversion table of the robot's model."""
        return self._dec.table

    @property
    def simulator(self) -> str | None:
        """``"MobileSim"`` or ``"AMRISim"`` when the vendor's simulator answered, else None."""
        return self._dec.simulator

    @property
    def mobilesim(self) -> bool:
        """Whether a vendor simulator (MobileSim or its continuation AMRISim) answered."""
        return self._dec.simulator is not None

    @property
    def no_echo_mm(self) -> float:
        """The range this robot reports when a sonar heard nothing."""
        return self._dec.no_echo_mm

    @property
    def decoder(self) -> SipDecoder:
        """The packet decoder (the state the SIPs carried)."""
        return self._dec

    # --- connecting ----------------------------------------------------------------------------
    @classmethod
    def connect(cls, url: str, config: PioneerConfig | None = None) -> PioneerRobot:
        """Open ``url`` (a device, ``socket://HOST:PORT``, ``loop://``...), sync, OPEN, ENABLE
        the motors and the sonars, and wait for the first SIP."""
        config = config or PioneerConfig()
        if url.startswith("pioneer:"):
            url = url[len("pioneer:") :]
        try:
            port = serial.serial_for_url(
                url, baudrate=config.baudrate, timeout=config.read_timeout_s,
                write_timeout=2.0,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RobotError(f"cannot open {url}: {exc}") from exc
        # pyserial leaves Nagle's algorithm on for socket://: our small commands would wait
        # for the robot's delayed ACK (40 ms on Linux), four SIPs of a simulator run fast
        sock = getattr(port, "_socket", None)
        if isinstance(sock, socket.socket):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return cls.attach(port, url, config)

    @classmethod
    def attach(cls, port: Any, url: str, config: PioneerConfig | None = None) -> PioneerRobot:
        """``connect`` over a port already open (anything with pyserial's ``read``,
        ``write``, ``in_waiting``, ``reset_input_buffer`` and ``close``, such as the
        emulator's ``SteppedPort``): sync, OPEN, ENABLE, and wait for the first SIP."""
        robot = cls(port, url, config)
        try:
            robot._handshake()
        except BaseException:
            robot.close()  # STOP and CLOSE in case OPEN got through; never raises
            raise
        return robot

    def _handshake(self) -> None:
        cfg = self.config
        self._sync()
        self._send(Command.OPEN)
        self._send(Command.PULSE)
        self._thread = threading.Thread(target=self._run, name="pioneer-reader", daemon=True)
        self._last_sip_wall = time.monotonic()
        self._thread.start()
        atexit.register(self.close)
        self._send(Command.ENABLE, 1)
        self._send(Command.SONAR, 1)
        # two SIPs after ENABLE / SONAR: the robot has acted on them
        with self._cond:
            deadline = time.monotonic() + cfg.answer_timeout_s + 1.0
            while self._dec.sip_count < 2 and self.fault is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
        if self.fault is not None:
            raise self.fault
        if self._dec.sip_count == 0:
            raise RobotError(f"{self.url}: synced, but the robot sent no SIP after OPEN")
        log.info(
            "connected to %s %s %s on %s (%s units)", self.info.name, self.info.robot_class,
            self.info.subclass, self.url, self.table.name,
        )

    def _sync(self) -> None:
        """SYNC0, SYNC1, SYNC2 with the recovery rules of pioneer-protocol.md."""
        cfg = self.config
        state = 0
        misses = 0
        restarts = 0
        while state < 3:
            self._send(state)
            deadline = time.monotonic() + cfg.sync_timeout_s
            outcome = "timeout"
            while True:
                payload = self._read_packet(deadline)
                if payload is None:
                    break
                kind = payload[0]
                if kind in p.SIP_TYPES:
                    outcome = "open"
                    break
                if kind == state:
                    outcome = "ok"
                    if state == 2:
                        self._set_model(*p.parse_sync2(payload))
                    break
                # a late echo of an earlier try, or something else: keep waiting
            if outcome == "ok":
                state += 1
                continue
            if outcome == "open":
                restarts += 1
                log.info("robot on %s is still open from an earlier client: closing it", self.url)
                if restarts > cfg.sync_tries:
                    raise RobotError(f"{self.url}: the robot keeps streaming SIPs; cannot sync")
                self._send(Command.CLOSE)
                self._drain(cfg.drain_s)
            else:
                misses += 1
                log.info("no answer to SYNC%d from %s (try %d)", state, self.url, misses)
                if misses >= cfg.sync_tries:
                    raise RobotError(
                        f"no answer from a Pioneer on {self.url} after {misses} tries "
                        f"(powered on? right port? {cfg.baudrate} baud?)"
                    )
                self._drain(0.0)
            state = 0

    def _set_model(self, name: str, cls: str, sub: str) -> None:
        self.info = RobotInfo(name, cls, sub)
        self._dec.set_model(name, cls, sub, self.config.model)
        self.sonars = self._dec.sonars
        self.radius_m = self.table.radius_m

    def _read_packet(self, deadline: float) -> bytes | None:
        """The next valid payload before ``deadline`` (sync phase only; no thread yet)."""
        while not self._pending:
            if time.monotonic() >= deadline:
                return None
            try:
                data = self._read_chunk()
            except (serial.SerialException, OSError) as exc:
                raise RobotError(f"lost the connection to {self.url}: {exc}") from exc
            if data:
                self._pending.extend(self._reader.feed(data))
        return self._pending.popleft()

    def _drain(self, seconds: float) -> None:
        """Read and discard for ``seconds``, then start deframing afresh (stats kept)."""
        deadline = time.monotonic() + seconds
        try:
            while time.monotonic() < deadline:
                self._port.read(256)
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise RobotError(f"lost the connection to {self.url}: {exc}") from exc
        self._pending.clear()
        stats = self._reader.stats
        self._reader = p.PacketReader()
        self._reader.stats = stats

    def _read_chunk(self) -> bytes:
        """Wait (up to the port timeout) for one byte, then take what is already there, never
        more than the packet being read needs: low latency on every pyserial port kind."""
        data = self._port.read(1)
        more = self._reader.needed() - 1
        if data and more > 0:
            avail = self._port.in_waiting
            if avail:
                data += self._port.read(min(more, avail))
        return bytes(data)

    # --- the reader thread ---------------------------------------------------------------------
    def _run(self) -> None:
        cfg = self.config
        while not self._stop_evt.is_set():
            try:
                data = self._read_chunk()
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial internals after the port was closed
                if not self._stop_evt.is_set():
                    self._fail(f"lost the connection to the robot on {self.url}: {exc}")
                return
            now = time.monotonic()
            if data:
                for payload in self._reader.feed(data):
                    self._handle(payload, now)
            if self._closing:
                continue
            if now - self._last_sip_wall > cfg.answer_timeout_s:
                if self._dec.sip_count == 0:
                    self._fail(f"{self.url}: synced, but the robot sent no SIP after OPEN")
                else:
                    self._fail(
                        f"the robot on {self.url} stopped answering "
                        f"(no SIP for {cfg.answer_timeout_s:.1f} s); motion stopped"
                    )
                return
            # robot time since the last command: SIPs times the simulated time each covers
            # (until measured, a simulator's SIP may cover up to ``assumed_step_s``: at 10x a
            # SIP is a second, and AMRISim's watchdog counts simulated seconds)
            unmeasured = cfg.assumed_step_s if self.simulator else cfg.sip_period_s
            quiet = (self._dec.sip_count - self._last_tx_count) * self._step_s(unmeasured)
            if now - self._last_tx_wall >= cfg.keepalive_s or quiet >= cfg.keepalive_s:
                try:
                    self._send(Command.PULSE)
                    self.keepalives += 1
                except RobotError as exc:
                    self._fail(str(exc))
                    return

    def _handle(self, payload: bytes, now: float) -> None:
        with self._cond:
            if self._dec.handle(payload):
                self._advance_clock()
                self._last_sip_wall = now
                self._cond.notify_all()

    def _advance_clock(self) -> None:
        """Robot time: each SIP covers the learned simulated step (real time until known)."""
        self._clock_s += self._step_s(self.config.sip_period_s)

    def _fail(self, message: str) -> None:
        """Record a fatal fault, try to stop the motors, wake every waiter."""
        log.error("%s", message)
        try:
            self._send(Command.STOP)
        except RobotError:
            pass
        with self._cond:
            if self.fault is None:
                self.fault = RobotError(message)
            self._cond.notify_all()

    # --- sending -------------------------------------------------------------------------------
    def _send(self, cmd: int, arg: int | str | bytes | None = None) -> None:
        data = p.encode_command(cmd, arg)
        with self._tx_lock:
            try:
                self._port.write(data)
            except (serial.SerialException, OSError) as exc:
                raise RobotError(f"cannot write to the robot on {self.url}: {exc}") from exc
            self._last_tx_wall = time.monotonic()
            self._last_tx_count = self._dec.sip_count

    def send(self, cmd: int, arg: int | str | bytes | None = None) -> None:
        """Send one raw command (numbers in ``protocol.Command``)."""
        self._check()
        self._send(cmd, arg)

    def _check(self) -> None:
        if self.fault is not None:
            raise self.fault
        if self._closed:
            raise RobotError(f"the robot on {self.url} is closed")

    # --- state ---------------------------------------------------------------------------------
    @property
    def clock_s(self) -> float:
        """Robot seconds since connect: each SIP counts the simulated step the session
        measured (``sip_period_s`` until measured, and on a real robot)."""
        return self._clock_s

    @property
    def sip_clock_s(self) -> float:
        """SIP cycles since connect times ``sip_period_s`` (what timeouts count)."""
        return self._dec.sip_count * self.config.sip_period_s

    @property
    def step_s(self) -> float | None:
        """Measured simulated seconds per SIP (0.1 at real time), None until measured."""
        return statistics.median(self._step_samples) if self._step_samples else None

    @property
    def latency_sips(self) -> int:
        """SIPs until a command shows: measured, or the configured guess."""
        if not self._latency_samples:
            return self.config.latency_sips
        return max(1, min(self.config.max_latency_sips, max(self._latency_samples)))

    def _step_s(self, default: float) -> float:
        step = self.step_s
        return default if step is None else step

    def odometry(self) -> Pose:
        """The latest dead-reckoned pose (still readable after a fault or close)."""
        with self._cond:
            x, y, th = self._dec.odometer.pose()
        return Pose(x, y, normalize_angle(th))

    @property
    def last_sip(self) -> p.SIP | None:
        """The latest SIP, raw."""
        return self._dec.last_sip

    @property
    def battery_v(self) -> float | None:
        """Battery voltage from the latest SIP (None before the first)."""
        sip = self._dec.last_sip
        return None if sip is None else sip.battery_v

    @property
    def stalled(self) -> bool:
        """Whether the latest SIP reports a stalled wheel."""
        sip = self._dec.last_sip
        return bool(sip and sip.stalled)

    @property
    def motors_enabled(self) -> bool | None:
        """FLAGS bit 0 on P2 and later; None on a Pioneer 1 (its FLAGS word is the PTU)."""
        sip = self._dec.last_sip
        if sip is None or self.table is p.PIONEER1:
            return None
        return bool(sip.flags & 0x01)

    def wheel_velocities_mm_s(self) -> tuple[float, float]:
        """(left, right) wheel velocities from the latest SIP."""
        return self._dec.wheel_velocities_mm_s()

    def latest_sonar(self) -> list[SonarReading | None]:
        """The latest reading of each sonar with its robot time (None: never fired yet)."""
        with self._cond:
            return [self._dec.latest.get(s.index) for s in self.sonars]

    @property
    def stats(self) -> dict[str, int]:
        """Counters of what arrived and what was dropped while resynchronising."""
        r, d = self._reader.stats, self._dec
        return {
            "packets": r.packets, "sips": d.sip_count, "garbage_bytes": r.garbage_bytes,
            "bad_count": r.bad_count, "bad_checksum": r.bad_checksum, "truncated": r.truncated,
            "bad_sips": d.bad_sips, "sonarless_sips": d.sonarless_sips,
            "simstats": d.simstats, "unknown_packets": d.unknown_packets,
            "keepalives": self.keepalives,
        }

    def _snapshot(self) -> _Snapshot:
        x, y, th = self._dec.odometer.pose()
        sip = self._dec.last_sip
        if sip is None:
            speed: tuple[int, int, int | None] = (0, 0, None)
        else:
            speed = (sip.left_vel_raw, sip.right_vel_raw, sip.rotvel_x10)
        return _Snapshot(self._dec.sip_count, x, y, th, bool(sip and sip.stalled), speed)

    def _next(self, after: int) -> _Snapshot:
        """Block until a SIP newer than number ``after`` arrives; raise on a fault."""
        limit = time.monotonic() + self.config.answer_timeout_s + 1.0
        with self._cond:
            while self._dec.sip_count <= after:
                if self.fault is not None:
                    raise self.fault
                left = limit - time.monotonic()
                if left <= 0:
                    raise RobotError(f"the robot on {self.url} stopped answering")
                self._cond.wait(left)
            if self.fault is not None:
                raise self.fault
            return self._snapshot()

    def _now(self) -> _Snapshot:
        with self._cond:
            return self._snapshot()

    # --- raw motion commands ---------------------------------------------------------------------
    def _limit_speed(self, mm_s: float) -> int:
        top = min(self.config.max_speed_mm_s, self.table.max_vel_mm_s)
        return int(round(max(-top, min(top, mm_s))))

    def _limit_turn(self, deg_s: float) -> int:
        top = min(self.config.max_turn_deg_s, self.table.max_rotvel_deg_s)
        return int(round(max(-top, min(top, deg_s))))

    def _cmd(self, cmd: int, arg: int | None, force: bool = False) -> None:
        """Send a motion command unless the same one is already in force."""
        if force or self._last_cmd.get(cmd, object()) != arg:
            self._send(cmd, arg)
            self._last_cmd[cmd] = arg

    def _forget_turn(self) -> None:
        """The next turn starts from the pose, not from the last turn's goal."""
        self._turn_goal = self._turn_angle = None

    def vel(self, mm_s: float) -> None:
        """VEL: translational velocity (mm/s, clipped to the model's and the config's limit)."""
        self._check()
        self._forget_turn()
        self._cmd(Command.VEL, self._limit_speed(mm_s), force=True)

    def rvel(self, deg_s: float) -> None:
        """RVEL: rotational velocity (deg/s, CCW positive)."""
        self._check()
        self._forget_turn()
        self._cmd(Command.RVEL, self._limit_turn(deg_s), force=True)

    def head(self, deg: float) -> None:
        """HEAD: turn to an absolute heading of the robot's own odometry (degrees)."""
        self._check()
        self._forget_turn()
        self._send(Command.HEAD, int(round(deg)) % 360)

    def dhead(self, deg: float) -> None:
        """DHEAD: turn by ``deg`` relative to the current heading setpoint."""
        self._check()
        self._forget_turn()
        self._send(Command.DHEAD, int(round(max(-180.0, min(180.0, deg)))))

    def move_mm(self, mm: float) -> None:
        """MOVE: the robot's own position-controlled move (P2 and later, the simulators)."""
        self._check()
        if not (self.table.has_move or self.mobilesim):
            raise RobotError(f"a {self.table.name} has no MOVE command; use move()")
        self._forget_turn()
        self._send(Command.MOVE, int(round(mm)))

    def enable_motors(self, on: bool = True) -> None:
        """ENABLE 1 / 0."""
        self._check()
        self._send(Command.ENABLE, 1 if on else 0)

    def sim_exit(self) -> None:
        """SIM_EXIT: ask MobileSim (or the emulator) to quit."""
        self._check()
        self._send(Command.SIM_EXIT, 0)

    def stop(self) -> None:
        """STOP at once (best effort: never raises); a move or turn running in another
        thread ends at its next SIP."""
        self._stop_gen += 1
        self._last_cmd.clear()
        self._forget_turn()
        try:
            self._send(Command.STOP)
        except RobotError as exc:
            log.warning("STOP not sent: %s", exc)

    # --- closed-loop motion ----------------------------------------------------------------------
    def move(self, distance_m: float) -> MoveResult:
        """Drive straight ``distance_m`` by odometry (VEL, heading held with RVEL)."""
        self._check()
        cfg = self.config
        start = self._now()
        ux, uy = math.cos(start.theta), math.sin(start.theta)
        self._forget_turn()

        def progress(s: _Snapshot) -> float:
            return ((s.x - start.x) * ux + (s.y - start.y) * uy) * 1000.0

        def hold(s: _Snapshot, lat: int, step: float) -> None:
            err = math.degrees(normalize_angle(start.theta - s.theta))
            rate = 0.5 * err / (step * (lat + 1))
            lim = cfg.heading_max_deg_s
            self._cmd(Command.RVEL, int(round(max(-lim, min(lim, rate)))))

        target = distance_m * 1000.0
        if abs(target) <= cfg.dist_tolerance_mm:
            return MoveResult(0.0, False)
        top = min(cfg.max_speed_mm_s, self.table.max_vel_mm_s)
        end, stalled = self._servo(
            start, target, progress, Command.VEL, self._limit_speed, top,
            cfg.min_speed_mm_s, cfg.dist_tolerance_mm, "mm", hold,
        )
        return MoveResult(progress(end) / 1000.0, stalled)

    def rotate(self, angle_rad: float) -> float:
        """Turn in place by ``angle_rad`` by odometry (RVEL); return the measured turn.

        Right after a turn by the same angle the goal is that turn's goal plus ``angle_rad``
        (when the robot is still within ``chain_turns_deg`` of it), so the steps of a
        full-turn scan add up to exactly a full turn. Any other turn is by ``angle_rad`` from
        the pose now: a caller that asks for the angle from its odometry to a heading (having
        seen where the last turn really ended) gets that heading, not the last turn's error
        again."""
        self._check()
        cfg = self.config
        start = self._now()
        goal = turn_goal(
            start.theta, angle_rad, self._turn_goal, self._turn_angle,
            math.radians(cfg.chain_turns_deg),
        )
        target = math.degrees(goal - start.theta)

        def progress(s: _Snapshot) -> float:
            return math.degrees(s.theta - start.theta)

        self._turn_goal, self._turn_angle = goal, angle_rad
        if abs(target) <= cfg.angle_tolerance_deg:
            return 0.0
        top = min(cfg.max_turn_deg_s, self.table.max_rotvel_deg_s)
        self._cmd(Command.VEL, 0)
        end, stalled = self._servo(
            start, target, progress, Command.RVEL, self._limit_turn, top,
            cfg.min_turn_deg_s, cfg.angle_tolerance_deg, "deg", None,
        )
        if stalled:
            self._forget_turn()
        return end.theta - start.theta

    def _servo(
        self,
        start: _Snapshot,
        target: float,
        progress: Callable[[_Snapshot], float],
        cmd: int,
        limit: Callable[[float], int],
        top: float,
        slowest: float,
        tol: float,
        unit: str,
        hold: Callable[[_Snapshot, int, float], None] | None,
    ) -> tuple[_Snapshot, bool]:
        """Drive ``progress`` to ``target`` with command ``cmd``, closed on the odometry.

        Each SIP the way left sets the next command: a fraction of it per SIP, smaller the
        longer the latency, so the delayed loop stays stable. At rest within ``tol`` of the
        target it is done; past it, it stops, and drives back from rest (a reversal never
        starts in motion, so a latency longer than measured cannot build up a swing, and
        the latency assumed grows). Returns the final snapshot and whether it stalled."""
        cfg = self.config
        gen = self._stop_gen
        tol_asked = tol
        budget = 3.0 * abs(target) / top + 8.0  # SIP-cycle seconds
        snap, prev = start, progress(start)
        sent = 0
        sent_at = start.count  # when the command in force was sent
        pending: list[tuple[int, int]] = []  # commands sent, not yet seen: (value, SIP count)
        heading_for = 0  # the sign of the last motion commanded
        overshot = False
        run: _Run | None = None
        last_count = start.count
        stall_run = idle_run = 0
        stalled = False
        self._last_cmd.clear()
        try:
            while True:
                snap = self._next(snap.count)
                done = progress(snap)
                moved = done - prev
                prev = done
                run = self._learn_step(run, snap, done, sent, sent_at, unit)
                # latency: the first SIP reporting a command sent (a value unlike the ones
                # before it); a SIP this loop did not see leaves the lag unknown
                if snap.count != last_count + 1:
                    pending.clear()
                for k, (value, at) in enumerate(pending):
                    if self._shows(snap, value, unit):
                        self._latency_samples.append(snap.count - at)
                        del pending[: k + 1]
                        break
                lat = self.latency_sips
                # a robot runs in real time; only a simulator may be run faster
                step = self._step_s(cfg.assumed_step_s if self.simulator else cfg.sip_period_s)
                remaining = target - done
                at_rest = moved == 0.0 and _still(snap)
                if self._stop_gen != gen:
                    log.info("%s stopped by stop() at %.1f of %.1f", unit, done, target)
                    break
                stall_run = stall_run + 1 if snap.stalled else 0
                idle_run = idle_run + 1 if (sent and abs(moved) < 1e-6) else 0
                if stall_run >= cfg.stall_sips or idle_run > cfg.no_progress_sips + lat:
                    log.info("stalled at %.1f %s of %.1f", done, unit, target)
                    stalled = True
                    break
                if (snap.count - start.count) * cfg.sip_period_s > budget:
                    log.warning("motion of %.1f %s timed out at %.1f", target, unit, done)
                    stalled = cmd == Command.VEL
                    break
                # the slowest command moves the robot this much in a SIP: the goal must be
                # wider than that, or pulses would step over it back and forth
                floor = min(slowest, max(1.0, 0.5 * tol / step))
                tol = max(tol_asked, 0.6 * floor * step)
                if at_rest and abs(remaining) <= tol and sent == 0:
                    break
                # proportional, per SIP: a gain of 1 / (latency + 2) stays stable (and close
                # to critically damped) for a latency up to twice the one assumed. Near the
                # goal the slowest command is sent as a pulse: one SIP, then wait at rest
                rate = abs(remaining) / (step * (lat + 2))
                passed = heading_for != 0 and remaining * heading_for < -tol
                if passed and not overshot:
                    overshot = True
                    self._latency_samples.append(min(cfg.max_latency_sips, lat + 1))
                if abs(remaining) <= tol or (rate < floor and sent != 0):
                    want = 0
                elif passed and not at_rest:
                    want = 0  # past the goal: stop, and come back from rest
                elif rate < floor and not at_rest:
                    want = 0  # a pulse still coasting
                else:
                    # no more than MAX_PER_SIP in one SIP: a SIP answered late (a loaded
                    # machine) then costs a little overshoot, not a swing
                    fastest = min(top, MAX_PER_SIP[unit] / step)
                    want = limit(math.copysign(min(fastest, max(floor, rate)), remaining))
                if want:
                    heading_for = 1 if want > 0 else -1
                    overshot = False
                if want != sent:
                    distinct = self._shows(snap, want, unit) is False
                    if distinct and all(not _alike(v, want, unit, self) for v, _ in pending):
                        pending.append((want, snap.count))
                        del pending[:-4]
                    sent, sent_at = want, snap.count
                last_count = snap.count
                self._cmd(cmd, want)
                if hold is not None:
                    hold(snap, lat, step)
            if stalled:
                self.stop()
            else:
                self._cmd(cmd, 0, force=True)
                if hold is not None:
                    self._cmd(Command.RVEL, 0, force=True)
            snap = self._settle(snap)
        except BaseException:
            self.stop()
            raise
        return snap, stalled

    def _learn_step(
        self, run: _Run | None, snap: _Snapshot, done: float, sent: int, sent_at: int,
        unit: str,
    ) -> _Run | None:
        """Learn the simulated seconds per SIP: over SIPs in a row, the motion they add up to
        over the sum of the velocities they report (each SIP's motion went at the velocity
        it reports: no quantisation builds up, as the total motion is exact), taken once it
        adds up to many odometry units. Where the robot reports no turn rate, a command in
        force long enough stands for it. Returns the run now under way."""
        conv = self._dec.vel_conv
        if unit == "mm":
            v: float | None = (snap.speed_raw[0] + snap.speed_raw[1]) * conv / 2.0
        elif snap.speed_raw[2] is not None:
            v = snap.speed_raw[2] / 10.0
        elif snap.count - sent_at > self.latency_sips + 1:
            v = float(sent)  # no turn rate on the wire: the command, long in force
        else:
            v = None
        if v is None or run is None or snap.count != run.count + 1:
            # a new run: the motion since the last SIP already went at this velocity
            return _Run(snap.count, done, 0.0) if v else None
        run.count = snap.count
        run.velocity_sum += v
        moved = done - run.done
        if abs(moved) >= MIN_SAMPLE[unit] and run.velocity_sum:
            sample = moved / run.velocity_sum
            if 0.01 <= sample <= 5.0:
                self._step_samples.append(sample)
            return _Run(snap.count, done, 0.0)
        return run

    def _shows(self, s: _Snapshot, value: int, unit: str) -> bool:
        """Whether the SIP reports the velocity ``value`` (command units). A robot that
        reports no turn rate shows a turn command by its wheels: still for 0, else turning
        that way."""
        if unit == "mm":
            return abs((s.speed_raw[0] + s.speed_raw[1]) * self._dec.vel_conv / 2.0 - value) <= 1.0
        if s.speed_raw[2] is not None:
            return abs(s.speed_raw[2] / 10.0 - value) <= 0.5
        if value == 0:
            return _still(s)
        diff = s.speed_raw[1] - s.speed_raw[0]
        return diff != 0 and (diff > 0) == (value > 0)

    def _settle(self, snap: _Snapshot) -> _Snapshot:
        """Wait (bounded, in SIPs) until both wheels are at rest."""
        end = snap.count + self.config.settle_sips
        while snap.count < end and not _still(snap):
            snap = self._next(snap.count)
        return snap

    # --- sensing ---------------------------------------------------------------------------------
    def sense(self) -> list[SonarReading]:
        """One reading per sonar, each newer than this call (waits for the firing cycle)."""
        self._check()
        start = self._now()
        first = self._dec.sip_count * self.config.sip_period_s
        end = start.count + max(1, round(self.config.sense_timeout_s / self.config.sip_period_s))
        snap = start
        while True:
            with self._cond:
                latest = [self._dec.latest.get(s.index) for s in self.sonars]
            if all(r is not None and r.time_s > first for r in latest):
                break
            if snap.count >= end:
                log.warning("not every sonar fired within %.1f s", self.config.sense_timeout_s)
                break
            snap = self._next(snap.count)
        return [
            SonarReading(s.index, r.range_m if r is not None and r.time_s > first else None,
                         self.clock_s)
            for s, r in zip(self.sonars, latest, strict=True)
        ]

    # --- closing ---------------------------------------------------------------------------------
    def close(self) -> None:
        """STOP, then CLOSE, then release the port (idempotent, never raises)."""
        if self._closed:
            return
        self._closed = True
        self._closing = True
        atexit.unregister(self.close)
        for cmd in (Command.STOP, Command.CLOSE):
            try:
                self._send(cmd)
            except RobotError as exc:
                log.info("%s not sent while closing: %s", cmd.name, exc)
                break
        self._shutdown_port()

    def _shutdown_port(self) -> None:
        self._stop_evt.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        # pyserial's socket port skips close() when shutdown() fails on a dropped link
        sock = getattr(self._port, "_socket", None)
        try:
            self._port.close()
        except Exception as exc:  # best effort: the port may be gone (termios errors too)
            log.debug("closing the port: %s", exc)
        if sock is not None:
            sock.close()

    def __repr__(self) -> str:
        return f"PioneerRobot({self.url!r}, {self.info.subclass or '?'})"


def turn_goal(
    heading: float, angle: float, last_goal: float | None, last_angle: float | None,
    chain_rad: float,
) -> float:
    """The unwrapped heading a turn by ``angle`` from ``heading`` aims at: the last turn's
    goal plus ``angle`` when that turn was by the same angle and the robot is still within
    ``chain_rad`` of its goal (the next step of a series, such as a full-turn scan, whose
    total then stays exact), else ``heading`` plus ``angle``."""
    if (
        last_goal is not None
        and last_angle is not None
        and math.isclose(angle, last_angle, rel_tol=1e-9, abs_tol=1e-12)
        and abs(heading - last_goal) <= chain_rad
    ):
        return last_goal + angle
    return heading + angle


@dataclass
class _Run:
    """SIPs in a row with known velocities: where the run began, its last SIP, the sum of the
    velocities reported after the first."""

    count: int
    done: float
    velocity_sum: float


def _alike(a: int, b: int, unit: str, robot: PioneerRobot) -> bool:
    """Whether two commands would look the same in a SIP (so a lag cannot tell them apart)."""
    if unit == "deg" and robot.last_sip is not None and robot.last_sip.rotvel_x10 is None:
        return (a > 0) == (b > 0) and (a == 0) == (b == 0)
    return abs(a - b) <= 1.5


def _still(s: _Snapshot) -> bool:
    """Whether the SIP reports both wheels (and the turn rate) at rest."""
    left, right, rot = s.speed_raw
    return abs(left) <= 1 and abs(right) <= 1 and not rot


__all__ = ["PioneerConfig", "PioneerRobot", "RobotInfo"]
