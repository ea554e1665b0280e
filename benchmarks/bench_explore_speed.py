"""Wall time of ``aike explore --world W --json`` as a user runs it (a fresh process each time).

Usage: python benchmarks/bench_explore_speed.py [--repeat 5] [--out docs/EXPLORE_SPEED.md]
The issue's goal: `complex` under 3 s on a 2-core machine.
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

from aike_agent.bench import machine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default="docs/EXPLORE_SPEED.md")
    args = ap.parse_args()
    rows = []
    for world in ("gateway", "l-place", "complex"):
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
        rows.append((world, statistics.median(times), max(times), statistics.median(inner)))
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
