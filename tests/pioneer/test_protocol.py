"""The Pioneer codec byte by byte: framing, checksum, arguments, SIPs, odometry, resync."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.protocol import Command

# every known-good wire example of pioneer-protocol.md
WIRE_EXAMPLES = [
    (Command.SYNC0, None, "fa fb 03 00 00 00"),
    (Command.PULSE, None, "fa fb 03 00 00 00"),
    (Command.SYNC1, None, "fa fb 03 01 00 01"),
    (Command.OPEN, None, "fa fb 03 01 00 01"),
    (Command.ENABLE, 1, "fa fb 06 04 3b 01 00 05 3b"),
    (Command.VEL, 200, "fa fb 06 0b 3b c8 00 d3 3b"),
    (Command.VEL, -200, "fa fb 06 0b 1b c8 00 d3 1b"),
    (Command.RVEL, -10, "fa fb 06 15 1b 0a 00 1f 1b"),
    (Command.HEAD, 90, "fa fb 06 0c 3b 5a 00 66 3b"),
    (Command.STOP, None, "fa fb 03 1d 00 1d"),
]


@pytest.mark.parametrize(("cmd", "arg", "wire"), WIRE_EXAMPLES)
def test_encode_command_matches_reference_wire_example(cmd, arg, wire):
    assert p.encode_command(cmd, arg) == bytes.fromhex(wire)


@pytest.mark.parametrize(("cmd", "arg", "wire"), WIRE_EXAMPLES)
def test_reader_and_decoder_invert_the_wire_examples(cmd, arg, wire):
    reader = p.PacketReader()
    (payload,) = reader.feed(bytes.fromhex(wire))
    assert p.decode_command(payload) == (int(cmd), arg)


def test_checksum_even_length_sums_big_endian_pairs():
    assert p.checksum(bytes([0x0B, 0x3B, 0xC8, 0x00])) == 0xD33B
    # the 16-bit mask is applied after each add
    assert p.checksum(bytes([0xFF, 0xFF, 0x00, 0x02])) == 0x0001


def test_checksum_odd_length_xors_last_byte_into_low_byte():
    assert p.checksum(b"\x1d") == 0x001D
    assert p.checksum(bytes([0x12, 0x34, 0x0F])) == 0x1234 ^ 0x0F
    assert p.checksum(bytes([0x12, 0x34, 0xF0])) == 0x12C4


def test_checksum_of_empty_payload_is_zero():
    assert p.checksum(b"") == 0


def test_negative_arguments_are_sign_magnitude_not_twos_complement():
    assert p.encode_arg(-1) == bytes([0x1B, 0x01, 0x00])
    assert p.encode_arg(-300) == bytes([0x1B, 0x2C, 0x01])
    assert p.encode_arg(300) == bytes([0x3B, 0x2C, 0x01])
    assert p.encode_arg(0) == bytes([0x3B, 0x00, 0x00])
    assert p.encode_arg(65535) == bytes([0x3B, 0xFF, 0xFF])
    with pytest.raises(p.ProtocolError):
        p.encode_arg(65536)
    with pytest.raises(p.ProtocolError):
        p.encode_arg(-65536)


@given(st.integers(-0xFFFF, 0xFFFF))
def test_integer_arguments_round_trip(value):
    (payload,) = p.PacketReader().feed(p.encode_command(Command.VEL, value))
    assert p.decode_command(payload) == (Command.VEL, value)


def test_string_argument_has_length_byte():
    assert p.encode_command(Command.SAY, "hi") == p.frame(b"\x0f\x2b\x02hi")
    assert p.decode_command(b"\x03\x2b\x03\x01\x02\x03") == (3, b"\x01\x02\x03")
    with pytest.raises(p.ProtocolError):
        p.encode_arg("x" * (p.MAX_STRING + 1))
    assert len(p.encode_command(Command.SAY, "x" * p.MAX_STRING)) == 3 + p.MAX_COUNT


def test_decode_command_rejects_malformed_arguments():
    for bad in (b"\x0b\x3b\x01", b"\x0b\x77\x01\x00", b"\x0f\x2b\x05ab", b""):
        with pytest.raises(p.ProtocolError):
            p.decode_command(bad)


@given(st.integers(-128, 127), st.integers(-128, 127))
def test_vel2_argument_round_trips_both_wheels(left, right):
    arg = p.encode_vel2(left, right)
    assert -0xFFFF <= arg <= 0xFFFF
    (payload,) = p.PacketReader().feed(p.encode_command(Command.VEL2, arg))
    _, got = p.decode_command(payload)
    assert isinstance(got, int)
    assert p.decode_vel2(got) == (left, right)


def test_frame_refuses_too_long_or_empty_payloads():
    with pytest.raises(p.ProtocolError):
        p.frame(b"")
    with pytest.raises(p.ProtocolError):
        p.frame(bytes(p.MAX_PAYLOAD + 1))


# --- SIPs --------------------------------------------------------------------------------------
def _sip(**kw) -> p.SIP:
    base = p.SIP(
        type=0x33, x_raw=1234, y_raw=32000, th_raw=-300, left_vel_raw=-40, right_vel_raw=55,
        battery_dv=128, stall_bumpers=0x0100, control=77, flags=1, compass=9,
        sonars=((0, 1000), (3, 28835), (6, 17)), timer=5, analog=6, digin=7, digout=8,
    )
    return dataclasses.replace(base, **kw)


def test_sip_without_tail_parses_every_field():
    sip = _sip()
    payload = sip.encode()
    assert len(payload) == 20 + 3 * 3 + 5
    got = p.parse_sip(payload)
    assert got == sip
    assert got.battery_x10 is None and got.rotvel_x10 is None and got.fault_flags is None
    assert got.right_stalled and not got.left_stalled and got.stalled
    assert got.battery_v == pytest.approx(12.8)


def test_sip_with_full_tail_parses_battery_and_rotational_velocity():
    sip = _sip(battery_x10=265, charge_state=2, rotvel_x10=-123, fault_flags=0x0004)
    got = p.parse_sip(sip.encode())
    assert got == sip
    assert got.battery_v == pytest.approx(26.5)  # the 8-bit field cannot hold 26.5 V
    assert got.rotvel_x10 == -123


def test_sip_with_partial_tail_fills_only_what_is_present():
    payload = _sip().encode() + bytes([0x10, 0x01, 0x03])  # battery x10 and charge state
    got = p.parse_sip(payload)
    assert got.battery_x10 == 0x0110 and got.charge_state == 3
    assert got.rotvel_x10 is None and got.fault_flags is None


def test_sip_keeps_unknown_newer_tail_bytes():
    sip = _sip(battery_x10=120, charge_state=0, rotvel_x10=0, fault_flags=0, extra=b"\x01\x02")
    assert p.parse_sip(sip.encode()).extra == b"\x01\x02"


def test_sip_sign_fields_are_twos_complement():
    payload = bytearray(_sip(sonars=()).encode())
    payload[5:7] = (-2).to_bytes(2, "little", signed=True)
    assert p.parse_sip(bytes(payload)).th_raw == -2


def test_sip_with_impossible_sonar_count_is_rejected():
    payload = bytearray(_sip().encode())
    payload[19] = 60  # claims 60 readings
    with pytest.raises(p.ProtocolError, match="sonar"):
        p.parse_sip(bytes(payload))


@pytest.mark.parametrize("payload", [b"", b"\x20abc", b"\x32" + bytes(10)])
def test_non_sip_or_short_payload_is_rejected(payload):
    with pytest.raises(p.ProtocolError):
        p.parse_sip(payload)


def test_sip_types_0x30_to_0x34_accepted():
    for t in range(0x30, 0x35):
        assert p.parse_sip(_sip(type=t).encode()).type == t


def test_sync2_strings():
    payload = p.encode_sync2("MobileSim", "Pioneer", "pion1x")
    assert p.parse_sync2(payload) == ("MobileSim", "Pioneer", "pion1x")
    assert p.parse_sync2(b"\x02robot\x00") == ("robot", "", "")


# --- conversion tables ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("sub", "dist", "moves"),
    [("pion1m", 0.05066, False), ("PION1X", 0.05066, False), ("psos43m", 0.05066, False),
     ("p2de", 0.969, True), ("p2dx", 0.84, True), ("p3dx", 0.485, True)],
)
def test_conversion_table_by_subclass(sub, dist, moves):
    t = p.table_for(sub)
    assert t is not None and t.dist_conv == dist and t.has_move is moves


def test_pioneer1_and_p2_angle_units():
    assert p.PIONEER1.angle_units == 1024 and p.P3DX.angle_units == 4096
    assert p.PIONEER1.range_conv == 0.1734 and p.PIONEER1.vel_conv == 2.5332
    assert p.table_for("amigo") is None


# --- odometry ------------------------------------------------------------------------------------
def test_wrap_delta15_handles_both_directions():
    assert p.wrap_delta15(5, 0x7FFB) == 10
    assert p.wrap_delta15(0x7FFB, 5) == -10
    assert p.wrap_delta15(100, 50) == 50


@pytest.mark.parametrize("distance_m", [10.0, -7.5])
def test_odometry_integrates_across_several_15_bit_wraps(distance_m):
    t = p.PIONEER1  # wraps every 0x8000 * 0.05066 mm = 1.66 m
    odo = p.Odometer(t, start_heading_rad=0.0)
    x0, th = 32000, 0
    steps = 400
    odo.update(x0, 0, th)
    for k in range(1, steps + 1):
        mm = distance_m * 1000.0 * k / steps
        odo.update(round(mm / t.dist_conv) + x0, 0, th)
    x, y, theta = odo.pose()
    assert abs(distance_m) / (0x8000 * t.dist_conv / 1000.0) > 4  # several wraps
    assert x == pytest.approx(distance_m, abs=1e-4)
    assert y == pytest.approx(0.0) and theta == pytest.approx(0.0)


def test_odometry_heading_unwraps_and_frame_rotates_to_start_heading():
    t = p.PIONEER1
    odo = p.Odometer(t, start_heading_rad=math.pi / 2)
    odo.update(100, 200, 500)  # the robot's counters start anywhere
    # drive 1 m along the robot's raw heading (500 units), 20 mm per SIP
    h = 500 * t.angle_conv
    for k in range(1, 51):
        mm = 20.0 * k
        odo.update(100 + round(mm * math.cos(h) / t.dist_conv),
                   200 + round(mm * math.sin(h) / t.dist_conv), 500)
    x, y, _ = odo.pose()
    assert (x, y) == pytest.approx((0.0, 1.0), abs=1e-3)  # forward is north in our frame
    # spin three turns CCW in steps of 100 units, across the signed wrap at +-512
    raw = 500
    for _ in range(3 * 1024 // 100 + 1):
        raw = (raw + 100 + 512) % 1024 - 512
        odo.update(100, 200, raw)
    turns = (odo.turned_rad) / (2 * math.pi)
    assert turns == pytest.approx((3 * 1024 // 100 + 1) * 100 / 1024, abs=1e-9)


# --- resynchronisation ---------------------------------------------------------------------------
def test_reader_recovers_after_garbage_bad_checksum_bad_count_and_truncation():
    good = [p.encode_command(Command.VEL, v) for v in (1, -2, 300)]
    sip = p.frame(_sip().encode())
    bad_chk = bytearray(p.encode_command(Command.HEAD, 5))
    bad_chk[-1] ^= 1
    stream = (
        b"\x00\x13\xfa\x42" + good[0]
        + b"\xfa\xfb\xff\x01\x02" + good[1]  # impossible count 0xff
        + bytes(bad_chk) + sip
        + good[2][:5]  # truncated: its count swallows the next packet's first bytes
        + good[0]
    )
    reader = p.PacketReader()
    out: list[bytes] = []
    for i in range(len(stream)):  # byte by byte, as a slow serial line delivers it
        out.extend(reader.feed(stream[i : i + 1]))
    assert out == [good[0][3:-2], good[1][3:-2], sip[3:-2], good[0][3:-2]]
    assert reader.stats.bad_count >= 1 and reader.stats.bad_checksum >= 2
    assert reader.stats.garbage_bytes > 0


def test_reader_needed_never_reads_past_a_packet():
    pkt = p.frame(_sip().encode())
    reader = p.PacketReader()
    got: list[bytes] = []
    pos = 0
    while pos < len(pkt):
        n = reader.needed()
        assert pos + n <= len(pkt)
        got += reader.feed(pkt[pos : pos + n])
        pos += n
    assert got == [pkt[3:-2]] and reader.needed() == 3


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(st.binary(max_size=30), st.integers(-3000, 3000)), min_size=1, max_size=12),
    st.integers(1, 40),
)
def test_reader_finds_every_packet_between_random_garbage(chunks, split):
    stream = bytearray()
    sent = []
    for garbage, value in chunks:
        pkt = p.encode_command(Command.VEL, value)
        stream += garbage + pkt
        sent.append(pkt[3:-2])
    reader = p.PacketReader()
    out: list[bytes] = []
    for i in range(0, len(stream), split):
        out += reader.feed(bytes(stream[i : i + split]))
    # every real packet comes out, in order (garbage could, by chance, frame an extra one)
    it = iter(out)
    assert all(any(got == want for got in it) for want in sent)


def test_reader_survives_a_long_random_stream():
    rnd = random.Random(7)
    reader = p.PacketReader()
    noise = bytes(rnd.randrange(256) for _ in range(20000))
    reader.feed(noise)
    good = p.encode_command(Command.STOP)
    # whatever state the garbage left, a few good packets get through
    out = reader.feed(good * 100)
    assert out.count(good[3:-2]) >= 98


def test_wrap_delta15_takes_a_fast_simulators_step_as_motion_not_a_wrap():
    # AMRISim at 10x: 300 mm between two SIPs is 5922 units, more than the notes' 0x1000
    step = round(300 / 0.05066)
    assert p.wrap_delta15(step, 0) == step
    assert p.wrap_delta15((0x7FF0 + step) & 0x7FFF, 0x7FF0) == step
    assert p.wrap_delta15(0x7FF0, (0x7FF0 + step) & 0x7FFF) == -step
