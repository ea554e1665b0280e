"""The Pioneer client-server protocol (PSOS / P2OS / ARCOS): framing, arguments, SIPs, units.

Pure functions and small state machines, no I/O, so the driver and the emulator share them and
the tests exercise them byte by byte. Facts from ``pioneer-protocol.md``:

- a packet is ``FA FB <count> <payload...> <chk_hi> <chk_lo>`` with ``count = len(payload) + 2``
  and ``count < 201``; integers in the payload are 16-bit little-endian, the checksum is sent
  high byte first;
- a command argument is ``0x3B`` + uint16 (value >= 0), ``0x1B`` + uint16 magnitude (negative,
  sign-magnitude), or ``0x2B`` + length + bytes (a string);
- a standard SIP (types 0x30-0x34) carries 15-bit wrapping X/Y, a signed heading, wheel
  velocities, battery, stall bits, the new sonar readings and, on newer firmware, a tail.

Units on the wire depend on the robot model, chosen by the SYNC2 subclass (``table_for``).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum

from aike_agent.robot.base import PIONEER1_SONARS, SonarSpec, normalize_angle

HEADER = b"\xfa\xfb"
MAX_COUNT = 200  # count must be < 201
MAX_PAYLOAD = MAX_COUNT - 2
MAX_STRING = MAX_PAYLOAD - 3  # command byte, 0x2B, length byte

ARG_INT = 0x3B
ARG_NINT = 0x1B
ARG_STR = 0x2B

SIP_TYPES = frozenset(range(0x30, 0x35))
SIP_STOPPED = 0x32
SIP_MOVING = 0x33
CONFIG_PACKET = 0x20
SIMSTAT_PACKET = 0x62

NO_ECHO_MM = 5000.0
#: AMRISim's pion1x reports "no echo" as exactly its maximum range, 3500 mm (raw 20185).
AMRISIM_PION1_NO_ECHO_MM = 3500.0

#: The names a vendor simulator gives in the SYNC2 echo (lower case).
SIMULATOR_NAMES = {"mobilesim": "MobileSim", "amrisim": "AMRISim"}


class Command(IntEnum):
    """Client command numbers (payload[0] of a client packet)."""

    SYNC0 = 0
    PULSE = 0
    SYNC1 = 1
    OPEN = 1
    SYNC2 = 2
    CLOSE = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    CONFIG = 18
    RVEL = 21
    SONAR = 28
    STOP = 29
    VEL2 = 32
    BUMPSTALL = 44
    HOSTBAUD = 50
    ESTOP = 55
    SIM_STAT = 237
    SIM_EXIT = 239


class ProtocolError(ValueError):
    """A packet or payload that breaks the protocol (bad checksum, impossible count...)."""


# --- framing ---------------------------------------------------------------------------------
def checksum(payload: bytes) -> int:
    """The protocol checksum: 16-bit big-endian pair sum, odd last byte XORed into the low byte."""
    c = 0
    n = len(payload)
    for i in range(0, n - 1, 2):
        c = (c + ((payload[i] << 8) | payload[i + 1])) & 0xFFFF
    if n % 2:
        c ^= payload[-1]
    return c


def frame(payload: bytes) -> bytes:
    """Wrap a payload into a packet: header, count, payload, checksum (high byte first)."""
    if not 1 <= len(payload) <= MAX_PAYLOAD:
        raise ProtocolError(f"payload length {len(payload)} outside 1..{MAX_PAYLOAD}")
    c = checksum(payload)
    return HEADER + bytes([len(payload) + 2]) + payload + bytes([c >> 8, c & 0xFF])


def encode_arg(arg: int | str | bytes) -> bytes:
    """One command argument: int as sign-magnitude (0x3B / 0x1B), str/bytes as 0x2B string."""
    if isinstance(arg, bool):
        arg = int(arg)
    if isinstance(arg, int):
        mag = abs(arg)
        if mag > 0xFFFF:
            raise ProtocolError(f"integer argument {arg} does not fit 16 bits")
        return bytes([ARG_INT if arg >= 0 else ARG_NINT]) + struct.pack("<H", mag)
    data = arg.encode("latin-1") if isinstance(arg, str) else bytes(arg)
    if len(data) > MAX_STRING:
        raise ProtocolError(f"string argument of {len(data)} bytes exceeds {MAX_STRING}")
    return bytes([ARG_STR, len(data)]) + data


def encode_command(cmd: int, arg: int | str | bytes | None = None) -> bytes:
    """A complete client packet for command ``cmd`` with an optional argument."""
    if not 0 <= cmd <= 0xFF:
        raise ProtocolError(f"command number {cmd} outside 0..255")
    payload = bytes([cmd]) + (b"" if arg is None else encode_arg(arg))
    return frame(payload)


def decode_command(payload: bytes) -> tuple[int, int | bytes | None]:
    """Split a client payload into (command, argument); the robot side of ``encode_command``."""
    if not payload:
        raise ProtocolError("empty payload")
    cmd = payload[0]
    if len(payload) == 1:
        return cmd, None
    kind = payload[1]
    if kind in (ARG_INT, ARG_NINT):
        if len(payload) != 4:
            raise ProtocolError(f"integer argument of command {cmd} has {len(payload) - 2} bytes")
        mag = payload[2] | (payload[3] << 8)
        return cmd, mag if kind == ARG_INT else -mag
    if kind == ARG_STR:
        if len(payload) < 3 or payload[2] != len(payload) - 3:
            raise ProtocolError(f"string argument of command {cmd} has a wrong length byte")
        return cmd, bytes(payload[3:])
    raise ProtocolError(f"unknown argument type 0x{kind:02x} for command {cmd}")


def encode_vel2(left: int, right: int) -> int:
    """The VEL2 argument: left wheel in the high byte, right in the low byte, each signed."""
    for v in (left, right):
        if not -128 <= v <= 127:
            raise ProtocolError(f"VEL2 wheel value {v} outside -128..127")
    return (left << 8) | (right & 0xFF)


def decode_vel2(arg: int) -> tuple[int, int]:
    """(left, right) signed wheel values from a VEL2 argument."""
    right = arg & 0xFF
    return arg >> 8, right - 256 if right > 127 else right


@dataclass
class ReaderStats:
    """What the packet reader dropped while it resynchronised."""

    packets: int = 0
    garbage_bytes: int = 0
    bad_count: int = 0
    bad_checksum: int = 0
    truncated: int = 0

    @property
    def dropped(self) -> int:
        """Packets (or would-be packets) thrown away."""
        return self.bad_count + self.bad_checksum + self.truncated


def _valid_packet_after(buf: bytearray) -> int | None:
    """The offset (> 0) of the first complete packet with a good checksum in ``buf``."""
    pos = buf.find(HEADER, 1)
    while pos >= 0:
        if pos + 3 <= len(buf):
            count = buf[pos + 2]
            end = pos + 3 + count
            if 3 <= count <= MAX_COUNT and end <= len(buf):
                payload = bytes(buf[pos + 3 : end - 2])
                if checksum(payload) == (buf[end - 2] << 8) | buf[end - 1]:
                    return pos
        pos = buf.find(HEADER, pos + 1)
    return None


class PacketReader:
    """Incremental deframer: feed bytes, get whole payloads; bad input is dropped and counted.

    It hunts for ``FA FB``, reads ``count``, and checks the checksum. On an impossible count or
    a bad checksum it discards only the first header byte and hunts again, so a real packet that
    started inside a garbled or truncated one is still found.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = ReaderStats()

    def needed(self) -> int:
        """How many more bytes could complete the packet being read (at least 1); reading no
        more than this never runs past a packet boundary."""
        buf = self._buf
        if len(buf) < 3:
            return 3 - len(buf)
        return max(1, 3 + buf[2] - len(buf))

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return the payloads of every complete, valid packet."""
        self._buf.extend(data)
        out: list[bytes] = []
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a trailing FA: it may be the first half of a header
                keep = 1 if buf.endswith(b"\xfa") else 0
                self.stats.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start:
                self.stats.garbage_bytes += start
                del buf[:start]
            if len(buf) < 3:
                break
            count = buf[2]
            if count < 3 or count > MAX_COUNT:
                self.stats.bad_count += 1
                self.stats.garbage_bytes += 1
                del buf[:1]
                continue
            end = 3 + count
            if len(buf) < end:
                # a garbled count may claim bytes that are really the next packets: if a
                # complete, valid packet already starts inside, this candidate was not real
                later = _valid_packet_after(buf)
                if later is None:
                    break
                self.stats.truncated += 1
                self.stats.garbage_bytes += later
                del buf[:later]
                continue
            payload = bytes(buf[3 : end - 2])
            if checksum(payload) != (buf[end - 2] << 8) | buf[end - 1]:
                self.stats.bad_checksum += 1
                self.stats.garbage_bytes += 1
                del buf[:1]
                continue
            del buf[:end]
            self.stats.packets += 1
            out.append(payload)
        return out


# --- models and units --------------------------------------------------------------------------
def _ring(units: list[tuple[int, int, int]]) -> tuple[SonarSpec, ...]:
    return tuple(
        SonarSpec(i, x / 1000.0, y / 1000.0, math.radians(h)) for i, (x, y, h) in enumerate(units)
    )


#: The P2-DX / P3-DX ring: eight front sonars then eight rear (x, y mm; heading deg).
P3DX_SONARS: tuple[SonarSpec, ...] = _ring(
    [(69, 136, 90), (114, 119, 50), (148, 78, 30), (166, 27, 10),
     (166, -27, -10), (148, -78, -30), (114, -119, -50), (69, -136, -90),
     (-157, -136, -90), (-203, -119, -130), (-237, -78, -150), (-255, -27, -170),
     (-255, 27, 170), (-237, 78, 150), (-203, 119, 130), (-157, 136, 90)]
)


#: The Pioneer 1 ring as AMRISim models it (the recordings fit side sonars at +-130 mm
#: lateral, +-95 and +-50 for the next ones; the protocol notes say +-100 / +-80 / +-40).
AMRISIM_PION1_SONARS: tuple[SonarSpec, ...] = _ring(
    [(100, 130, 90), (120, 95, 30), (130, 50, 15), (130, 0, 0),
     (130, -50, -15), (120, -95, -30), (100, -130, -90)]
)


@dataclass(frozen=True)
class ConversionTable:
    """Wire units of one robot model (pioneer-protocol.md, "Conversion tables")."""

    name: str
    angle_conv: float  # radians per heading unit
    dist_conv: float  # mm per position unit
    vel_conv: float  # mm/s per wheel-velocity unit
    range_conv: float  # mm per sonar unit
    vel2_div: int
    max_vel_mm_s: int
    max_rotvel_deg_s: int
    has_move: bool
    sonars: tuple[SonarSpec, ...] = field(default=PIONEER1_SONARS)
    radius_m: float = 0.22

    @property
    def angle_units(self) -> int:
        """Heading units in a full turn."""
        return round(2.0 * math.pi / self.angle_conv)


PIONEER1 = ConversionTable(
    "pioneer1", 2.0 * math.pi / 1024, 0.05066, 2.5332, 0.1734, 4, 400, 100, False
)
P2DE = ConversionTable(
    "p2de", 2.0 * math.pi / 4096, 0.969, 1.0, 0.268, 20, 2200, 500, True, P3DX_SONARS, 0.25
)
P2DX = ConversionTable(
    "p2dx", 2.0 * math.pi / 4096, 0.84, 1.0, 0.268, 20, 2200, 500, True, P3DX_SONARS, 0.25
)
P3DX = ConversionTable(
    "p3dx", 2.0 * math.pi / 4096, 0.485, 1.0, 1.0, 20, 2200, 500, True, P3DX_SONARS, 0.25
)

TABLES: dict[str, ConversionTable] = {
    "pion1m": PIONEER1,
    "pion1x": PIONEER1,
    "psos1m": PIONEER1,
    "psos1x": PIONEER1,
    "psos43m": PIONEER1,
    "p2de": P2DE,
    "p2dx": P2DX,
    "p3dx": P3DX,
}


def table_for(subclass: str) -> ConversionTable | None:
    """The conversion table for a SYNC2 subclass (case-insensitive), or None when unknown."""
    return TABLES.get(subclass.strip().lower())


# --- SIPs --------------------------------------------------------------------------------------
_SIP_HEAD = struct.Struct("<BHHhhhBHHHBB")  # type .. sonar count: 20 bytes
_SIP_IO = struct.Struct("<HBBB")  # timer/gripper, analog, digital in, digital out
MAX_RING = 32  # no Pioneer has more sonars
SONARLESS_TAIL_MAX = 11  # battery x10, charge, rotvel, faults and AMRISim's 4 more bytes


@dataclass(frozen=True)
class SIP:
    """A standard server information packet in raw wire units."""

    type: int
    x_raw: int  # 15 low bits
    y_raw: int
    th_raw: int  # signed
    left_vel_raw: int
    right_vel_raw: int
    battery_dv: int  # decivolts
    stall_bumpers: int
    control: int = 0
    flags: int = 0
    compass: int = 0
    sonars: tuple[tuple[int, int], ...] = ()  # (index, range_raw) of the new readings
    timer: int = 0
    analog: int = 0
    digin: int = 0
    digout: int = 0
    # newer-firmware tail, each None when absent
    battery_x10: int | None = None
    charge_state: int | None = None
    rotvel_x10: int | None = None  # deg/s * 10
    fault_flags: int | None = None
    extra: bytes = b""
    #: the count claimed sonar readings the packet did not carry (AMRISim after SONAR 1)
    sonars_missing: bool = False

    @property
    def left_stalled(self) -> bool:
        """Stall bit of the left wheel."""
        return bool(self.stall_bumpers & 0x01)

    @property
    def right_stalled(self) -> bool:
        """Stall bit of the right wheel."""
        return bool(self.stall_bumpers & 0x0100)

    @property
    def stalled(self) -> bool:
        """Either wheel stalled."""
        return self.left_stalled or self.right_stalled

    @property
    def battery_v(self) -> float:
        """Battery voltage, from the 16-bit tail value when the firmware sends one."""
        if self.battery_x10 is not None:
            return self.battery_x10 / 10.0
        return self.battery_dv / 10.0

    def encode(self) -> bytes:
        """The SIP payload (type byte first), tail fields included up to the last one given."""
        out = bytearray(
            _SIP_HEAD.pack(
                self.type, self.x_raw & 0x7FFF, self.y_raw & 0x7FFF, _s16(self.th_raw),
                _s16(self.left_vel_raw), _s16(self.right_vel_raw), self.battery_dv & 0xFF,
                self.stall_bumpers & 0xFFFF, self.control & 0xFFFF, self.flags & 0xFFFF,
                self.compass & 0xFF, len(self.sonars),
            )
        )
        if self.sonars_missing:
            out[19] = len(self.sonars) or 1
        else:
            for idx, rng in self.sonars:
                out += struct.pack("<BH", idx, min(max(rng, 0), 0xFFFF))
        out += _SIP_IO.pack(self.timer, self.analog, self.digin, self.digout)
        tail = [
            ("<H", self.battery_x10), ("<B", self.charge_state),
            ("<h", self.rotvel_x10), ("<H", self.fault_flags),
        ]
        last = max((i for i, (_, v) in enumerate(tail) if v is not None), default=-1)
        for fmt, v in tail[: last + 1]:
            out += struct.pack(fmt, v or 0)
        out += self.extra
        return bytes(out)


def _s16(v: int) -> int:
    """Wrap an int into the signed 16-bit range."""
    return ((int(v) + 0x8000) & 0xFFFF) - 0x8000


def parse_sip(payload: bytes) -> SIP:
    """Parse a standard SIP payload; raise ProtocolError on a wrong type or impossible length."""
    if not payload or payload[0] not in SIP_TYPES:
        raise ProtocolError(f"not a SIP (type 0x{payload[0] if payload else 0:02x})")
    if len(payload) < _SIP_HEAD.size:
        raise ProtocolError(f"SIP of {len(payload)} bytes is shorter than its fixed part")
    (ptype, x, y, th, lv, rv, batt, stall, control, flags, compass, n) = _SIP_HEAD.unpack_from(
        payload
    )
    io_at = _SIP_HEAD.size + 3 * n
    missing = False
    if len(payload) < io_at + _SIP_IO.size:
        # AMRISim's first SIP after SONAR 1 claims its sonars but carries none: what follows
        # the count is exactly a sonar-less SIP's (I/O and at most the 11-byte tail), so
        # keep it without readings
        after = len(payload) - _SIP_HEAD.size - _SIP_IO.size
        if 0 < n <= MAX_RING and 0 <= after <= SONARLESS_TAIL_MAX:
            n, io_at, missing = 0, _SIP_HEAD.size, True
        else:
            raise ProtocolError(
                f"SIP claims {n} sonar readings but has only {len(payload)} bytes"
            )
    sonars = tuple(
        struct.unpack_from("<BH", payload, _SIP_HEAD.size + 3 * k) for k in range(n)
    )
    timer, analog, digin, digout = _SIP_IO.unpack_from(payload, io_at)
    rest = payload[io_at + _SIP_IO.size :]
    tail: list[int | None] = []
    for fmt in ("<H", "<B", "<h", "<H"):
        size = struct.calcsize(fmt)
        if len(rest) >= size:
            tail.append(struct.unpack_from(fmt, rest)[0])
            rest = rest[size:]
        else:
            tail.append(None)
    return SIP(
        ptype, x & 0x7FFF, y & 0x7FFF, th, lv, rv, batt, stall, control, flags, compass,
        sonars, timer, analog, digin, digout, tail[0], tail[1], tail[2], tail[3], bytes(rest),
        missing,
    )


# --- simulator packets ---------------------------------------------------------------------
_SIMSTAT = struct.Struct("<BHIHHHiiiiiii")  # type .. altitude: 41 bytes


@dataclass(frozen=True)
class SimStat:
    """AMRISim's SIMSTAT packet (0x62, after SIM_STAT 2): the true pose in the map frame."""

    flags: int
    sim_interval_ms: int
    real_interval_ms: int
    last_interval_ms: int
    true_x_mm: int
    true_y_mm: int
    true_z_mm: int
    true_th_deg: int

    def encode(self) -> bytes:
        """The packet's payload: these fields, no GPS fix, a zero tail (57 bytes)."""
        head = _SIMSTAT.pack(
            SIMSTAT_PACKET, 0, self.flags, self.sim_interval_ms, self.real_interval_ms,
            self.last_interval_ms, self.true_x_mm, self.true_y_mm, self.true_z_mm,
            self.true_th_deg, 0, 0, 0,
        )
        return head + b"\xff" + bytes(15)


def parse_simstat(payload: bytes) -> SimStat:
    """Parse a SIMSTAT payload; raise ProtocolError when it is too short."""
    if len(payload) < _SIMSTAT.size or payload[0] != SIMSTAT_PACKET:
        raise ProtocolError(f"not a SIMSTAT packet ({len(payload)} bytes)")
    v = _SIMSTAT.unpack_from(payload)
    return SimStat(v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9])


def encode_config(strings: tuple[str, ...], size: int = 121) -> bytes:
    """A CONFIG answer (0x20): NUL-terminated strings, then zero padding up to ``size``."""
    body = b"".join(s.encode("latin-1") + b"\x00" for s in strings)
    return bytes([CONFIG_PACKET]) + body + bytes(max(0, size - 1 - len(body)))


def parse_sync2(payload: bytes) -> tuple[str, str, str]:
    """(name, class, subclass) from the SYNC2 echo's three NUL-terminated strings."""
    parts = payload[1:].split(b"\x00")
    while len(parts) < 3:
        parts.append(b"")
    name, cls, sub = (p.decode("latin-1", "replace").strip() for p in parts[:3])
    return name, cls, sub


def encode_sync2(name: str, cls: str, subclass: str) -> bytes:
    """The robot's SYNC2 echo payload."""
    return b"\x02" + b"".join(s.encode("latin-1") + b"\x00" for s in (name, cls, subclass))


# --- odometry ----------------------------------------------------------------------------------
def wrap_delta15(raw: int, last: int) -> int:
    """Signed change of a 15-bit wrapping counter (pioneer-protocol.md, "Odometry"): the
    shorter way round, so up to half the counter (830 mm on a Pioneer 1) per SIP. The notes'
    +-0x1000 (207 mm) is too little for a simulator run fast: AMRISim at 10x moves 300 mm
    between two SIPs, and a smaller bound takes such a step for a wrap the other way."""
    d = (raw & 0x7FFF) - (last & 0x7FFF)
    if d >= 0x4000:
        d -= 0x8000
    if d < -0x4000:
        d += 0x8000
    return d


class Odometer:
    """Integrates SIP position deltas across the 15-bit wraps into a continuous pose.

    The pose is in the robot's own frame at the first SIP: origin there, heading
    ``start_heading_rad`` (the SimRobot convention is pi/2, facing north). Positions integrate
    as deltas of the wrapping counters; the heading as the wrapped difference of the angle.
    """

    def __init__(self, table: ConversionTable, start_heading_rad: float = 0.0) -> None:
        self.table = table
        self.start_heading_rad = start_heading_rad
        self._last: tuple[int, int, int] | None = None
        self._th0 = 0.0
        self.raw_x_mm = 0.0  # accumulated, robot's raw frame
        self.raw_y_mm = 0.0
        self.turned_rad = 0.0  # unwrapped heading change since the first SIP

    def reset(self) -> None:
        """Forget the baseline: the next SIP becomes the new origin."""
        self._last = None
        self.raw_x_mm = self.raw_y_mm = self.turned_rad = 0.0

    def update(self, x_raw: int, y_raw: int, th_raw: int) -> None:
        """Take one SIP's raw X, Y, TH."""
        t = self.table
        th = th_raw * t.angle_conv
        if self._last is None:
            self._last = (x_raw & 0x7FFF, y_raw & 0x7FFF, th_raw)
            self._th0 = th
            return
        lx, ly, lth = self._last
        self.raw_x_mm += wrap_delta15(x_raw, lx) * t.dist_conv
        self.raw_y_mm += wrap_delta15(y_raw, ly) * t.dist_conv
        self.turned_rad += normalize_angle(th - lth * t.angle_conv)
        self._last = (x_raw & 0x7FFF, y_raw & 0x7FFF, th_raw)

    @property
    def started(self) -> bool:
        """Whether a first SIP has set the baseline."""
        return self._last is not None

    def pose(self) -> tuple[float, float, float]:
        """(x m, y m, theta rad) in the start frame; theta not wrapped."""
        rot = self.start_heading_rad - self._th0
        c, s = math.cos(rot), math.sin(rot)
        x = (c * self.raw_x_mm - s * self.raw_y_mm) / 1000.0
        y = (s * self.raw_x_mm + c * self.raw_y_mm) / 1000.0
        return x, y, self.start_heading_rad + self.turned_rad
