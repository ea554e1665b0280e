"""``pike demo`` on a map file, with and without ``--start``: it says where the robots stand,
every command it prints works when pasted into a shell, and it cleans up after itself.
Also ``World.open_spot``, which picks the start when a world names none."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pike_server.demo import free_port
from shared.rosmap import load_world
from shared.world import World

RES = 0.05
#: A bound on a hang (a demo that never prints or never stops), not a figure under test:
#: generous, for a loaded 2-core machine.
HANG_S = 600.0


def _plan(tmp_path: Path) -> Path:
    """A 7 x 4 m room with a door into a 1.5 x 1.5 m closet, inside a solid outside: the
    picture convention of a floor plan (white free, black wall)."""
    px = np.zeros((120, 200), np.uint8)  # rows top-down, as in an image
    px[20:100, 20:160] = 255  # the room: x 1..8 m, y 1..5 m
    px[20:50, 165:195] = 255  # the closet
    px[30:42, 160:165] = 255  # a 0.6 m door between them
    path = tmp_path / "plan.png"
    Image.fromarray(px).save(path)
    return path


def test_open_spot_lies_in_the_largest_room_clear_of_walls(tmp_path: Path) -> None:
    world = load_world(str(_plan(tmp_path)), RES)
    x, y = world.open_spot()
    # the room spans x 1..8, y 1..5 (image rows count from the top, the map from the bottom)
    assert 1.0 + 0.6 <= x <= 8.0 - 0.6 and 1.0 + 0.6 <= y <= 5.0 - 0.6, (x, y)
    assert world.clearance_ok(x, y, 0.6)


def test_open_spot_lies_in_the_largest_room_not_the_closet_at_the_centre() -> None:
    """Two 10 x 2 m corridors joined only through a 1.6 x 1.6 m closet between them, by a
    0.9 m door each: the centre of all the free space lies in the closet, but a fleet set
    down there (three robots in 2.6 m²) maps the closet and little else; the dock is in a
    corridor (a room either side of a doorway is a room of its own)."""
    occupied = np.ones((int(6.4 / RES), int(10.4 / RES)), bool)  # x -0.2..10.2, y -0.2..6.2

    def free(x0: float, x1: float, y0: float, y1: float) -> None:
        occupied[round((y0 + 0.2) / RES):round((y1 + 0.2) / RES),
                 round((x0 + 0.2) / RES):round((x1 + 0.2) / RES)] = False

    free(0.0, 10.0, 0.0, 2.0)  # the south corridor
    free(0.0, 10.0, 4.2, 6.2 - 0.2)  # the north corridor
    free(4.2, 5.8, 2.3, 3.9)  # the closet
    free(4.55, 5.45, 2.0, 2.3)  # its door to the south corridor
    free(4.55, 5.45, 3.9, 4.2)  # and to the north one
    world = World(occupied, RES, origin=(-0.2, -0.2))
    x, y = world.open_spot()
    assert y < 2.0 - 0.6 or y > 4.2 + 0.6, (x, y)
    assert world.clearance_ok(x, y, 0.6)


def test_open_spot_in_a_world_too_narrow_for_a_robot_is_a_clear_error() -> None:
    occupied = np.ones((40, 40), bool)
    occupied[20, 5:35] = False  # a slit one cell wide
    with pytest.raises(ValueError, match="no spot a robot fits"):
        World(occupied, RES).open_spot()


def _run_demo(args: list[str], env: dict[str, str]) -> tuple[subprocess.Popen[str], list[str]]:
    proc = subprocess.Popen(
        [str(Path(sys.executable).parent / "pike"), "demo", *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        lines.extend(proc.stdout)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    proc.reader = reader  # type: ignore[attr-defined]
    return proc, lines


def _wait_for(proc: subprocess.Popen[str], lines: list[str], text: str) -> str:
    deadline = time.monotonic() + HANG_S
    while text not in "".join(lines):
        if proc.poll() is not None or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    out = "".join(lines)
    assert text in out, out
    return out


def _clean_env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIKE_")}
    env["PYTHONUNBUFFERED"] = "1"
    env["HOME"] = str(tmp_path / "home")  # no operator key lying in the user's data dir
    env["TMPDIR"] = str(tmp_path / "tmp")
    (tmp_path / "tmp").mkdir()
    return env


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(HANG_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)
    proc.reader.join(30.0)  # type: ignore[attr-defined]
    assert proc.stdout is not None
    proc.stdout.close()


def test_demo_on_a_map_file_picks_a_dock_and_its_printed_commands_work(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    env = _clean_env(tmp_path)
    port = free_port()
    proc, lines = _run_demo(["--world", str(plan), "--port", str(port), "--speed", "max",
                             "--agents", "2"], env)
    try:
        text = _wait_for(proc, lines, "Ctrl-C")
        m = re.search(r"docked at ([-\d.]+),([-\d.]+) \(picked", text)
        assert m, text
        assert load_world(str(plan), RES).clearance_ok(float(m[1]), float(m[2]), 0.3)
        assert f"http://127.0.0.1:{port}/ " in text  # the dashboard
        export = next(ln.strip() for ln in text.splitlines() if ln.strip().startswith("export "))
        pasted = [ln.strip() for ln in text.splitlines()
                  if ln.strip().endswith((" agents", " places"))]
        assert len(pasted) == 2, text
        for command in pasted:
            # pasted into a fresh shell that knows nothing but what the demo printed
            done = subprocess.run(["bash", "-c", f"{export}\n{command}"], env=env,
                                  capture_output=True, text=True, timeout=HANG_S)
            assert done.returncode == 0, (command, done.stdout, done.stderr)
        assert "2 agents" in subprocess.run(
            ["bash", "-c", f"{export}\n{pasted[0]}"], env=env, capture_output=True,
            text=True, timeout=HANG_S).stdout
        scratch = re.search(r"the map library lives in (\S+) and is deleted", text)
        assert scratch, text
        assert Path(scratch[1]).is_dir()
    finally:
        _stop(proc)
    rest = "".join(lines)
    assert proc.returncode == 0, rest
    assert "Traceback" not in rest
    assert not Path(scratch[1]).exists(), "the demo left its scratch library behind"
    assert "{" not in rest.split("Ctrl-C stops everything", 1)[-1]  # no raw Python dict


def test_demo_with_start_docks_there(tmp_path: Path) -> None:
    plan = _plan(tmp_path)
    env = _clean_env(tmp_path)
    proc, lines = _run_demo(["--world", str(plan), "--start", "3,2.5", "--port",
                             str(free_port()), "--speed", "max", "--agents", "1"], env)
    try:
        text = _wait_for(proc, lines, "Ctrl-C")
        assert "docked at 3,2.5 (--start)" in text, text
        # Ctrl-C once the fleet is done, while the demo only waits for it: that wait once
        # blocked untimed, and a signal the kernel gave another thread never ended it
        _wait_for(proc, lines, "exploration finished")
    finally:
        _stop(proc)
    assert proc.returncode == 0, "".join(lines)
    assert "Traceback" not in "".join(lines)


@pytest.mark.parametrize("start, why", [("0.2,0.2", "not 0.3 m clear"),
                                        ("3;2", "give X,Y in metres")])
def test_demo_with_a_bad_start_says_why_in_one_line(tmp_path: Path, start: str,
                                                    why: str) -> None:
    done = subprocess.run(
        [str(Path(sys.executable).parent / "pike"), "demo", "--world", str(_plan(tmp_path)),
         "--start", start, "--port", str(free_port())],
        env=_clean_env(tmp_path), capture_output=True, text=True, timeout=HANG_S,
    )
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert why in done.stderr and "Traceback" not in done.stderr + done.stdout, done.stderr


def test_demo_with_a_step_budget_below_one_says_why_in_one_line(tmp_path: Path) -> None:
    # the budget is each place's; none at all would end every exploration before its first move
    done = subprocess.run(
        [str(Path(sys.executable).parent / "pike"), "demo", "--world", str(_plan(tmp_path)),
         "--max-steps", "0", "--port", str(free_port())],
        env=_clean_env(tmp_path), capture_output=True, text=True, timeout=HANG_S,
    )
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "--max-steps must be at least 1" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr + done.stdout

