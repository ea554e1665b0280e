"""``aike explore`` end to end: the DESIGN.md contract (outputs, --json keys, exit codes)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from PIL import Image

from aike_agent.cli import main
from shared.rosmap import load_world, read_ros_map

ROOT = Path(__file__).resolve().parents[1]
CONTRACT_KEYS = {
    "world",
    "strategy",
    "seed",
    "steps",
    "distance_m",
    "sim_time_s",
    "wall_time_s",
    "accuracy",
    "coverage",
    "gateways",
}
OUTPUT_FILES = ("map.pgm", "map.yaml", "map.png", "acquisition.png", "trace.json")


def explore(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """Run ``aike explore ARGS`` in-process; return (exit status, stdout, stderr)."""
    try:
        rc = main(["explore", *args])
    except SystemExit as exc:  # argparse refuses a flag by exiting
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out, err


def one_json_object(stdout: str) -> dict[str, Any]:
    lines = [line for line in stdout.splitlines() if line.strip()]
    assert len(lines) == 1, stdout
    obj = json.loads(lines[0])
    assert isinstance(obj, dict)
    return obj


def check_outputs(out: Path, summary: dict[str, Any]) -> None:
    """The five files exist and keep the contract (robot frame, trinary PGM)."""
    for name in OUTPUT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert CONTRACT_KEYS <= summary.keys()
    meta = yaml.safe_load((out / "map.yaml").read_text())
    res = float(meta["resolution"])
    ox, oy = float(meta["origin"][0]), float(meta["origin"][1])
    with Image.open(out / "map.pgm") as img:
        assert img.format == "PPM" and img.mode == "L"  # Pillow reads PGM as its PPM format
        pixels = np.asarray(img)
        cols, rows = img.size
    # the robot frame: the start (0, 0) lies inside the map
    assert ox <= 0.0 < ox + cols * res and oy <= 0.0 < oy + rows * res
    assert set(np.unique(pixels).tolist()) <= {0, 205, 254}
    grid = read_ros_map(out / "map.yaml")
    assert grid.data.shape == (rows, cols)
    r, c = grid.world_to_cell(0.0, 0.0)
    assert grid.data[r, c] == 0.0  # the robot stood there: free
    with Image.open(out / "map.png") as png, Image.open(out / "acquisition.png") as acq:
        assert png.format == "PNG" and acq.format == "PNG"
    trace = json.loads((out / "trace.json").read_text())
    assert isinstance(trace, list) and len(trace) == summary["steps"] + 1
    assert {"step", "x", "y", "accuracy", "coverage"} <= trace[0].keys()
    assert trace[0]["x"] == 0.0 and trace[0]["y"] == 0.0


def test_explore_gateway_json_keeps_the_contract(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    rc, stdout, stderr = explore(capsys, "--world", "gateway", "--json", "--out", str(out))
    assert rc == 0, stderr
    s = one_json_object(stdout)
    # the default is the paper's rule (issue 9's aike rule is chosen by name until it is as
    # good on unseen rooms: tests/test_generalise.py)
    assert (s["world"], s["strategy"], s["seed"]) == ("gateway", "paper", 0)
    assert isinstance(s["steps"], int) and s["steps"] >= 1
    assert s["distance_m"] > 0 and s["sim_time_s"] > 0 and s["wall_time_s"] > 0
    assert 0.0 <= s["accuracy"] <= 1.0 and 0.0 <= s["coverage"] <= 1.0
    assert isinstance(s["gateways"], list)
    for g in s["gateways"]:
        assert {"x", "y", "width"} <= g.keys()
        assert 0.5 <= g["width"] <= 1.1
    check_outputs(out, s)


def test_explore_gateway_without_noise_is_accurate(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    rc, stdout, stderr = explore(
        capsys, "--world", "gateway", "--noise", "none", "--json", "--out", str(tmp_path)
    )
    assert rc == 0, stderr
    s = one_json_object(stdout)
    assert s["accuracy"] >= 0.9
    # the doorway (world (2.9, 3.6), start (1, 1)) is found, in the robot frame
    assert any(abs(g["x"] - 1.9) <= 0.3 and abs(g["y"] - 2.6) <= 0.3 for g in s["gateways"])


def test_explore_aike_reports_each_gateway_with_width_direction_and_confidence(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Issue 9: under the aike rule the JSON summary gives each gateway its centre, width, the
    heading across it out of the place (radians) and a confidence; the gateway world's one
    doorway lies north of the start room, so its way out is northwards."""
    args = "--world gateway --strategy aike --noise none --json --out".split()
    rc, stdout, stderr = explore(capsys, *args, str(tmp_path))
    assert rc == 0, stderr
    s = one_json_object(stdout)
    doors = [g for g in s["gateways"] if abs(g["x"] - 1.9) <= 0.3 and abs(g["y"] - 2.6) <= 0.3]
    assert len(doors) == 1, s["gateways"]
    for g in s["gateways"]:
        assert {"x", "y", "width", "direction", "confidence"} == g.keys()
        assert 0.5 <= g["width"] <= 3.0
        assert 0.0 <= g["confidence"] <= 1.0
    assert math.sin(doors[0]["direction"]) > 0.9


def test_explore_is_reproducible_with_a_seed(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    runs = []
    for name in ("a", "b"):
        rc, stdout, _ = explore(
            capsys,
            "--world",
            "l-place",
            "--seed",
            "3",
            "--max-steps",
            "8",
            "--json",
            "--out",
            str(tmp_path / name),
        )
        assert rc == 0
        runs.append(one_json_object(stdout))
    for key in ("steps", "distance_m", "sim_time_s", "accuracy", "coverage", "gateways"):
        assert runs[0][key] == runs[1][key], key
    assert (tmp_path / "a" / "map.pgm").read_bytes() == (tmp_path / "b" / "map.pgm").read_bytes()


@pytest.mark.parametrize("strategy", ["random", "frontier"])
def test_other_strategies_run_through_the_same_command(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, strategy: str
) -> None:
    rc, stdout, stderr = explore(
        capsys,
        "--world",
        "gateway",
        "--strategy",
        strategy,
        "--max-steps",
        "6",
        "--json",
        "--out",
        str(tmp_path),
    )
    assert rc == 0, stderr
    s = one_json_object(stdout)
    assert s["strategy"] == strategy and s["steps"] <= 6
    check_outputs(tmp_path, s)


def test_explore_from_a_pgm_file_with_a_start(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    # a user's own image: the built-in gateway's PGM, given with --resolution and --start
    world = load_world("gateway")
    pixels = np.where(world.occupied, 0, 254).astype(np.uint8)
    Image.fromarray(np.flipud(pixels)).save(tmp_path / "mine.pgm")
    start = "1.5,1.5"  # the image's origin is (0, 0): the built-in's start (1, 1) moves by 0.5
    rc, stdout, stderr = explore(
        capsys,
        "--world",
        str(tmp_path / "mine.pgm"),
        "--resolution",
        "0.05",
        "--start",
        start,
        "--max-steps",
        "5",
        "--json",
        "--out",
        str(tmp_path / "out"),
    )
    assert rc == 0, stderr
    s = one_json_object(stdout)
    check_outputs(tmp_path / "out", s)


def test_console_script_runs_in_a_subprocess(tmp_path: Path) -> None:
    exe = ROOT / ".venv" / "bin" / "aike"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "aike_agent.cli"]
    env = {k: v for k, v in os.environ.items() if k != "AIKE_DEBUG"}
    done = subprocess.run(
        [
            *cmd,
            "explore",
            "--world",
            "gateway",
            "--max-steps",
            "4",
            "--json",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=env,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    check_outputs(tmp_path, one_json_object(done.stdout))
    bad = subprocess.run(
        [*cmd, "explore", "--world", str(tmp_path / "missing.yaml"), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=env,
        check=False,
    )
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr
    assert bad.stdout == ""


# ------------------------------------------------------------------------------------------
# bad input: exit 2, one line on stderr, no traceback


def wall_point() -> str:
    """A point inside a wall of the gateway world (a cell far from any free cell)."""
    world = load_world("gateway")
    from scipy import ndimage

    depth = ndimage.distance_transform_edt(world.occupied)
    r, c = np.unravel_index(int(np.argmax(depth)), depth.shape)
    x = world.origin[0] + (c + 0.5) * world.resolution_m
    y = world.origin[1] + (r + 0.5) * world.resolution_m
    assert not world.is_free(x, y)
    return f"{x},{y}"


#: each bad invocation; "{tmp}" is the test's own directory, "{wall}" a point inside a wall
BAD_ARGS: dict[str, list[str]] = {
    "missing file": ["--world", "{tmp}/nope.yaml"],
    "missing image": ["--world", "{tmp}/nope.png"],
    "empty yaml": ["--world", "{tmp}/empty.yaml"],
    "empty pgm": ["--world", "{tmp}/empty.pgm"],
    "png that is no image": ["--world", "{tmp}/fake.png"],
    "yaml that is no map": ["--world", "{tmp}/junk.yaml"],
    "unknown built-in": ["--world", "atlantis"],
    "start inside a wall": ["--world", "gateway", "--start", "{wall}"],
    "start off the map": ["--world", "gateway", "--start", "100,100"],
    "start off the map, negative": ["--world", "gateway", "--start", "-50,-50"],
    "resolution 0": ["--world", "gateway", "--resolution", "0"],
    "resolution -1": ["--world", "{tmp}/fake.png", "--resolution", "-1"],
    "resolution nan": ["--world", "gateway", "--resolution", "nan"],
    "unknown strategy": ["--world", "gateway", "--strategy", "teleport"],
    "start not numbers": ["--world", "gateway", "--start", "abc"],
    "start three numbers": ["--world", "gateway", "--start", "1,2,3"],
    "start one number": ["--world", "gateway", "--start", "1,"],
    "start not finite": ["--world", "gateway", "--start", "nan,1"],
    "no world": [],
    "seed not a number": ["--world", "gateway", "--seed", "x"],
    "unknown noise": ["--world", "gateway", "--noise", "loud"],
    "negative max steps": ["--world", "gateway", "--max-steps", "-1"],
}


def bad_files(tmp: Path) -> None:
    (tmp / "empty.yaml").write_bytes(b"")
    (tmp / "empty.pgm").write_bytes(b"")
    (tmp / "fake.png").write_text("this is not an image\n")
    (tmp / "junk.yaml").write_bytes(b"\x00\x01\x02 not yaml: [")


@pytest.mark.parametrize("case", sorted(BAD_ARGS))
def test_bad_input_exits_2_with_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, case: str
) -> None:
    bad_files(tmp_path)
    wall = wall_point() if case == "start inside a wall" else ""
    args = [a.replace("{tmp}", str(tmp_path)).replace("{wall}", wall) for a in BAD_ARGS[case]]
    rc, stdout, stderr = explore(capsys, *args, "--json", "--out", str(tmp_path / "out"))
    assert rc == 2, (stdout, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr and "internal error" not in stderr
    assert lines[0].startswith("aike")
    assert stdout == ""
    assert not (tmp_path / "out" / "map.pgm").exists()
