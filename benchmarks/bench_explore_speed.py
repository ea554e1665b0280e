"""Wall time of ``aike explore --world W --json`` as a user runs it (a fresh process each time).

Usage: python benchmarks/bench_explore_speed.py [--repeat 5] [--out docs/EXPLORE_SPEED.md]
The issue's goal: `complex` under 3 s on a 2-core machine; issue 9: a 10 x 10 m room under 2 s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from aike_agent.bench import machine  # noqa: E402
from shared.grid import FREE, OCCUPIED, OccupancyGrid  # noqa: E402
from shared.rosmap import write_ros_map  # noqa: E402


def room_10x10(out: Path) -> str:
    """A bare 10 x 10 m room (0.2 m walls, 0.05 m/px) written as map_server YAML + PGM; its
    interior spans (0, 0)-(10, 10)."""
    res = 0.05
    n = int(round(10.4 / res))
    data = np.full((n, n), OCCUPIED, dtype=np.float32)
    w = int(round(0.2 / res))
    data[w:-w, w:-w] = FREE
    yaml_path, _ = write_ros_map(OccupancyGrid(data, res, (-0.2, -0.2)), out, "room10")
    return str(yaml_path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default="docs/EXPLORE_SPEED.md")
    args = ap.parse_args()
    rows = []
    plans = tempfile.TemporaryDirectory()
    room = room_10x10(Path(plans.name))
    worlds = [("gateway", []), ("l-place", []), ("complex", []), (room, ["--start", "5,5"])]
    for world, extra in worlds:
        times, inner = [], []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                out = subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "aike_agent.cli",
                        "explore",
                        "--world",
                        world,
                        *extra,
                        "--json",
                        "--out",
                        d,
                    ],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                times.append(time.perf_counter() - t0)
                inner.append(json.loads(out.stdout)["wall_time_s"])
        name = "room 10 x 10 m" if world == room else world
        rows.append((name, statistics.median(times), max(times), statistics.median(inner)))
        print(world, rows[-1])
    lines = [
        "# `aike explore` speed",
        "",
        f"Measured by `python benchmarks/bench_explore_speed.py --repeat {args.repeat}` "
        f"on: {machine()}.",
        "Whole command in a fresh process (imports, exploration, scoring, writing the five files).",
        "",
        "| world | median s | max s | exploration + scoring (median s) |",
        "|---|---|---|---|",
    ]
    lines += [f"| {w} | {m:.2f} | {mx:.2f} | {i:.2f} |" for w, m, mx, i in rows]
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
