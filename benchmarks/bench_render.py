"""How long drawing map pictures takes: the office's map with a 200-point path and its doorways
(``render_map_png``) and an acquisition plot (``render_acquisition_png``), the pictures
``aike explore`` and the paper benchmark write. The goal is under a second for both together
on a 2-core machine; it lives here, not in a timed test (tests do not measure wall time).

Usage: python benchmarks/bench_render.py [--repeats 5] [--out docs/RENDER_SPEED.md]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from shared.grid import FREE, OCCUPIED, OccupancyGrid  # noqa: E402
from shared.machine import describe  # noqa: E402
from shared.render import render_acquisition_png, render_map_png  # noqa: E402
from shared.rosmap import load_world, world_doors  # noqa: E402

GOAL_S = 1.0


def once(out: Path) -> float:
    """Seconds to draw both pictures once."""
    world = load_world("office")
    grid = OccupancyGrid(np.where(world.occupied, OCCUPIED, FREE), world.resolution_m,
                         world.origin)
    path = np.column_stack([np.linspace(1, 13, 200), np.full(200, 0.8)])
    t0 = time.perf_counter()
    render_map_png(grid, out / "o.png", path_xy=path, gateways=world_doors("office"))
    render_acquisition_png({"aike": [(i, i / 40) for i in range(41)]}, out / "a.png")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="docs/RENDER_SPEED.md")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        times = [once(Path(d)) for _ in range(args.repeats)]
    med, worst = statistics.median(times), max(times)
    lines = [
        "# Drawing map pictures",
        "",
        f"Measured by `python benchmarks/bench_render.py --repeats {args.repeats}` on: "
        f"{describe()}.",
        "The office's map with a 200-point path and its doorways, and an acquisition plot, "
        f"drawn {args.repeats} times. Goal: under {GOAL_S:.1f} s for both.",
        "",
        "| median (s) | slowest (s) | goal met (median) |",
        "|---|---|---|",
        f"| {med:.3f} | {worst:.3f} | {'yes' if med < GOAL_S else 'no'} |",
    ]
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
