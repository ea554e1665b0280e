"""The Pioneer commands, and ``aike explore`` end to end through the emulator's TCP and pty."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from aike_agent.cli import main

from .replay import need_recordings

# A partial run, without noise on either side, so that both explore the same room from the
# same pose with the same sonar: the driver ends each motion on the reported pose (within 1
# degree and 5 mm, whatever the latency the machine's load adds), so the maps differ only by
# that. The emulator sends a SIP every 10 ms of wall time (100 ms simulated), slow enough for a
# loaded machine to answer each, and the driver measures the latency it sees.
# Eight steps: at four the two runs were 0.12 apart (0.27 vs 0.395), and that is the path, not
# the link. The explorer's direction choices are ties on its 0.1 m lattice with the robot on a
# cell boundary: the in-process robot's own choices change with a 0.1 mm offset of its
# odometry (4 steps: 0.386 to 0.395, 6 steps: 0.386 to 0.516, for offsets of -0.1, 0, +0.1
# and +3 mm), and the driver, which ends a move within 5 mm and a turn within 1 degree, stood
# 3 mm east after its first move where the in-process robot stood 1.7e-15 m west, so it turned
# west, not east. At eight steps the maps agree within ACCURACY_TOLERANCE.
EXPLORE_STEPS = 8
TIME_SCALE = "10"
ACCURACY_TOLERANCE = 0.1  # the maps differ where a sonar meets a wall near its echo limit
ROOM_STEPS = 3
ROOM_TOLERANCE = 0.05  # the bound for the recorded room (ray sonar)


def _aike(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aike_agent.cli", *args],
        capture_output=True, text=True, timeout=timeout, check=False,
    )


class _Sim:
    """``aike pioneer-sim`` in a subprocess; reads its TCP URL and pty path."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "aike_agent.cli", "pioneer-sim", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        self.url = self.pty = None
        assert self.proc.stdout is not None
        killer = threading.Timer(30.0, self.proc.kill)  # bounded: a hung start fails the test
        killer.start()
        try:
            for line in self.proc.stdout:  # ends at EOF if the process dies
                if line.startswith("listening "):
                    self.url = line.split()[1]
                elif line.startswith("pty "):
                    self.pty = line.split()[1]
                if self.url is not None and (self.pty is not None or "--pty" not in args):
                    break
        finally:
            killer.cancel()
        assert self.url is not None, "pioneer-sim did not start"

    def stop(self) -> int:
        """SIGTERM, as a service manager would; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=10)
        finally:
            for f in (self.proc.stdout, self.proc.stderr):
                if f is not None:
                    f.close()


def _in_process(tmp: Path, *world: str, steps: int = EXPLORE_STEPS) -> float:
    out = _aike("explore", *world, "--noise", "none", "--max-steps", str(steps),
                "--json", "--out", str(tmp))
    assert out.returncode == 0, out.stderr
    return float(json.loads(out.stdout)["accuracy"])


def _through(sim: _Sim, target: str, tmp: Path, *world: str, steps: int = EXPLORE_STEPS) -> dict:
    try:
        out = _aike("explore", *world, "--robot", f"pioneer:{target}", "--max-steps",
                    str(steps), "--json", "--out", str(tmp), timeout=400.0)
        assert out.returncode == 0, out.stderr
        return dict(json.loads(out.stdout))
    finally:
        assert sim.stop() == 0  # SIGTERM stops the emulator cleanly


@pytest.fixture(scope="module")
def in_process_accuracy(tmp_path_factory) -> float:
    return _in_process(tmp_path_factory.mktemp("in-process"), "--world", "gateway")


@pytest.mark.parametrize("link", ["tcp", "pty"])
def test_explore_through_the_emulator_matches_the_in_process_simulator(
    link, tmp_path, in_process_accuracy
):
    sim = _Sim("--world", "gateway", "--port", "0", "--time-scale", TIME_SCALE, "--pty",
               "--noise", "none")
    target = sim.url if link == "tcp" else sim.pty
    assert target is not None
    summary = _through(sim, target, tmp_path, "--world", "gateway")
    assert summary["steps"] == EXPLORE_STEPS
    assert summary["noise"] is None  # the simulator's noise model is not the Pioneer's
    assert summary["accuracy"] == pytest.approx(in_process_accuracy, abs=ACCURACY_TOLERANCE)
    assert (tmp_path / "map.pgm").exists() and (tmp_path / "trace.json").exists()


def test_explore_of_the_recorded_room_through_the_amrisim_flavour(tmp_path):
    d = need_recordings()
    room = ["--world", str(d / "room.yaml"), "--start", "4.78,3.72"]
    expected = _in_process(tmp_path / "in-process", *room, steps=ROOM_STEPS)
    # AMRISim at 10x as recorded: each SIP covers 1 s of simulated motion, here every 20 ms
    # (AMRISim: 100 ms), time enough for a loaded machine to answer each
    sim = _Sim(*room, "--port", "0", "--flavour", "amrisim", "--model", "pion1x",
               "--noise", "none", "--time-scale", "50", "--sip-interval", "0.02")
    assert sim.url is not None
    summary = _through(sim, sim.url, tmp_path / "emulated", *room, steps=ROOM_STEPS)
    assert summary["steps"] == ROOM_STEPS
    assert summary["accuracy"] == pytest.approx(expected, abs=ROOM_TOLERANCE)


def test_probe_prints_identity_battery_pose_and_sonars(make_emulator, capsys):
    emu = make_emulator()
    assert main(["pioneer", "probe", emu.url, "--cycles", "2"]) == 0
    text = capsys.readouterr().out
    assert "AIKE emulator" in text and "pion1m" in text and "13.0 V" in text
    assert "sonar ranges" in text and "odometry" in text
    assert main(["pioneer", "probe", emu.url, "--cycles", "3", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["subclass"] == "pion1m" and len(got["cycles"]) == 3
    assert all(len(c["sonar_m"]) == 7 for c in got["cycles"])
    assert emu.closes == 2


def test_probe_of_a_dead_port_is_one_line_and_exit_1(capsys):
    assert main(["pioneer", "probe", "socket://127.0.0.1:1"]) == 1
    err = capsys.readouterr().err.strip()
    assert "cannot open" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(
    "args",
    [
        ["--world", "no-such-world"],
        ["--world", "gateway", "--start", "0,0"],
        ["--world", "gateway", "--time-scale", "0"],
        ["--world", "gateway", "--drop-bytes", "2"],
        ["--world", "gateway", "--no-tcp"],
    ],
)
def test_pioneer_sim_bad_arguments_exit_2_with_one_line(args, capsys):
    assert main(["pioneer-sim", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("aike: error:") and len(err.splitlines()) == 1


def test_pioneer_sim_serves_until_sim_exit(tmp_path):
    from aike_agent.robot.pioneer import PioneerRobot

    sim = _Sim("--world", "gateway", "--port", "0", "--time-scale", "5", "--flavour",
               "mobilesim", "--model", "p3dx")
    try:
        assert sim.url is not None
        robot = PioneerRobot.connect(sim.url)
        assert robot.mobilesim and robot.info.subclass == "p3dx"
        robot.sim_exit()
        robot.close()
        assert sim.proc.wait(timeout=10) == 0
    finally:
        sim.stop()
