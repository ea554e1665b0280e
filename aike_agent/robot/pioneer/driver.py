"""``PioneerRobot``: the ``Robot`` interface over the Pioneer serial protocol (pyserial).

One background thread reads the port: it deframes packets (dropping and counting garbage),
parses SIPs into odometry, the latest reading per sonar and the stall bits, and sends a PULSE
whenever nothing was sent for ``keepalive_s`` so the robot's ~2 s watchdog never fires while we
are alive. If no SIP arrives for ``answer_timeout_s`` (or the port fails) the thread sends STOP,
records a ``RobotError`` and every waiting or later call raises it.

Time: ``clock_s`` is *robot* time, counted in SIP cycles (``sip_period_s`` each, 100 ms on
every Pioneer and MobileSim). Motion timeouts are in robot time, so an emulator running faster
than real time keeps them meaningful; the dead-robot timeout is wall time.

Frames: odometry starts at (0, 0) facing ``start_heading_rad`` (pi/2, north, as ``SimRobot``),
whatever the robot's own counters say; see ``protocol.Odometer``.
"""

from __future__ import annotations

import atexit
import collections
import logging
import math
import threading
import time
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
from aike_agent.robot.pioneer.protocol import Command, ConversionTable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PioneerConfig:
    """Driver settings; the defaults suit a Pioneer 1 at 9600 baud and MobileSim."""

    baudrate: int = 9600
    start_heading_rad: float = math.pi / 2
    model: str | None = None  # force a conversion table (subclass name) instead of SYNC2's
    sync_timeout_s: float = 1.0  # wall, per SYNC step
    sync_tries: int = 4
    drain_s: float = 0.3
    read_timeout_s: float = 0.05
    sip_period_s: float = 0.1  # robot seconds per SIP
    keepalive_s: float = 0.5  # robot or wall seconds without a command before a PULSE
    answer_timeout_s: float = 2.0  # wall seconds without a SIP before the robot is dead
    max_speed_mm_s: float = 300.0  # clipped to the model's maximum
    max_turn_deg_s: float = 60.0
    min_speed_mm_s: float = 40.0
    min_turn_deg_s: float = 6.0
    move_gain: float = 2.0  # 1/s: commanded speed per remaining distance
    turn_gain: float = 2.5  # 1/s
    # the speed profile leaves room to brake at this rate even after this long without a
    # SIP (a garbled packet or two), so a lost SIP does not carry the robot past the goal
    decel_mm_s2: float = 300.0
    decel_deg_s2: float = 200.0
    blind_s: float = 0.2
    heading_gain: float = 1.5  # deg/s per degree of heading error while driving
    dist_tolerance_mm: float = 5.0
    angle_tolerance_deg: float = 1.0
    stall_sips: int = 2  # consecutive SIPs with a stall bit before we call it a stall
    no_progress_s: float = 1.5  # robot seconds commanded but not moving: a stall
    settle_s: float = 1.0  # robot seconds allowed to come to rest after a motion
    sense_timeout_s: float = 3.0  # robot seconds to wait for every sonar to fire


@dataclass(frozen=True)
class RobotInfo:
    """What SYNC2 said about the robot."""

    name: str
    robot_class: str
    subclass: str


@dataclass(frozen=True)
class _Snapshot:
    count: int
    clock_s: float
    x: float
    y: float
    theta: float  # unwrapped
    stalled: bool
    left_mm_s: float
    right_mm_s: float


class PioneerRobot(Robot):
    """A Pioneer (PSOS / P2OS / ARCOS, or MobileSim) driven over a serial port or TCP."""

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
        self.table: ConversionTable = p.PIONEER1
        self.mobilesim = False
        self._vel_conv = self.table.vel_conv
        self._odo = p.Odometer(self.table, self.config.start_heading_rad)
        self._latest: dict[int, SonarReading] = {}
        self._sip_count = 0
        self._last_sip: p.SIP | None = None
        self._last_sip_wall = time.monotonic()
        self._last_tx_wall = time.monotonic()
        self._last_tx_clock = 0.0
        self.bad_sips = 0
        self.unknown_packets = 0
        self.keepalives = 0
        self._last_cmd: dict[int, int | None] = {}
        self._stop_gen = 0  # bumped by stop(): an ongoing move or turn gives up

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
            while self._sip_count < 2 and self.fault is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
        if self.fault is not None:
            raise self.fault
        if self._sip_count == 0:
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
        forced = self.config.model
        table = p.table_for(forced or sub)
        if table is None:
            guess = p.PIONEER1 if sub.lower().startswith(("pion", "psos")) else p.P3DX
            log.warning("unknown robot subclass %r: using the %s table", sub, guess.name)
            table = guess
        self.table = table
        self.mobilesim = name.strip().lower() == "mobilesim"
        # MobileSim reports wheel velocities in plain mm/s (pioneer-protocol.md)
        self._vel_conv = 1.0 if self.mobilesim else table.vel_conv
        self._odo = p.Odometer(table, self.config.start_heading_rad)
        self.sonars = table.sonars
        self.radius_m = table.radius_m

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
                if self._sip_count == 0:
                    self._fail(f"{self.url}: synced, but the robot sent no SIP after OPEN")
                else:
                    self._fail(
                        f"the robot on {self.url} stopped answering "
                        f"(no SIP for {cfg.answer_timeout_s:.1f} s); motion stopped"
                    )
                return
            if (
                now - self._last_tx_wall >= cfg.keepalive_s
                or self.clock_s - self._last_tx_clock >= cfg.keepalive_s
            ):
                try:
                    self._send(Command.PULSE)
                    self.keepalives += 1
                except RobotError as exc:
                    self._fail(str(exc))
                    return

    def _handle(self, payload: bytes, now: float) -> None:
        kind = payload[0]
        if kind not in p.SIP_TYPES:
            if kind not in (0, 1, 2, p.CONFIG_PACKET):
                self.unknown_packets += 1
            return
        try:
            sip = p.parse_sip(payload)
        except p.ProtocolError as exc:
            self.bad_sips += 1
            log.debug("dropped a SIP: %s", exc)
            return
        # within one unit of the maximum is "no echo" (5000 mm is not a whole number of units)
        max_mm = min(p.NO_ECHO_MM, self.max_range_m * 1000.0) - self.table.range_conv
        with self._cond:
            self._sip_count += 1
            clock = self._sip_count * self.config.sip_period_s
            self._odo.update(sip.x_raw, sip.y_raw, sip.th_raw)
            nsonar = len(self.sonars)
            for idx, raw in sip.sonars:
                if idx >= nsonar:
                    continue
                mm = raw * self.table.range_conv
                rng = None if mm >= max_mm else mm / 1000.0
                self._latest[idx] = SonarReading(idx, rng, clock)
            self._last_sip = sip
            self._last_sip_wall = now
            self._cond.notify_all()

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
            self._last_tx_clock = self.clock_s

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
        """Robot seconds since connect: SIP cycles times ``sip_period_s``."""
        return self._sip_count * self.config.sip_period_s

    def odometry(self) -> Pose:
        """The latest dead-reckoned pose (still readable after a fault or close)."""
        with self._cond:
            x, y, th = self._odo.pose()
        return Pose(x, y, normalize_angle(th))

    @property
    def last_sip(self) -> p.SIP | None:
        """The latest SIP, raw."""
        return self._last_sip

    @property
    def battery_v(self) -> float | None:
        """Battery voltage from the latest SIP (None before the first)."""
        sip = self._last_sip
        return None if sip is None else sip.battery_v

    @property
    def stalled(self) -> bool:
        """Whether the latest SIP reports a stalled wheel."""
        sip = self._last_sip
        return bool(sip and sip.stalled)

    @property
    def motors_enabled(self) -> bool | None:
        """FLAGS bit 0 on P2 and later; None on a Pioneer 1 (its FLAGS word is the PTU)."""
        sip = self._last_sip
        if sip is None or self.table is p.PIONEER1:
            return None
        return bool(sip.flags & 0x01)

    def wheel_velocities_mm_s(self) -> tuple[float, float]:
        """(left, right) wheel velocities from the latest SIP."""
        sip = self._last_sip
        if sip is None:
            return 0.0, 0.0
        return sip.left_vel_raw * self._vel_conv, sip.right_vel_raw * self._vel_conv

    def latest_sonar(self) -> list[SonarReading | None]:
        """The latest reading of each sonar with its robot time (None: never fired yet)."""
        with self._cond:
            return [self._latest.get(s.index) for s in self.sonars]

    @property
    def stats(self) -> dict[str, int]:
        """Counters of what arrived and what was dropped while resynchronising."""
        r = self._reader.stats
        return {
            "packets": r.packets, "sips": self._sip_count, "garbage_bytes": r.garbage_bytes,
            "bad_count": r.bad_count, "bad_checksum": r.bad_checksum, "truncated": r.truncated,
            "bad_sips": self.bad_sips,
            "unknown_packets": self.unknown_packets, "keepalives": self.keepalives,
        }

    def _snapshot(self) -> _Snapshot:
        x, y, th = self._odo.pose()
        sip = self._last_sip
        lv, rv = self.wheel_velocities_mm_s()
        return _Snapshot(
            self._sip_count, self.clock_s, x, y, th, bool(sip and sip.stalled), lv, rv
        )

    def _next(self, after: int) -> _Snapshot:
        """Block until a SIP newer than number ``after`` arrives; raise on a fault."""
        limit = time.monotonic() + self.config.answer_timeout_s + 1.0
        with self._cond:
            while self._sip_count <= after:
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

    def vel(self, mm_s: float) -> None:
        """VEL: translational velocity (mm/s, clipped to the model's and the config's limit)."""
        self._check()
        self._cmd(Command.VEL, self._limit_speed(mm_s), force=True)

    def rvel(self, deg_s: float) -> None:
        """RVEL: rotational velocity (deg/s, CCW positive)."""
        self._check()
        self._cmd(Command.RVEL, self._limit_turn(deg_s), force=True)

    def head(self, deg: float) -> None:
        """HEAD: turn to an absolute heading of the robot's own odometry (degrees)."""
        self._check()
        self._send(Command.HEAD, int(round(deg)) % 360)

    def dhead(self, deg: float) -> None:
        """DHEAD: turn by ``deg`` relative to the current heading setpoint."""
        self._check()
        self._send(Command.DHEAD, int(round(max(-180.0, min(180.0, deg)))))

    def move_mm(self, mm: float) -> None:
        """MOVE: the robot's own position-controlled move (P2 and later, MobileSim)."""
        self._check()
        if not self.table.has_move:
            raise RobotError(f"a {self.table.name} has no MOVE command; use move()")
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
        try:
            self._send(Command.STOP)
        except RobotError as exc:
            log.warning("STOP not sent: %s", exc)

    # --- closed-loop motion ----------------------------------------------------------------------
    def move(self, distance_m: float) -> MoveResult:
        """Drive straight ``distance_m`` by odometry (VEL, heading held with RVEL)."""
        self._check()
        cfg = self.config
        target = distance_m * 1000.0
        start = self._now()
        ux, uy = math.cos(start.theta), math.sin(start.theta)

        def progress(s: _Snapshot) -> float:
            return ((s.x - start.x) * ux + (s.y - start.y) * uy) * 1000.0

        if abs(target) <= cfg.dist_tolerance_mm:
            return MoveResult(0.0, False)
        sign = 1.0 if target > 0 else -1.0
        top = min(cfg.max_speed_mm_s, self.table.max_vel_mm_s)
        budget = abs(target) / top * 2.0 + 3.0
        stalled = False
        stall_run = 0
        mark_clock, mark_progress = start.clock_s, 0.0
        snap = start
        gen = self._stop_gen
        try:
            self._last_cmd.clear()
            while True:
                snap = self._next(snap.count)
                done = progress(snap)
                remaining = target - done
                if remaining * sign <= cfg.dist_tolerance_mm:
                    break
                if self._stop_gen != gen:
                    log.info("move stopped by stop() after %.0f mm of %.0f", done, target)
                    break
                stall_run = stall_run + 1 if snap.stalled else 0
                if stall_run >= cfg.stall_sips:
                    log.info("stalled after %.0f mm of %.0f", done, target)
                    stalled = True
                    break
                if abs(done - mark_progress) > 10.0:
                    mark_clock, mark_progress = snap.clock_s, done
                elif snap.clock_s - mark_clock > cfg.no_progress_s:
                    log.info("no progress after %.0f mm of %.0f: a stall", done, target)
                    stalled = True
                    break
                if snap.clock_s - start.clock_s > budget:
                    log.warning("move of %.0f mm timed out at %.0f mm", target, done)
                    stalled = True
                    break
                speed = _profile(abs(remaining), top, cfg.move_gain, cfg.decel_mm_s2,
                                 cfg.blind_s, cfg.min_speed_mm_s)
                err = math.degrees(normalize_angle(start.theta - snap.theta))
                self._cmd(Command.VEL, self._limit_speed(sign * speed))
                self._cmd(Command.RVEL, int(round(max(-10.0, min(10.0, cfg.heading_gain * err)))))
            if stalled:
                self.stop()
            else:
                self._cmd(Command.VEL, 0, force=True)
                self._cmd(Command.RVEL, 0, force=True)
            snap = self._settle(snap)
        except BaseException:
            self.stop()
            raise
        return MoveResult(progress(snap) / 1000.0, stalled)

    def rotate(self, angle_rad: float) -> float:
        """Turn in place by ``angle_rad`` by odometry (RVEL); return the measured turn."""
        self._check()
        cfg = self.config
        start = self._now()
        target = math.degrees(angle_rad)
        if abs(target) <= cfg.angle_tolerance_deg:
            return 0.0
        sign = 1.0 if target > 0 else -1.0
        top = min(cfg.max_turn_deg_s, self.table.max_rotvel_deg_s)
        budget = abs(target) / top * 2.0 + 3.0
        snap = start
        stall_run = 0
        gen = self._stop_gen
        try:
            self._last_cmd.clear()
            self._cmd(Command.VEL, 0)
            while True:
                snap = self._next(snap.count)
                turned = math.degrees(snap.theta - start.theta)
                remaining = target - turned
                if remaining * sign <= cfg.angle_tolerance_deg:
                    break
                if self._stop_gen != gen:
                    log.info("turn stopped by stop() after %.1f deg of %.1f", turned, target)
                    break
                stall_run = stall_run + 1 if snap.stalled else 0
                if stall_run >= cfg.stall_sips:
                    log.info("stalled while turning, after %.1f deg of %.1f", turned, target)
                    self.stop()
                    break
                if snap.clock_s - start.clock_s > budget:
                    log.warning("turn of %.1f deg timed out at %.1f deg", target, turned)
                    self.stop()
                    break
                rate = _profile(abs(remaining), top, cfg.turn_gain, cfg.decel_deg_s2,
                                cfg.blind_s, cfg.min_turn_deg_s)
                self._cmd(Command.RVEL, self._limit_turn(sign * rate))
            self._cmd(Command.RVEL, 0, force=True)
            snap = self._settle(snap)
        except BaseException:
            self.stop()
            raise
        return snap.theta - start.theta

    def _settle(self, snap: _Snapshot) -> _Snapshot:
        """Wait (bounded, robot time) until both wheels are at rest."""
        end = snap.clock_s + self.config.settle_s
        while snap.clock_s < end:
            if abs(snap.left_mm_s) < 5.0 and abs(snap.right_mm_s) < 5.0:
                break
            snap = self._next(snap.count)
        return snap

    # --- sensing ---------------------------------------------------------------------------------
    def sense(self) -> list[SonarReading]:
        """One reading per sonar, each newer than this call (waits for the firing cycle)."""
        self._check()
        start = self._now()
        end = start.clock_s + self.config.sense_timeout_s
        snap = start
        while True:
            with self._cond:
                latest = [self._latest.get(s.index) for s in self.sonars]
            if all(r is not None and r.time_s > start.clock_s for r in latest):
                break
            if snap.clock_s >= end:
                log.warning("not every sonar fired within %.1f s", self.config.sense_timeout_s)
                break
            snap = self._next(snap.count)
        return [
            r if r is not None else SonarReading(s.index, None, start.clock_s)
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


def _profile(
    remaining: float, top: float, gain: float, decel: float, blind_s: float, floor: float
) -> float:
    """Speed toward a goal ``remaining`` away: proportional, capped at ``top``, and slow enough
    that coasting ``blind_s`` then braking at ``decel`` still stops short of the goal."""
    braking = decel * (math.sqrt(blind_s * blind_s + 2.0 * remaining / decel) - blind_s)
    return max(floor, min(top, gain * remaining, braking))


__all__ = ["PioneerConfig", "PioneerRobot", "RobotInfo"]
