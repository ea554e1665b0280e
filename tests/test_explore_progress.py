"""``aike explore``'s progress (issue 15, item 4): the step of the budget, the wall time
elapsed and the time expected to the end, on stderr, for the built-in simulator and for a
Pioneer (its emulator); plain lines for a log file, a bar on a terminal; ``--json`` keeps
stdout one JSON object. The in-process runs read an injected clock, so their numbers follow
from it; the subprocess runs read the wall clock and are checked for form only."""

from __future__ import annotations

import json
import os
import pty
import re
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

from aike_agent import explore_cli
from aike_agent.cli import main
from aike_agent.explorer import AUTO_MAX_STEPS
from tests.pioneer_sim import pioneer_sim

PREFIX = "aike explore: "
HMS = r"(\d+):(\d\d):(\d\d)"
STEP_LINE = re.compile(
    rf"^{PREFIX}step (\d+) of at most (\d+)( \(safety net\))?, elapsed {HMS}"
    rf"(?:, ([\d.]+) s a step, expected at most {HMS} more \({HMS} in all\))?"
)
ENDED_LINE = re.compile(rf"^{PREFIX}ended at step (\d+), elapsed {HMS}")


def seconds(h: str, m: str, s: str) -> int:
    return int(h) * 3600 + int(m) * 60 + int(s)


def step_lines(stderr: str) -> list[dict[str, Any]]:
    """The progress lines of ``stderr``: step, budget, elapsed, per step, left, in all."""
    out = []
    for line in stderr.splitlines():
        m = STEP_LINE.match(line)
        if m is None:
            continue
        g = m.groups()
        out.append(
            {
                "step": int(g[0]),
                "budget": int(g[1]),
                "safety_net": g[2] is not None,
                "elapsed": seconds(*g[3:6]),
                "per_step": None if g[6] is None else float(g[6]),
                "left": None if g[7] is None else seconds(*g[7:10]),
                "in_all": None if g[10] is None else seconds(*g[10:13]),
            }
        )
    return out


class TickClock:
    """A clock that moves on ``tick`` seconds each time it is read."""

    def __init__(self, tick: float) -> None:
        self.tick = tick
        self.now = 1000.0

    def __call__(self) -> float:
        self.now += self.tick
        return self.now


def explore(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    rc = main(["explore", *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_a_log_gets_a_line_a_step_with_elapsed_and_expected_time(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """stderr is no terminal here (captured) and there is no --json: plain lines. The clock
    moves 30 s a read, the progress reads it once at the start and once a step: step k comes
    30 (k + 1) s after the start and 30 s after the one before, so the mean is 30 s a step and
    the time expected to the end of a 5-step budget is 30 (5 - k) s."""
    monkeypatch.setattr(explore_cli, "_clock", TickClock(30.0))
    budget = 5
    rc, stdout, stderr = explore(
        capsys, "--world", "gateway", "--max-steps", str(budget), "--out", str(tmp_path)
    )
    assert rc == 0, stderr
    lines = step_lines(stderr)
    assert [ln["step"] for ln in lines] == list(range(budget + 1)), stderr
    for ln in lines:
        k = ln["step"]
        assert ln["budget"] == budget and not ln["safety_net"]
        assert ln["elapsed"] == 30 * (k + 1)
        if k == 0:  # no step timed yet: no expectation
            assert ln["per_step"] is None and ln["left"] is None
            continue
        assert ln["per_step"] == pytest.approx(30.0)
        assert ln["left"] == 30 * (budget - k)
        assert ln["in_all"] == ln["elapsed"] + ln["left"]
    assert "upper bound" in stderr  # the budget is at most: the place may be done first
    ended = [m for m in map(ENDED_LINE.match, stderr.splitlines()) if m]
    assert len(ended) == 1 and int(ended[0].group(1)) == budget
    assert PREFIX not in stdout  # the progress is on stderr; stdout has the summary
    assert "gateway paper: 5 steps" in stdout


def test_lines_come_at_most_once_an_interval(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fast robot (4 s a step on this clock) gets a line every PROGRESS_EVERY_S, not a
    line a step; the log still ends on the last step."""
    monkeypatch.setattr(explore_cli, "_clock", TickClock(4.0))
    rc, _, stderr = explore(
        capsys, "--world", "gateway", "--max-steps", "12", "--out", str(tmp_path)
    )
    assert rc == 0, stderr
    lines = step_lines(stderr)
    steps = [ln["step"] for ln in lines]
    assert steps[0] == 0 and steps == sorted(set(steps)) and len(steps) < 13, stderr
    gaps = [b["elapsed"] - a["elapsed"] for a, b in zip(lines, lines[1:], strict=False)]
    assert gaps and min(gaps) >= explore_cli.PROGRESS_EVERY_S
    ended = [m for m in map(ENDED_LINE.match, stderr.splitlines()) if m]
    assert [int(m.group(1)) for m in ended] == [12]


def test_json_keeps_stdout_one_object_with_or_without_progress(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(explore_cli, "_clock", TickClock(30.0))
    # --json alone: no progress (a script reads stdout, perhaps with stderr merged into it)
    rc, stdout, stderr = explore(
        capsys, "--world", "gateway", "--max-steps", "3", "--json", "--out", str(tmp_path / "a")
    )
    assert rc == 0, stderr
    assert json.loads(stdout)["steps"] == 3 and len(stdout.strip().splitlines()) == 1
    assert step_lines(stderr) == []
    # asked for, the progress goes to stderr and stdout is still the one JSON object
    rc, stdout, stderr = explore(
        capsys, "--world", "gateway", "--max-steps", "3", "--json", "--progress", "lines",
        "--out", str(tmp_path / "b"),
    )  # fmt: skip
    assert rc == 0, stderr
    assert len(stdout.strip().splitlines()) == 1
    assert json.loads(stdout)["steps"] == 3
    assert [ln["step"] for ln in step_lines(stderr)] == [0, 1, 2, 3]


def test_the_automatic_budget_is_said_to_be_a_safety_net(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without --max-steps the explorer's budget grows with the place mapped, up to
    AUTO_MAX_STEPS: the progress counts to that cap, says its times are upper bounds, and the
    run ends (the place done) long before it."""
    monkeypatch.setattr(explore_cli, "_clock", TickClock(30.0))
    rc, _, stderr = explore(capsys, "--world", "gateway", "--noise", "none", "--out", str(tmp_path))
    assert rc == 0, stderr
    assert "safety net" in stderr.splitlines()[0] and "upper bounds" in stderr.splitlines()[0]
    lines = step_lines(stderr)
    assert lines and all(ln["budget"] == AUTO_MAX_STEPS and ln["safety_net"] for ln in lines)
    for ln in lines[1:]:
        assert ln["left"] == 30 * (AUTO_MAX_STEPS - ln["step"])
    steps = len(json.loads((tmp_path / "trace.json").read_text())) - 1
    ended = [m for m in map(ENDED_LINE.match, stderr.splitlines()) if m]
    assert [int(m.group(1)) for m in ended] == [steps] and steps < AUTO_MAX_STEPS


def test_bad_progress_interval_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc, stdout, stderr = explore(capsys, "--world", "gateway", "--progress-every", "-1")
    assert rc == 2 and stdout == ""
    assert len(stderr.strip().splitlines()) == 1 and "--progress-every" in stderr


# --- real processes, the wall clock: form only ----------------------------------------------


def _aike(*args: str) -> list[str]:
    return [sys.executable, "-m", "aike_agent.cli", *args]


def check_form(stderr: str, budget: int) -> None:
    """Every step 0..budget has a line, in order, each with its elapsed time, and each after
    step 0 with an expected time; the log ends on the run's end."""
    lines = step_lines(stderr)
    assert [ln["step"] for ln in lines] == list(range(budget + 1)), stderr
    assert all(ln["budget"] == budget for ln in lines)
    # wall-clock: the printed elapsed times only in order (the line's form), no bound on them
    elapsed = [ln["elapsed"] for ln in lines]
    # wall-clock: an order of the printed times, not a duration asserted
    assert elapsed == sorted(elapsed)
    assert all(ln["left"] is not None and ln["in_all"] is not None for ln in lines[1:])
    assert ENDED_LINE.match(stderr.strip().splitlines()[-1]), stderr


def test_a_log_file_of_a_real_process_shows_progress(tmp_path: Path) -> None:
    log = tmp_path / "explore.log"
    with log.open("w") as err:
        done = subprocess.run(
            _aike("explore", "--world", "gateway", "--max-steps", "3", "--progress-every", "0",
                  "--out", str(tmp_path / "out")),
            stdout=subprocess.PIPE, stderr=err, text=True, timeout=300, check=False,
        )  # fmt: skip
    assert done.returncode == 0, log.read_text()
    check_form(log.read_text(), 3)


def test_through_the_pioneer_emulator_the_progress_is_the_same(tmp_path: Path) -> None:
    """``--robot pioneer:...``: the emulator (``aike pioneer-sim``) in a subprocess, the
    explore with --json and the progress asked for: stdout one JSON object, stderr the lines."""
    with pioneer_sim("gateway") as url:
        done = subprocess.run(
            _aike("explore", "--world", "gateway", "--robot", f"pioneer:{url}", "--max-steps",
                  "2", "--json", "--progress", "lines", "--progress-every", "0",
                  "--out", str(tmp_path)),
            capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["steps"] == 2 and len(done.stdout.strip().splitlines()) == 1
    check_form(done.stderr, 2)


def test_on_a_terminal_the_bar_shows_elapsed_and_expected_time(tmp_path: Path) -> None:
    """stderr on a pseudo-terminal: the default progress is the bar, which shows the step of
    the budget, the elapsed time and the time left (at most)."""
    master, slave = pty.openpty()
    chunks: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # the terminal closed
                return
            if not data:
                return
            chunks.append(data)

    env = dict(os.environ, COLUMNS="200", TERM="xterm")
    proc = subprocess.Popen(
        _aike("explore", "--world", "gateway", "--max-steps", "8", "--out", str(tmp_path)),
        stdout=subprocess.PIPE, stderr=slave, text=True, env=env,
    )  # fmt: skip
    os.close(slave)
    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        stdout, _ = proc.communicate(timeout=300)
    finally:
        reader.join(timeout=10)
        os.close(master)
    assert proc.returncode == 0
    screen = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", b"".join(chunks).decode(errors="replace"))
    frames = re.findall(rf"(\d+)/8\s+elapsed {HMS}  at most {HMS} left  [\d.]+ s/step", screen)
    assert frames, screen
    shown = [int(f[0]) for f in frames]
    assert shown == sorted(shown) and shown[-1] >= 1
    assert "gateway paper: 8 steps" in stdout  # the summary stays on stdout
