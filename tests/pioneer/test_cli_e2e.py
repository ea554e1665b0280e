"""The Pioneer commands, and ``aike explore`` end to end through the emulator's TCP and pty."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading

import pytest

from aike_agent.cli import main

# a partial run (a full run takes about two minutes); part-way, accuracy
# varies by about +-0.06 between random draws, so the tolerance is 0.1
EXPLORE_STEPS = 8
TIME_SCALE = "40"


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


@pytest.fixture(scope="module")
def in_process_accuracy(tmp_path_factory) -> float:
    out_dir = tmp_path_factory.mktemp("in-process")
    out = _aike("explore", "--world", "gateway", "--max-steps", str(EXPLORE_STEPS), "--json",
                "--out", str(out_dir))
    assert out.returncode == 0, out.stderr
    return float(json.loads(out.stdout)["accuracy"])


@pytest.mark.parametrize("link", ["tcp", "pty"])
def test_explore_through_the_emulator_matches_the_in_process_simulator(
    link, tmp_path, in_process_accuracy
):
    sim = _Sim("--world", "gateway", "--port", "0", "--time-scale", TIME_SCALE, "--pty")
    try:
        target = sim.url if link == "tcp" else sim.pty
        out = _aike("explore", "--world", "gateway", "--robot", f"pioneer:{target}",
                    "--max-steps", str(EXPLORE_STEPS), "--json", "--out", str(tmp_path))
        assert out.returncode == 0, out.stderr
        summary = json.loads(out.stdout)
        assert summary["steps"] == EXPLORE_STEPS
        # the same accuracy as in process, up to the noise of a different random draw
        assert summary["accuracy"] == pytest.approx(in_process_accuracy, abs=0.1)
        assert (tmp_path / "map.pgm").exists() and (tmp_path / "trace.json").exists()
    finally:
        assert sim.stop() == 0  # SIGTERM stops the emulator cleanly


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
        robot = PioneerRobot.connect(sim.url)
        assert robot.mobilesim and robot.info.subclass == "p3dx"
        robot.sim_exit()
        robot.close()
        assert sim.proc.wait(timeout=10) == 0
    finally:
        sim.stop()
