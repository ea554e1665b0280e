"""The driver's decoder against every recorded session of AMRISim (and of the emulator):
no error, no dropped packet, the right units, and odometry that agrees with the simulator's
own true pose."""

from __future__ import annotations

import math

import pytest

from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.decoder import SipDecoder

from .replay import need_recordings, records, session_files

SESSIONS = session_files() or ["amrisim_pion1x_scripted.jsonl"]


def _decode(name: str) -> tuple[SipDecoder, p.PacketReader, list[dict], list[tuple]]:
    """Feed the robot's bytes of a session through the reader and the decoder; also pair
    each SIP's decoded pose with the SIMSTAT true pose sent just before it."""
    d = need_recordings()
    dec, reader = SipDecoder(), p.PacketReader()
    lines = list(records(d / name))
    sips = [r for r in lines if r.get("name") == "SIP"]
    pairs: list[tuple] = []
    for rec in lines:
        if rec["dir"] != "from_robot":
            continue
        for payload in reader.feed(bytes.fromhex(rec["hex"])):
            if payload[0] == 2:
                dec.set_model(*p.parse_sync2(payload))
            elif dec.handle(payload) and dec.last_simstat is not None:
                pairs.append((dec.odometer.pose(), dec.last_simstat))
    return dec, reader, sips, pairs


@pytest.mark.parametrize("name", SESSIONS)
def test_every_recorded_session_decodes_without_a_dropped_packet(name):
    dec, reader, sips, _ = _decode(name)
    assert reader.stats.dropped == 0 and reader.stats.garbage_bytes == 0
    assert dec.bad_sips == 0 and dec.unknown_packets == 0
    assert dec.sip_count == len(sips) > 0
    assert dec.sonarless_sips == sum(bool(s.get("malformed")) for s in sips)
    if name.startswith("amrisim_"):
        assert dec.simulator == "AMRISim" and dec.vel_conv == 1.0
    if "pion1x" in name and name.startswith("amrisim_"):
        assert dec.no_echo_mm == 3500.0
        assert dec.sonars[0].y_m == pytest.approx(0.13)


def test_amrisim_no_echo_is_no_reading_and_a_real_echo_keeps_its_range():
    dec, *_ = _decode("amrisim_pion1x_probe.jsonl")
    assert dec.range_m(20185) is None  # 3500.08 mm: the pion1x's "no echo"
    assert dec.range_m(6863) == pytest.approx(1.190, abs=0.001)  # the north wall
    assert dec.range_m(20185 - 12) == pytest.approx(3.498, abs=0.001)
    readings = {r.index: r.range_m for r in dec.latest.values()}
    assert readings[0] is None  # the west wall is 4.08 m away, out of range


def test_amrisim_p3dx_keeps_its_own_table_and_five_metre_no_echo():
    dec, *_ = _decode("amrisim_p3dx_probe.jsonl")
    assert dec.table is p.P3DX and dec.no_echo_mm == p.NO_ECHO_MM
    assert dec.latest[0].range_m == pytest.approx(4.024, abs=0.002)


def test_amrisim_wheel_speeds_are_plain_mm_per_s():
    d = need_recordings()
    dec = SipDecoder()
    dec.set_model("AMRISim", "Pioneer", "pion1x")
    vel200 = next(
        r for r in records(d / "amrisim_pion1x_scripted.jsonl")
        if r.get("name") == "SIP" and r["lvel"] == 200
    )
    dec.handle(bytes.fromhex(vel200["hex"])[3:-2])
    assert dec.wheel_velocities_mm_s() == (200.0, 200.0)


def test_scripted_session_odometry_follows_the_simulators_true_pose():
    # the robot starts at (4780, 3720) mm facing north, as the odometry frame does
    _, _, _, pairs = _decode("amrisim_pion1x_scripted.jsonl")
    assert len(pairs) > 500
    worst_xy = worst_th = 0.0
    for (x, y, th), st in pairs:
        tx, ty = (st.true_x_mm - 4780) / 1000.0, (st.true_y_mm - 3720) / 1000.0
        worst_xy = max(worst_xy, math.hypot(x - tx, y - ty))
        d = math.degrees(th) - st.true_th_deg
        worst_th = max(worst_th, abs((d + 180.0) % 360.0 - 180.0))
    # the true pose comes in whole mm and whole degrees, the odometry in 0.05 mm and 0.35 deg
    # units; over 1 m and a full turn the simulator's odometry error stays under 2 mm
    assert worst_xy < 0.005 and worst_th < 1.0
