"""The robot's side of the Pioneer protocol, backed by ``SimRobot``: a stand-in Pioneer.

``PioneerEmulator`` syncs, opens and closes like PSOS / P2OS, sends a SIP every
``sip_period_s`` of simulated time in the model's units (15-bit wrapping X/Y, real sonar cones
from the simulator), obeys VEL, RVEL, HEAD, DHEAD, VEL2, ROTATE, MOVE (where the model has
it), STOP, ENABLE, SONAR, SETO, SETV, SETRV, SETA and SIM_EXIT, and stops the motors when its
watchdog sees no command for ``watchdog_s``. ``flavour="mobilesim"`` mimics MobileSim's
differences (plain mm/s wheel speeds, always type 0x32, the tail, every sonar in every SIP, a
watchdog that only warns).

``flavour="amrisim"`` reproduces what the recordings of AMRISim (MobileSim's open-source
continuation, ``../shared/reference/amrisim``) show, on top of MobileSim's differences: the
name "AMRISim"; SYNC echoes and the first SIP an update late; a command showing in the 3rd SIP
after it at real time (``latency_ticks``); no acceleration ramps; HEAD/DHEAD at 1/s capped at
74 deg/s, MOVE at 1.1/s capped at 400 mm/s; CONTROL 0, FLAGS 0x1F, digital I/O 255 and four
more tail bytes; sonar as one ray along each sonar's axis (side sonars at +-130 mm), "no echo"
exactly 3500 mm; the first SIP after SONAR 1 claiming its sonars but carrying none; CONFIG
answered, SIM_STAT 2 giving a SIMSTAT packet (the true pose) before every SIP; CLOSE closing
the TCP connection. Run faster (``time_scale``), it sends SIPs at the same wall rate
(``sip_wall_s``, 0.1 s) and each SIP covers more simulated time, as AMRISim does.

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
from collections.abc import Callable
from dataclasses import dataclass, field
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
FLAVOURS = ("psos", "mobilesim", "amrisim")

# AMRISim, as recorded (../shared/reference/amrisim/README.md)
AMRISIM_TRACK_MM = 600.0  # a turn shows as +-(omega x 300 mm) on the wheels
AMRISIM_HEAD_GAIN = 1.0  # 1/s
AMRISIM_HEAD_MAX = 74.0  # deg/s
AMRISIM_MOVE_GAIN = 1.1  # 1/s
AMRISIM_MOVE_MAX = 400.0  # mm/s
AMRISIM_LATENCY_S = 0.25  # simulated seconds until a command shows, at real time
AMRISIM_TAIL_EXTRA = b"\x00\x00\x81\x00"
RAY_STEP_M = 0.005
# what AMRISim acts on at once (SONAR and ENABLE show in the next SIP, CLOSE ends the link)
_UNDELAYED = frozenset({Command.CLOSE, Command.SIM_EXIT, Command.SONAR, Command.ENABLE,
                        Command.CONFIG, Command.SIM_STAT, Command.PULSE})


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
    outbox: list[bytes] = field(default_factory=list)  # sent at the next update (AMRISim)
    first_sip_tick: int = 0  # no SIP before this update (AMRISim: about 0.2 s after OPEN)
    simstat: bool = False  # SIM_STAT 2: a SIMSTAT packet before every SIP
    inbox: bytearray = field(default_factory=bytearray)  # what a memory link was sent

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
        sip_wall_s: float | None = None,
        latency_ticks: int | None = None,
    ) -> None:
        table = p.table_for(model)
        if table is None:
            raise ValueError(f"unknown model {model!r} (use one of {', '.join(p.TABLES)})")
        if flavour not in FLAVOURS:
            raise ValueError(f"unknown flavour {flavour!r} (use one of {', '.join(FLAVOURS)})")
        if not time_scale > 0:
            raise ValueError("time_scale must be positive")
        if sip_wall_s is not None and not sip_wall_s > 0:
            raise ValueError("sip_wall_s must be positive")
        self.sim = sim
        self.model = model
        self.table: ConversionTable = table
        self.flavour = flavour
        self.amrisim = flavour == "amrisim"
        self.mobilesim = flavour != "psos"  # what the vendor's two simulators share
        default_name = {"psos": "AIKE emulator", "mobilesim": "MobileSim", "amrisim": "AMRISim"}
        self.name = name or default_name[flavour]
        self.time_scale = float(time_scale)
        # simulated seconds per SIP, and wall seconds between SIPs
        if self.amrisim:
            self.sip_wall_s = sip_period_s if sip_wall_s is None else float(sip_wall_s)
            self.sip_period_s = self.sip_wall_s * self.time_scale
        else:
            self.sip_period_s = sip_period_s
            self.sip_wall_s = sip_period_s / self.time_scale if sip_wall_s is None else sip_wall_s
        if latency_ticks is None:
            latency_ticks = (
                max(1, math.ceil(AMRISIM_LATENCY_S / self.sip_period_s - 1e-9))
                if self.amrisim else 0
            )
        self.latency_ticks = latency_ticks
        self.watchdog_s = watchdog_s
        amrisim_p1 = self.amrisim and table is p.PIONEER1
        self.specs: tuple[SonarSpec, ...] = p.AMRISIM_PION1_SONARS if amrisim_p1 else table.sonars
        self.no_echo_mm = p.AMRISIM_PION1_NO_ECHO_MM if amrisim_p1 else p.NO_ECHO_MM
        self.ticks = 0
        self._queue: collections.deque[tuple[int, _Link, int, int | bytes | None]] = (
            collections.deque()
        )
        self._sonar_restarted = False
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
        period = self.sip_wall_s
        next_tick = time.monotonic() + period
        try:
            while not self._stop_evt.is_set() and not self.exit_requested.is_set():
                rlist: list[Any] = [self._wake_r]
                with self._lock:
                    if self._listener is not None:
                        rlist.append(self._listener)
                    rlist.extend(link.fd for link in self._links if link.kind != "memory")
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

    # --- a stepped clock: no thread, no socket -----------------------------------------------
    def connect_memory(self) -> _Link:
        """A client link in memory, for a stepped run: ``feed`` it the client's bytes,
        ``step`` the simulation one SIP at a time, and ``take`` what the robot sent. Simulated
        time then moves only when told, so a test needs no wall clock."""
        link = _Link("memory", -1)
        with self._lock:
            self._links.append(link)
        return link

    def feed(self, link: _Link, data: bytes) -> None:
        """Bytes from the client on a memory link, acted on at once."""
        assert link.reader is not None
        with self._lock:
            for payload in link.reader.feed(data):
                self._packet(link, payload)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` SIP periods of simulated time (a SIP to each open link each)."""
        with self._lock:
            for _ in range(n):
                self._tick()

    def take(self, link: _Link) -> bytes:
        """What the robot sent on a memory link since the last call."""
        with self._lock:
            data = bytes(link.inbox)
            link.inbox.clear()
        return data

    def close_memory(self, link: _Link) -> None:
        """The client hangs up a memory link (``connect_memory``)."""
        with self._lock:
            self._drop_link(link)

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
            if link.kind == "memory":
                link.inbox.extend(data)
            elif link.sock is not None:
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
            echo = self._echo if self.amrisim else self._send
            if cmd == 0:
                echo(link, b"\x00")
                link.state = "sync1"
            elif cmd == 1 and link.state == "sync1":
                echo(link, b"\x01")
                link.state = "sync2"
            elif cmd == 2 and link.state == "sync2":
                echo(link, p.encode_sync2(self.name, "Pioneer", self.model))
                link.state = "ready"
            elif cmd == 1 and link.state == "ready":
                link.state = "open"
                link.first_sip_tick = self.ticks + (2 if self.amrisim else 0)
                self._last_cmd_time = self.sim_time_s
                log.info("client opened the connection")
            return
        self._last_cmd_time = self.sim_time_s
        if self.latency_ticks and cmd not in _UNDELAYED:
            # received after SIP n, it acts before SIP n + latency
            self._queue.append((self.ticks + self.latency_ticks, link, cmd, arg))
            return
        self._command(link, cmd, arg)

    def _echo(self, link: _Link, payload: bytes) -> None:
        """Answer at the next update, as AMRISim does (90-220 ms at real time)."""
        link.outbox.append(payload)

    def _command(self, link: _Link, cmd: int, arg: int | bytes | None) -> None:
        """Act on one command from an open client."""
        iarg = arg if isinstance(arg, int) else 0
        if cmd == Command.CLOSE:
            link.state = "sync0"
            self.closes += 1
            self._halt()
            if self.amrisim and link.kind in ("tcp", "memory"):
                self._drop_link(link)  # AMRISim closes the connection
        elif cmd == Command.CONFIG and self.amrisim:
            strings = ("Pioneer", self.model, "SIM", self.name, "S.0")
            self._send(link, p.encode_config(strings))
        elif cmd == Command.SIM_STAT and self.amrisim:
            link.simstat = iarg == 2
        elif cmd == Command.ENABLE:
            self.motors_enabled = bool(iarg)
            if not self.motors_enabled:
                self._v = self._w = 0.0
        elif cmd == Command.SONAR:
            self._sonar_restarted = self.amrisim and bool(iarg) and not self.sonar_on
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
        self.ticks += 1
        while self._queue and self._queue[0][0] <= self.ticks:
            _, qlink, cmd, arg = self._queue.popleft()
            if qlink in self._links and qlink.state == "open":
                self._command(qlink, cmd, arg)
        for link in list(self._links):
            while link.outbox and link in self._links:
                self._send(link, link.outbox.pop(0))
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
        open_links = [
            lk for lk in self._links if lk.state == "open" and self.ticks >= lk.first_sip_tick
        ]
        if open_links:
            payload = self._sip()
            self.sips_sent += 1
            for link in open_links:
                if link.simstat:
                    self._send(link, self._simstat())
                self._send(link, payload, sip=True)

    def _simstat(self) -> bytes:
        """AMRISim's SIMSTAT: the true pose in the map frame (mm, whole degrees)."""
        t = self.sim.true_pose
        step_ms = round(self.sip_period_s * 1000)
        wall_ms = round(self.sip_wall_s * 1000)
        th = round(math.degrees(t.theta)) % 360
        return p.SimStat(
            4, step_ms, wall_ms, wall_ms, round(t.x * 1000), round(t.y * 1000), 0, th
        ).encode()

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
            if abs(left) < (1.0 if self.amrisim else 2.0):
                self._move_left_mm = None
                v_target = self._v_target = 0.0
            elif self.amrisim:  # proportional, capped
                v_target = math.copysign(
                    min(AMRISIM_MOVE_MAX, self._max_v, AMRISIM_MOVE_GAIN * abs(left)), left
                )
            else:
                v_target = math.copysign(
                    min(self._max_v, math.sqrt(2.0 * self._trans_accel * abs(left))), left
                )
        w_target = self._w_target
        if self._head_target is not None:
            err = math.degrees(normalize_angle(self._head_target - self._raw_pose()[2]))
            if self.amrisim:
                w_target = max(-AMRISIM_HEAD_MAX, min(AMRISIM_HEAD_MAX, err * AMRISIM_HEAD_GAIN))
            else:
                w_target = self._clip_w(err * HEAD_GAIN)
            if abs(err) < 0.5:
                w_target = 0.0
        if self.amrisim:  # no acceleration ramps
            self._v, self._w = v_target, w_target
            return
        self._v = _approach(self._v, v_target, self._trans_accel * dt)
        self._w = _approach(self._w, w_target, self._rot_accel * dt)

    def _sonar_ranges(self) -> list[float | None]:
        if self.amrisim:
            return ray_ranges(self.sim, self.specs, self.no_echo_mm / 1000.0)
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
        track = AMRISIM_TRACK_MM if self.amrisim else TRACK_MM
        left = self._v - w_rad * track / 2.0
        right = self._v + w_rad * track / 2.0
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
                mm = self.no_echo_mm if r is None else min(r * 1000.0, self.no_echo_mm)
                readings.append((i, round(mm / t.range_conv)))
        moving = self._v != 0.0 or self._w != 0.0
        tail = self.mobilesim or t is not p.PIONEER1
        flags = 0 if t is p.PIONEER1 else int(self.motors_enabled)
        control = 0
        if self._head_target is not None and not self.amrisim:
            control = round(self._head_target / t.angle_conv) % t.angle_units
        missing = False
        digital = 0
        if self.amrisim:
            flags = int(self.motors_enabled) | (0x1E if self.sonar_on else 0)
            digital = 255
            missing, self._sonar_restarted = self._sonar_restarted, False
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
            digin=digital,
            digout=digital,
            battery_x10=130 if tail else None,
            charge_state=0 if tail else None,
            rotvel_x10=round(self._w * 10) if tail else None,
            fault_flags=0 if tail else None,
            extra=AMRISIM_TAIL_EXTRA if self.amrisim else b"",
            sonars_missing=missing,
        )
        return sip.encode()


class SteppedPort:
    """A client's port to the emulator on a stepped clock: a memory link with pyserial's
    ``read``, ``write``, ``in_waiting``, ``reset_input_buffer`` and ``close``, for
    ``PioneerRobot.attach``. The emulator's thread is not used (do not ``start`` it).

    Simulated time moves by event order, never by the wall clock: a ``read`` that finds
    nothing to read advances the emulator one SIP period (``PioneerEmulator.step``) when the
    client waits for the robot (``client_waits()``: by default always; a client with threads
    tells when all of them wait, see ``nudge``), and never while a robot that is not open
    has nothing to send. So each SIP reaches the client, and the client's answer to it
    reaches the robot, before the next SIP: one SIP of latency however loaded the machine.
    ``advance`` and ``run_until`` move time from a thread outside the client. The read
    ``timeout`` (wall) only paces a reader that waits while its client is busy."""

    def __init__(self, emu: PioneerEmulator, timeout: float | None = 0.05,
                 hang_s: float = 60.0) -> None:
        self.emu = emu
        self.link = emu.connect_memory()
        self.timeout = timeout
        #: a bound on a hang only (wall seconds): how long ``advance`` waits for the reader
        self.hang_s = hang_s
        self.client_waits: Callable[[], bool] = lambda: True
        self.is_open = True
        self.steps = 0  # SIP periods this port advanced
        self._buf = bytearray()
        self._cv = threading.Condition()
        self._reading = False  # a read waits with nothing left to read

    # --- pyserial's side -----------------------------------------------------------------------
    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise OSError("the stepped port is closed")
        self.emu.feed(self.link, bytes(data))
        self.nudge()
        return len(data)

    def read(self, size: int = 1) -> bytes:
        end = None if self.timeout is None else time.monotonic() + self.timeout
        stepped = False
        with self._cv:
            while self.is_open:
                self._pull()
                if self._buf:
                    out = bytes(self._buf[:size])
                    del self._buf[:size]
                    return out
                if not stepped and self._can_step() and self.client_waits():
                    self._step()
                    stepped = True  # once a read: a robot that sends nothing stays silent
                    continue
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    break
                self._reading = True
                self._cv.notify_all()
                try:
                    self._cv.wait(left)
                finally:
                    self._reading = False
            return b""

    @property
    def in_waiting(self) -> int:
        with self._cv:
            self._pull()
            return len(self._buf)

    def reset_input_buffer(self) -> None:
        with self._cv:
            self._pull()
            self._buf.clear()

    def close(self) -> None:
        with self._cv:
            self.is_open = False
            self._cv.notify_all()
        self.emu.close_memory(self.link)

    # --- the clock -----------------------------------------------------------------------------
    def nudge(self) -> None:
        """Tell a waiting read that the client may have come to wait (call it when a client
        thread starts to wait for the robot; a write calls it). It never blocks, so it is
        safe under any lock: when the port is busy (a read or a step under way) the read
        looks again anyway, at once or when its ``timeout`` ends."""
        if self._cv.acquire(blocking=False):
            try:
                self._cv.notify_all()
            finally:
                self._cv.release()

    def advance(self, n: int = 1) -> None:
        """Advance ``n`` SIP periods from outside the client, each once the client's reader
        has taken everything sent before it and waits for more."""
        for _ in range(n):
            with self._cv:
                if not self._cv.wait_for(self._drained, self.hang_s):
                    raise RuntimeError("the stepped port's reader never came back to read")
                self._step()

    def run_until(self, cond: Callable[[], bool], max_steps: int) -> bool:
        """Advance one SIP period at a time until ``cond()`` holds (checked whenever the
        reader has taken every SIP so far), at most ``max_steps``: whether it came."""
        for _ in range(max_steps):
            with self._cv:
                if not self._cv.wait_for(self._drained, self.hang_s):
                    raise RuntimeError("the stepped port's reader never came back to read")
            if cond():
                return True
            self.advance()
        with self._cv:
            self._cv.wait_for(self._drained, self.hang_s)
        return cond()

    def _drained(self) -> bool:
        return self._reading and not self._buf and not self.link.inbox

    def _can_step(self) -> bool:
        """Whether simulated time can bring the client anything: SIPs to an open link, or
        answers the robot holds for its next update (AMRISim's SYNC echoes)."""
        return self.link.state == "open" or bool(self.link.outbox)

    def _step(self) -> None:
        self.emu.step()
        self.steps += 1
        self._cv.notify_all()

    def _pull(self) -> None:
        self._buf += self.emu.take(self.link)


def ray_ranges(
    sim: SimRobot, specs: tuple[SonarSpec, ...], max_range_m: float
) -> list[float | None]:
    """AMRISim's sonar: one ray along each sonar's axis from the true pose, the distance to
    the first occupied cell (or the map's edge) in ``RAY_STEP_M`` steps; None beyond range."""
    world, pose = sim.world, sim.true_pose
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    sx = np.array([pose.x + c * sp.x_m - s * sp.y_m for sp in specs])
    sy = np.array([pose.y + s * sp.x_m + c * sp.y_m for sp in specs])
    heads = np.array([pose.theta + sp.heading_rad for sp in specs])
    dist = np.arange(RAY_STEP_M, max_range_m + RAY_STEP_M, RAY_STEP_M)
    px = sx[:, None] + np.cos(heads)[:, None] * dist[None, :]
    py = sy[:, None] + np.sin(heads)[:, None] * dist[None, :]
    res = world.resolution_m
    occ = world.occupied
    rows, cols = occ.shape
    ci = np.floor((px - world.origin[0]) / res).astype(np.int64)
    ri = np.floor((py - world.origin[1]) / res).astype(np.int64)
    outside = (ci < 0) | (ci >= cols) | (ri < 0) | (ri >= rows)
    blocked = outside | occ[np.clip(ri, 0, rows - 1), np.clip(ci, 0, cols - 1)]
    out: list[float | None] = []
    for k in range(len(specs)):
        hits = np.flatnonzero(blocked[k])
        if hits.size == 0:
            out.append(None)
            continue
        r = float(dist[hits[0]]) - RAY_STEP_M / 2
        out.append(None if r >= max_range_m else r)
    return out


def _approach(value: float, target: float, step: float) -> float:
    if value < target:
        return min(target, value + step)
    return max(target, value - step)


__all__ = ["FLAVOURS", "Faults", "PioneerEmulator", "SteppedPort", "ray_ranges"]
