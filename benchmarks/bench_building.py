"""Building exploration with 1, 2 and 3 agents: the built-in office, a PIKE server on SQLite in
a thread, simulated agents sharing one world at full speed.

Usage: python benchmarks/bench_building.py [--seeds 4] [--out docs/BUILDING_BENCH.md]
Reports simulated robot time (the longest-running agent's clock: what the fleet's exploration
would take on real Pioneers), wall time, places and linked gateways, and the merged map's
accuracy over the whole building (the paper's metric, every place connected to the start).
Runs with several agents differ with the threads' timing even on one seed, so each row gives
the mean and the range over the runs.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aike_agent.bench import machine  # noqa: E402
from aike_agent.client import PikeClient  # noqa: E402
from pike_server.app import create_app  # noqa: E402
from pike_server.demo import DemoFleet, ServerThread  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared.accuracy import accuracy  # noqa: E402
from shared.grid import OccupancyGrid  # noqa: E402
from shared.rosmap import load_world  # noqa: E402

OP = "op-key-for-the-building-benchmark-000001"
FLEET = "fleet-key-for-the-building-benchmark-001"


def one_run(agents: int, seed: int) -> dict[str, float]:
    """One exploration of the office by ``agents`` agents."""
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(data_dir=Path(d), operator_key=OP, fleet_key=FLEET, dev=True)
        srv = ServerThread(create_app(settings)).start()
        fleet = DemoFleet(srv.url, FLEET, "office", agents, seed=seed)
        t0 = time.perf_counter()
        fleet.start()
        fleet.join(600.0)
        wall = time.perf_counter() - t0
        op = PikeClient(srv.url, OP)
        try:
            places = op.places()
            linked = sum(1 for g in op.gateways() if g["place_b"] is not None)
            building = op._json("GET", "/map")  # noqa: SLF001
            grid = OccupancyGrid.from_wire(building)
            acc, cov = accuracy(grid, load_world("office"), fleet.frame_origin, building=True)
        finally:
            op.close()
            sim = max(r.clock_s for r in fleet.shared.robots.values())
            fleet.stop()
            srv.stop()
    return {"sim_min": sim / 60, "wall_s": wall, "places": len(places), "linked": linked,
            "accuracy": acc, "coverage": cov}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--out", default="docs/BUILDING_BENCH.md")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    rows = []
    for n in (1, 2, 3):
        runs = [one_run(n, s) for s in range(args.seeds)]
        mean = {k: statistics.mean(r[k] for r in runs) for k in runs[0]}
        spread = {k: (min(r[k] for r in runs), max(r[k] for r in runs)) for k in runs[0]}
        rows.append((n, mean, spread))
        print(n, mean, spread)
    lines = [
        "# Building exploration: 1, 2 and 3 agents",
        "",
        f"Measured by `python benchmarks/bench_building.py --seeds {args.seeds}` on: {machine()}.",
        "The built-in `office` (a corridor and six rooms, seven places), realistic noise, agents "
        "sharing one simulated world at full speed against a PIKE server on SQLite. Simulated "
        "time is the longest agent clock (real Pioneer time); means over the runs, the range "
        "(lowest to highest) in brackets.",
        "",
        "| agents | simulated time (min) | wall time (s) | places mapped (of 7) | gateways linked "
        "(of 6) | building accuracy | building coverage |",
        "|---|---|---|---|---|---|---|",
    ]
    for n, m, sp in rows:
        lines.append(
            f"| {n} | {m['sim_min']:.1f} | {m['wall_s']:.1f} | {m['places']:.1f} "
            f"({sp['places'][0]:.0f}-{sp['places'][1]:.0f}) | {m['linked']:.1f} | "
            f"{m['accuracy']:.3f} ({sp['accuracy'][0]:.3f}-{sp['accuracy'][1]:.3f}) | "
            f"{m['coverage']:.3f} |"
        )
    lines += ["", "Places are missed when an agent cannot get back out of a room (it keeps "
              "failing to find the doorway from inside) or skips a doorway it could not feel; "
              "alone, that ends the exploration early, while with more agents another one "
              "takes the work on. The agents are set down together at one end of the "
              "corridor and know the dock's layout (`--start-pose`). With several agents "
              "the numbers vary from run to run with the threads' timing."]
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
