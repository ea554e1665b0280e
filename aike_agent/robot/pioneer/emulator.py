"""The robot's side of the Pioneer protocol, backed by ``SimRobot``: a stand-in Pioneer.

``PioneerEmulator`` syncs, opens and closes like PSOS / P2OS, sends a SIP every
``sip_period_s`` of simulated time in the model's units (15-bit wrapping X/Y, real sonar cones
from the simulator), obeys VEL, RVEL, HEAD, DHEAD, VEL2, ROTATE, MOVE (where the model has
it), STOP, ENABLE, SONAR, SETO, SETV, SETRV, SETA and SIM_EXIT, and stops the motors when its
watchdog sees no command for ``watchdog_s``. ``flavour="mobilesim"`` mimics MobileSim's
differences (plain mm/s wheel speeds, always type 0x32, the tail, every sonar in every SIP, a
watchdog that only warns).

It serves TCP on 127.0.0.1 and, optionally, a pseudo-terminal, from one thread. Simulated time
runs ``time_scale`` times faster than the wall clock so tests are quick. ``Faults`` injects
dropped bytes, corrupted checksums, garbage, stalled wheels and silence; ``disconnect()`` drops
every link. What the client commanded is recorded (``last_velocity``, ``stops``, ``commands``)
so tests can check that the motors were left stopped.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import math
import os
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass
from typing import Any

import numpy as np

from aike_agent.robot.base import (
    SonarSpec,
    normalize_angle,
)
from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.protocol import Command, ConversionTable
from aike_agent.robot.sim import SimRobot

log = logging.getLogger(__name__)

TRACK_MM = 330.0  # wheel separation used for the reported wheel speeds and VEL2
SUBSTEP_S = 0.025
HEAD_GAIN = 3.0  # 1/s, the robot's own heading controller


@dataclass
class Faults:
    """Faults to inject (change them at any time; the emulator reads them every SIP)."""

    drop_byte_p: float = 0.0  # each outgoing byte lost with this probability
    corrupt_p: float = 0.0  # each SIP sent with a wrong checksum with this probability
    garbage_p: float = 0.0  # random bytes sent before a SIP with this probability
    stall: bool = False  # wheels blocked: no motion, stall bits set while driven
    mute: bool = False  # send nothing at all (the robot stops answering)


@dataclass
class _Link:
    """One client connection (a TCP socket or the pty master) and its protocol state."""

    kind: str
    fd: int
    sock: socket.socket | None = None
    state: str = "sync0"  # sync0 -> sync1 -> sync2 -> ready -> open
    reader: p.PacketReader | None = None

    def __post_init__(self) -> None:
        self.reader = p.PacketReader()


class PioneerEmulator:
    """A simulated Pioneer that speaks the serial protocol (see the module docstring)."""

    def __init__(
        self,
        sim: SimRobot,
        model: str = "pion1m",
        flavour: str = "psos",
        time_scale: float = 1.0,
        sip_period_s: float = 0.1,
        watchdog_s: float = 2.0,
        sonars_per_sip: int | None = None,
        name: str | None = None,
        faults: Faults | None = None,
        seed: int = 0,
        raw_origin: tuple[int, int, int] = (0, 0, 0),
    ) -> None:
        table = p.table_for(model)
        if table is None:
            raise ValueError(f"unknown model {model!r} (use one of {', '.join(p.TABLES)})")
        if flavour not in ("psos", "mobilesim"):
            raise ValueError(f"unknown flavour {flavour!r} (use psos or mobilesim)")
        if not time_scale > 0:
            raise ValueError("time_scale must be positive")
        self.sim = sim
        self.model = model
        self.table: ConversionTable = table
        self.flavour = flavour
        self.mobilesim = flavour == "mobilesim"
        self.name = name or ("MobileSim" if self.mobilesim else "AIKE emulator")
        self.time_scale = float(time_scale)
        self.sip_period_s = sip_period_s
        self.watchdog_s = watchdog_s
        self.specs: tuple[SonarSpec, ...] = table.sonars
        nsonar = len(self.specs)
        self.sonars_per_sip = nsonar if self.mobilesim else (sonars_per_sip or -(-nsonar // 3))
        self.faults = faults or Faults()
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        # motion state, mm/s and deg/s
        self.motors_enabled = False
        self.sonar_on = True
        self._v = 0.0
        self._w = 0.0
        self._v_target = 0.0
        self._w_target = 0.0
        self._move_left_mm: float | None = None
        self._head_target: float | None = None  # raw heading, rad
        self._trans_accel = 500.0
        self._rot_accel = 300.0
        self._max_v = float(min(table.max_vel_mm_s, 400 if table is p.PIONEER1 else 750))
        self._max_w = float(min(table.max_rotvel_deg_s, 100 if table is p.PIONEER1 else 300))
        self.stalled = False
        # raw odometry: the robot's own frame, x forward at the start (or the last SETO)
        self._raw_origin = raw_origin
        self._odo_ref = sim.odometry()
        self._sonar_next = 0
        # records
        self.sim_time_s = 0.0
        self._last_cmd_time = 0.0
        self.last_velocity: tuple[float, float] = (0.0, 0.0)  # last VEL / RVEL commanded
        self.stops = 0
        self.watchdog_trips = 0
        self.closes = 0
        self.sips_sent = 0
        self.bad_commands = 0
        self.commands: collections.deque[tuple[float, int, int | bytes | None]] = collections.deque(
            maxlen=20000
        )
        self.exit_requested = threading.Event()
        # transport
        self._links: list[_Link] = []
        self._listener: socket.socket | None = None
        self._pty_master: int | None = None
        self._pty_slave: int | None = None
        self.pty_path: str | None = None
        self.tcp_port: int | None = None
        self.host = "127.0.0.1"
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._wake_r, self._wake_w = os.pipe()

    # --- serving -------------------------------------------------------------------------------
    def start(self, port: int | None = 0, host: str = "127.0.0.1", pty: bool = False) -> None:
        """Listen on TCP ``host:port`` (0: a free port; None: no TCP) and/or a pty; run."""
        if port is not None:
            lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                lst.bind((host, port))
            except OSError:
                lst.close()
                raise
            lst.listen(2)
            self._listener = lst
            self.host = host
            self.tcp_port = lst.getsockname()[1]
        if pty:
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._pty_master, self._pty_slave = master, slave
            self.pty_path = os.ttyname(slave)
            self._links.append(_Link("pty", master))
        self._thread = threading.Thread(target=self._serve, name="pioneer-emulator", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The pyserial URL of the TCP port."""
        if self.tcp_port is None:
            raise RuntimeError("the emulator is not serving TCP")
        return f"socket://{self.host}:{self.tcp_port}"

    def stop(self) -> None:
        """Stop serving and release every socket and the pty."""
        self._stop_evt.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            for link in list(self._links):
                self._drop_link(link)
            if self._listener is not None:
                self._listener.close()
                self._listener = None
            self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PioneerEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def disconnect(self) -> None:
        """Fault: drop every client link now (a pulled cable); TCP keeps listening."""
        with self._lock:
            for link in list(self._links):
                self._drop_link(link)
            self._close_pty()
            self._halt()

    def _close_pty(self) -> None:
        for fd in (self._pty_master, self._pty_slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._pty_master = self._pty_slave = None

    def _drop_link(self, link: _Link) -> None:
        if link in self._links:
            self._links.remove(link)
        if link.sock is not None:
            with contextlib.suppress(OSError):
                link.sock.close()
        elif link.fd == self._pty_master:
            self._close_pty()

    def _serve(self) -> None:
        period = self.sip_period_s / self.time_scale
        next_tick = time.monotonic() + period
        try:
            while not self._stop_evt.is_set() and not self.exit_requested.is_set():
                rlist: list[Any] = [self._wake_r]
                with self._lock:
                    if self._listener is not None:
                        rlist.append(self._listener)
                    rlist.extend(link.fd for link in self._links)
                timeout = max(0.0, next_tick - time.monotonic())
                try:
                    ready, _, _ = select.select(rlist, [], [], timeout)
                except (OSError, ValueError):
                    ready = []  # a link closed under us; the next loop rebuilds the list
                with self._lock:
                    for r in ready:
                        if r is self._listener:
                            self._accept()
                        elif r == self._wake_r:
                            with contextlib.suppress(OSError):
                                os.read(self._wake_r, 64)
                        else:
                            self._receive(r)
                    now = time.monotonic()
                    if now >= next_tick:
                        self._tick()
                        # never burst to catch up: the client gets at least half a period to
                        # answer each SIP, as on a real robot (simulated time slows instead)
                        next_tick = max(next_tick + period, now + 0.5 * period)
        except Exception:  # the emulator thread must never die silently
            log.exception("pioneer emulator failed")
            raise

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(1.0)
        self._links.append(_Link("tcp", sock.fileno(), sock))
        log.info("client connected over TCP")

    def _receive(self, fd: int) -> None:
        link = next((lk for lk in self._links if lk.fd == fd), None)
        if link is None:
            return
        try:
            data = link.sock.recv(4096) if link.sock is not None else os.read(fd, 4096)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return
        except OSError as exc:
            if exc.errno == errno.EIO and link.kind == "pty":
                return  # no client has the pty open right now
            data = b""
        if not data:
            if link.kind == "tcp":
                log.info("TCP client went away: stopping the motors")
                self._drop_link(link)
                self._halt()
            return
        assert link.reader is not None
        for payload in link.reader.feed(data):
            self._packet(link, payload)

    # --- the protocol --------------------------------------------------------------------------
    def _send(self, link: _Link, payload: bytes, sip: bool = False) -> None:
        f = self.faults
        if f.mute:
            return
        data = bytearray(p.frame(payload))
        if sip and f.corrupt_p and self._rng.random() < f.corrupt_p:
            data[-1] ^= 0x5A
        if sip and f.garbage_p and self._rng.random() < f.garbage_p:
            n = int(self._rng.integers(1, 24))
            data[0:0] = self._rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if f.drop_byte_p:
            keep = self._rng.random(len(data)) >= f.drop_byte_p
            data = bytearray(np.frombuffer(bytes(data), dtype=np.uint8)[keep].tobytes())
        try:
            if link.sock is not None:
                link.sock.sendall(data)
            else:
                os.write(link.fd, data)
        except (BlockingIOError, TimeoutError):
            pass  # nobody reads the line: the bytes are lost, as on a serial cable
        except OSError as exc:
            if link.kind == "tcp":
                log.info("TCP client lost (%s): stopping the motors", exc)
                self._drop_link(link)
                self._halt()

    def _packet(self, link: _Link, payload: bytes) -> None:
        try:
            cmd, arg = p.decode_command(payload)
        except p.ProtocolError as exc:
            self.bad_commands += 1
            log.debug("bad command: %s", exc)
            return
        self.commands.append((self.sim_time_s, cmd, arg))
        if link.state != "open":
            if cmd == 0:
                self._send(link, b"\x00")
                link.state = "sync1"
            elif cmd == 1 and link.state == "sync1":
                self._send(link, b"\x01")
                link.state = "sync2"
            elif cmd == 2 and link.state == "sync2":
                self._send(link, p.encode_sync2(self.name, "Pioneer", self.model))
                link.state = "ready"
            elif cmd == 1 and link.state == "ready":
                link.state = "open"
                self._last_cmd_time = self.sim_time_s
                log.info("client opened the connection")
            return
        self._last_cmd_time = self.sim_time_s
        self._command(link, cmd, arg)

    def _command(self, link: _Link, cmd: int, arg: int | bytes | None) -> None:
        """Act on one command from an open client."""
        iarg = arg if isinstance(arg, int) else 0
        if cmd == Command.CLOSE:
            link.state = "sync0"
            self.closes += 1
            self._halt()
        elif cmd == Command.ENABLE:
            self.motors_enabled = bool(iarg)
            if not self.motors_enabled:
                self._v = self._w = 0.0
        elif cmd == Command.SONAR:
            self.sonar_on = bool(iarg)
        elif cmd in (Command.STOP, Command.ESTOP):
            self.stops += 1
            self._halt()
        elif cmd == Command.VEL:
            self._move_left_mm = None
            self._v_target = self._clip_v(iarg)
            self.last_velocity = (self._v_target, self.last_velocity[1])
        elif cmd in (Command.RVEL, Command.ROTATE):
            self._head_target = None
            self._w_target = self._clip_w(iarg)
            self.last_velocity = (self.last_velocity[0], self._w_target)
        elif cmd == Command.HEAD:
            self._head_target = math.radians(iarg)
            self.last_velocity = (self.last_velocity[0], math.nan)
        elif cmd == Command.DHEAD:
            base = self._head_target if self._head_target is not None else self._raw_pose()[2]
            self._head_target = base + math.radians(iarg)
            self.last_velocity = (self.last_velocity[0], math.nan)
        elif cmd == Command.VEL2:
            left, right = p.decode_vel2(iarg)
            lv, rv = left * self.table.vel2_div, right * self.table.vel2_div
            self._move_left_mm = None
            self._head_target = None
            self._v_target = self._clip_v((lv + rv) / 2.0)
            self._w_target = self._clip_w(math.degrees((rv - lv) / TRACK_MM))
            self.last_velocity = (self._v_target, self._w_target)
        elif cmd == Command.MOVE:
            if not (self.table.has_move or self.mobilesim):
                log.warning("MOVE ignored: a %s has no MOVE command", self.table.name)
                return
            self._move_left_mm = float(iarg)
            self.last_velocity = (math.nan, self.last_velocity[1])
        elif cmd == Command.SETO:
            self._odo_ref = self.sim.odometry()
            self._raw_origin = (0, 0, 0)
        elif cmd == Command.SETV and iarg > 0:
            self._max_v = float(min(iarg, self.table.max_vel_mm_s))
        elif cmd == Command.SETRV and iarg > 0:
            self._max_w = float(min(iarg, self.table.max_rotvel_deg_s))
        elif cmd == Command.SETA and iarg > 0 and (self.table.has_move or self.mobilesim):
            self._trans_accel = float(iarg)
        elif cmd == Command.SIM_EXIT:
            log.info("SIM_EXIT received")
            self._halt()
            self.exit_requested.set()
        # PULSE, OPEN, SAY, POLLING, CONFIG, BUMPSTALL, HOSTBAUD: nothing to simulate

    def _clip_v(self, v: float) -> float:
        return max(-self._max_v, min(self._max_v, float(v)))

    def _clip_w(self, w: float) -> float:
        return max(-self._max_w, min(self._max_w, float(w)))

    def _halt(self) -> None:
        """Stop every motion at once."""
        self._v = self._w = self._v_target = self._w_target = 0.0
        self._move_left_mm = None
        self._head_target = None

    # --- simulation ----------------------------------------------------------------------------
    @property
    def motors_running(self) -> bool:
        """Whether the wheels turn or are commanded to (the thing tests must see False)."""
        with self._lock:
            commanded = (
                self._v_target != 0.0
                or self._w_target != 0.0
                or self._move_left_mm is not None
                or self._head_target is not None
            )
            return self._v != 0.0 or self._w != 0.0 or (commanded and self.motors_enabled)

    def _raw_pose(self) -> tuple[float, float, float]:
        """The robot's own odometry (mm, mm, rad) since the start or the last SETO: the
        heading starts at the raw origin's heading, and positions integrate along it."""
        o, ref = self.sim.odometry(), self._odo_ref
        th0 = self._raw_origin[2] * self.table.angle_conv
        dx, dy = (o.x - ref.x) * 1000.0, (o.y - ref.y) * 1000.0
        rot = th0 - ref.theta
        c, s = math.cos(rot), math.sin(rot)
        return c * dx - s * dy, s * dx + c * dy, th0 + o.theta - ref.theta

    def _tick(self) -> None:
        """Advance one SIP period of simulated time and send a SIP to every open link."""
        dt_total = self.sip_period_s
        n = max(1, round(dt_total / SUBSTEP_S))
        dt = dt_total / n
        stalled = False
        for _ in range(n):
            self.sim_time_s += dt
            self._watchdog()
            self._control(dt)
            if self._v == 0.0 and self._w == 0.0:
                continue
            if self.faults.stall:
                stalled = True
                self._v = self._w = 0.0
                continue
            blocked = self.sim.step(self._v / 1000.0, math.radians(self._w), dt)
            if blocked:
                stalled = True
                self._v = 0.0
            if self._move_left_mm is not None:
                step = 0.0 if blocked else self._v * dt
                self._move_left_mm -= step
        self.stalled = stalled
        open_links = [lk for lk in self._links if lk.state == "open"]
        if open_links:
            payload = self._sip()
            self.sips_sent += 1
            for link in open_links:
                self._send(link, payload, sip=True)

    def _watchdog(self) -> None:
        if self.sim_time_s - self._last_cmd_time <= self.watchdog_s:
            return
        if self.motors_running:
            if self.mobilesim:
                log.warning(
                    "watchdog: no command for %.1f s (MobileSim only warns)", self.watchdog_s
                )
                self._last_cmd_time = self.sim_time_s
                return
            log.warning("watchdog: no command for %.1f s: motors stopped", self.watchdog_s)
            self.watchdog_trips += 1
            self._halt()

    def _control(self, dt: float) -> None:
        """The robot's own velocity, MOVE and heading controllers, with acceleration limits."""
        if not self.motors_enabled:
            self._v = self._w = 0.0
            return
        v_target = self._v_target
        if self._move_left_mm is not None:
            left = self._move_left_mm
            if abs(left) < 2.0:
                self._move_left_mm = None
                v_target = self._v_target = 0.0
            else:
                v_target = math.copysign(
                    min(self._max_v, math.sqrt(2.0 * self._trans_accel * abs(left))), left
                )
        w_target = self._w_target
        if self._head_target is not None:
            err = normalize_angle(self._head_target - self._raw_pose()[2])
            w_target = self._clip_w(math.degrees(err) * HEAD_GAIN)
            if abs(math.degrees(err)) < 0.5:
                w_target = 0.0
        self._v = _approach(self._v, v_target, self._trans_accel * dt)
        self._w = _approach(self._w, w_target, self._rot_accel * dt)

    def _sonar_ranges(self) -> list[float | None]:
        return self.sim.sonar_ranges(self.specs)

    def _sip(self) -> bytes:
        t = self.table
        x_mm, y_mm, th = self._raw_pose()
        ox, oy, _ = self._raw_origin
        x_raw = (round(x_mm / t.dist_conv) + ox) & 0x7FFF
        y_raw = (round(y_mm / t.dist_conv) + oy) & 0x7FFF
        half = t.angle_units // 2
        th_raw = (round(th / t.angle_conv) + half) % t.angle_units - half
        w_rad = math.radians(self._w)
        left = self._v - w_rad * TRACK_MM / 2.0
        right = self._v + w_rad * TRACK_MM / 2.0
        vconv = 1.0 if self.mobilesim else t.vel_conv
        readings: list[tuple[int, int]] = []
        if self.sonar_on:
            ranges = self._sonar_ranges()
            nsonar = len(self.specs)
            k = min(self.sonars_per_sip, nsonar)
            idxs = [(self._sonar_next + j) % nsonar for j in range(k)]
            self._sonar_next = (self._sonar_next + k) % nsonar
            if self.mobilesim:
                idxs = list(range(nsonar))
            for i in idxs:
                r = ranges[i]
                mm = p.NO_ECHO_MM if r is None else r * 1000.0
                readings.append((i, round(mm / t.range_conv)))
        moving = self._v != 0.0 or self._w != 0.0
        tail = self.mobilesim or t is not p.PIONEER1
        flags = 0 if t is p.PIONEER1 else int(self.motors_enabled)
        control = 0
        if self._head_target is not None:
            control = round(self._head_target / t.angle_conv) % t.angle_units
        sip = p.SIP(
            type=p.SIP_STOPPED if (self.mobilesim or not moving) else p.SIP_MOVING,
            x_raw=x_raw,
            y_raw=y_raw,
            th_raw=th_raw,
            left_vel_raw=round(left / vconv),
            right_vel_raw=round(right / vconv),
            battery_dv=130,
            stall_bumpers=0x0101 if self.stalled else 0,
            control=control,
            flags=flags,
            sonars=tuple(readings),
            battery_x10=130 if tail else None,
            charge_state=0 if tail else None,
            rotvel_x10=round(self._w * 10) if tail else None,
            fault_flags=0 if tail else None,
        )
        return sip.encode()


def _approach(value: float, target: float, step: float) -> float:
    if value < target:
        return min(target, value + step)
    return max(target, value - step)


__all__ = ["Faults", "PioneerEmulator"]
