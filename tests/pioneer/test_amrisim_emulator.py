"""The emulator's amrisim flavour against the recordings of AMRISim: sent the commands of a
recorded session on a stepped clock (no wall time), it answers within stated tolerances of what
AMRISim answered (packet layout, pose, heading, sonar, velocities, latency, timing)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aike_agent.robot.pioneer import protocol as p
from aike_agent.robot.pioneer.emulator import PioneerEmulator
from aike_agent.robot.sim import SimRobot
from shared.rosmap import load_world

from .replay import need_recordings, records, replay_into_emulator

START = (4.78, 3.72)  # the recordings' start, facing north


def _emulator(**kw) -> PioneerEmulator:
    d = need_recordings()
    world = load_world(str(d / "room.yaml"), None)
    return PioneerEmulator(
        SimRobot(world, START, noise="none", seed=0), model="pion1x", flavour="amrisim", **kw
    )


def _recorded(name: str) -> tuple[list[dict], list[p.SIP], list[dict]]:
    lines = list(records(need_recordings() / name))
    sips = [p.parse_sip(bytes.fromhex(r["hex"])[3:-2]) for r in lines if r.get("name") == "SIP"]
    stats = [r for r in lines if r.get("name") == "SIMSTAT"]
    return lines, sips, stats


@pytest.fixture(scope="module")
def scripted():
    lines, rec_sips, rec_stats = _recorded("amrisim_pion1x_scripted.jsonl")
    emu_sips, emu_stats, at_cmd = replay_into_emulator(_emulator(), lines)
    return lines, rec_sips, rec_stats, emu_sips, emu_stats, at_cmd


def test_the_scripted_session_has_the_recorded_packet_layout(scripted):
    _, rec, _, emu, emu_stats, _ = scripted
    assert abs(len(emu) - len(rec)) <= 1  # CLOSE ends the link at most one SIP apart
    assert len(emu_stats) == len(emu)  # SIM_STAT 2: a SIMSTAT before every SIP
    assert {s.type for s in emu} == {p.SIP_STOPPED}
    sizes = {len(s.encode()) for s in emu}
    assert sizes == {len(s.encode()) for s in rec} == {57, 36}
    assert all(s.extra == b"\x00\x00\x81\x00" and s.digin == s.digout == 255 for s in emu)
    assert all(s.control == 0 for s in emu)
    assert {s.flags for s in emu} == {s.flags for s in rec} == {0x1F, 0x01}
    # sonar off, then on: the first SIP after SONAR 1 claims its sonars and carries none
    off_rec = [i for i, s in enumerate(rec) if not s.sonars]
    off_emu = [i for i, s in enumerate(emu) if not s.sonars]
    assert abs(off_rec[0] - off_emu[0]) <= 1 and abs(off_rec[-1] - off_emu[-1]) <= 1
    assert sum(s.sonars_missing for s in emu) == sum(s.sonars_missing for s in rec) == 1


def test_the_scripted_session_moves_as_amrisim_did(scripted):
    _, rec, rec_stats, emu, emu_stats, _ = scripted
    n = min(len(rec), len(emu))
    dx = np.array([abs(p.wrap_delta15(a.x_raw, b.x_raw)) * 0.05066 for a, b in zip(
        rec[:n], emu[:n], strict=True)])
    dth = np.array([abs((a.th_raw - b.th_raw + 512) % 1024 - 512) * 360 / 1024 for a, b in zip(
        rec[:n], emu[:n], strict=True)])
    # the MOVE's braking differs a little mid-move (up to 41 mm), the end agrees within 2 mm
    assert np.median(dx) <= 2.0 and dx.max() <= 50.0 and dx[-1] <= 2.0
    # HEAD/DHEAD approach their goal at about the recorded rate: within 5 degrees on the way,
    # a degree at rest; the 4 s watchdog turn ends 3 degrees apart (latency at its ends)
    assert np.median(dth) <= 0.5 and dth.max() <= 5.0
    pairs = list(zip(rec[:n], emu[:n], strict=True))
    rot = np.array([abs(a.rotvel_x10 - b.rotvel_x10) for a, b in pairs])  # deg/s x 10
    wheels = np.array([max(abs(a.left_vel_raw - b.left_vel_raw),
                           abs(a.right_vel_raw - b.right_vel_raw)) for a, b in pairs])  # mm/s
    # no ramps on either side: half the SIPs agree exactly; the rest are proportional
    # approaches (HEAD, MOVE) a little apart
    assert np.median(rot) == 0 and np.median(wheels) == 0
    assert np.mean(rot <= 20) >= 0.9 and np.mean(wheels <= 10) >= 0.9
    # the true pose at the end, in the map frame
    last = rec_stats[-1]
    end = emu_stats[-1]
    assert math.hypot(end.true_x_mm - last["true_x"], end.true_y_mm - last["true_y"]) <= 25
    assert abs((end.true_th_deg - last["true_th"] + 180) % 360 - 180) <= 4


def test_the_scripted_sessions_sonar_is_a_ray_along_each_axis(scripted):
    _, rec, _, emu, _, _ = scripted
    diffs = []
    for a, b in zip(rec, emu, strict=False):
        if a.sonars and b.sonars:
            diffs += [abs(ra - rb) * 0.1734 for (_, ra), (_, rb) in zip(a.sonars, b.sonars,
                                                                     strict=True)]
    d = np.array(diffs)
    # the map's 5 cm cells and a sonar crossing a wall's end (the doorway) a cycle apart
    assert len(d) > 3500
    assert np.median(d) <= 20.0 and np.quantile(d, 0.9) <= 50.0


def test_commands_show_as_late_as_on_amrisim(scripted):
    lines, rec, _, emu, _, at_cmd = scripted
    rec_at = []
    count = 0
    for r in lines:
        if r.get("name") == "SIP":
            count += 1
        elif r["dir"] == "to_robot":
            rec_at.append(count)
    cmds = [r for r in lines if r["dir"] == "to_robot"]
    checked = 0
    for k, c in enumerate(cmds):
        if c["name"] not in ("VEL", "RVEL", "STOP") or rec_at[k] == 0:
            continue

        def first_change(sips: list[p.SIP], i0: int) -> int | None:
            base = sips[i0 - 1]
            for i in range(i0, min(i0 + 6, len(sips))):
                if (sips[i].left_vel_raw, sips[i].right_vel_raw) != (
                    base.left_vel_raw, base.right_vel_raw
                ):
                    return i - i0 + 1
            return None

        got_rec, got_emu = first_change(rec, rec_at[k]), first_change(emu, at_cmd[k])
        if got_rec is None:
            continue  # the command changed nothing (a repeated one)
        assert got_emu is not None and 2 <= got_emu <= 3 and abs(got_emu - got_rec) <= 1
        checked += 1
    assert checked >= 6


@pytest.mark.parametrize("name", ["amrisim_pion1x_probe.jsonl", "amrisim_pion1x_scripted.jsonl"])
def test_the_start_pose_readings_match_the_recording(name):
    lines, rec, _ = _recorded(name)
    emu, _, _ = replay_into_emulator(_emulator(), lines)
    first = dict(rec[0].sonars)
    mine = dict(emu[0].sonars)
    assert mine[0] == first[0] == 20185  # the west wall is out of range: exactly 3500 mm
    for i in range(1, 7):  # sonar 6 looks through the doorway, 1 and 5 at 1200 / cos 30
        assert abs(mine[i] - first[i]) * 0.1734 <= 30.0, i


def test_stepped_clock_handshake_timing():
    emu = _emulator()
    link = emu.connect_memory()
    reader = p.PacketReader()
    emu.feed(link, p.encode_command(0))
    assert emu.take(link) == b""  # the echo waits for the next update
    emu.step()
    assert reader.feed(emu.take(link)) == [b"\x00"]
    for cmd in (1, 2):
        emu.feed(link, p.encode_command(cmd))
        emu.step()
        got = reader.feed(emu.take(link))
        assert got and got[0][0] == cmd
    assert p.parse_sync2(got[0]) == ("AMRISim", "Pioneer", "pion1x")
    emu.feed(link, p.encode_command(1))  # OPEN
    emu.step()
    assert reader.feed(emu.take(link)) == []  # the first SIP comes at the second update
    emu.step()
    sips = [p.parse_sip(x) for x in reader.feed(emu.take(link))]
    assert len(sips) == 1 and len(sips[0].sonars) == 7
    emu.feed(link, p.encode_command(p.Command.CONFIG))
    config = reader.feed(emu.take(link))
    assert config[0][0] == p.CONFIG_PACKET and len(config[0]) == 121 and b"AMRISim" in config[0]
    emu.feed(link, p.encode_command(p.Command.CLOSE))
    emu.step()
    assert reader.feed(emu.take(link)) == []  # CLOSE ended the link


def test_faster_than_real_time_sips_cover_more_simulated_time():
    emu = _emulator(time_scale=4.0)
    assert emu.sip_wall_s == pytest.approx(0.1) and emu.sip_period_s == pytest.approx(0.4)
    assert emu.latency_ticks == 1  # as recorded at 4x: the next SIP shows the command
    slow = _emulator()
    assert slow.latency_ticks == 3
