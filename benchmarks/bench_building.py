"""Building exploration with 1, 2 and 3 agents: the built-in office, a PIKE server on SQLite in
a thread, simulated agents sharing one world at full speed.

Usage: python benchmarks/bench_building.py [--dev-seeds 0,1,2,3] [--held-out-seeds 10,20,30,40]
                                           [--agents 1,2,3] [--jobs 1]
                                           [--out docs/BUILDING_BENCH.md]
(``--jobs N`` runs up to N explorations at once, each in its own process with its own server:
then each run's wall time includes sharing the CPU with the others.)

Tuning apart from judging (issue 16): ``DEV_SEEDS`` are the development set, the runs the
agent's constants were chosen on (the doorway feel in ``aike_agent/doorway.py``, the
exploration and crossing constants in ``aike_agent/modes/explore.py``, ``aike_agent/crossing.py``
and ``aike_agent/pose.py``); ``HELD_OUT_SEEDS`` were never looked at while tuning. A run's seed
is the first robot's (robot k has seed + k). Change a constant on the development seeds only;
judge it on the held-out ones. ``tests/test_building.py`` runs three agents on development
seeds 0 and 1.

Reports simulated robot time (the longest-running agent's clock: what the fleet's exploration
would take on real Pioneers), wall time, places and linked gateways, and the merged map's
accuracy over the whole building (the paper's metric, every place connected to the start).
Runs with several agents differ with the threads' timing even on one seed, so each row gives
the mean and the range over the runs.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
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

#: The development set: the constants were tuned on these seeds.
DEV_SEEDS = (0, 1, 2, 3)
#: Held out: never used for tuning (no robot seed shared with the development set's runs).
HELD_OUT_SEEDS = (10, 20, 30, 40)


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
            world = load_world("office")
            acc, cov = accuracy(grid, world, fleet.frame_origin, building=True)
            place_acc, _ = accuracy(grid, world, fleet.frame_origin)
        finally:
            op.close()
            sim = max(r.clock_s for r in fleet.shared.robots.values())
            fleet.stop()
            srv.stop()
    return {"sim_min": sim / 60, "wall_s": wall, "places": len(places), "linked": linked,
            "accuracy": acc, "coverage": cov, "place_accuracy": place_acc}


def _seeds(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dev-seeds", type=_seeds, default=DEV_SEEDS)
    ap.add_argument("--held-out-seeds", type=_seeds, default=HELD_OUT_SEEDS)
    ap.add_argument("--agents", type=_seeds, default=(1, 2, 3))
    ap.add_argument("--jobs", type=int, default=1, help="explorations run at once (processes)")
    ap.add_argument("--out", default="docs/BUILDING_BENCH.md")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    configs = [(label, seeds, n)
               for label, seeds in (("dev", args.dev_seeds), ("held-out", args.held_out_seeds))
               for n in args.agents if seeds]
    jobs = [(n, s) for _, seeds, n in configs for s in seeds]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            done = dict(zip(jobs, pool.starmap(one_run, jobs), strict=True))
    else:
        done = {job: one_run(*job) for job in jobs}
    rows = []
    for label, seeds, n in configs:
        runs = [done[(n, s)] for s in seeds]
        mean = {k: statistics.mean(r[k] for r in runs) for k in runs[0]}
        spread = {k: (min(r[k] for r in runs), max(r[k] for r in runs)) for k in runs[0]}
        rows.append((label, seeds, n, mean, spread))
        print(label, n, mean, spread, flush=True)

    def listed(seeds: tuple[int, ...]) -> str:
        return ",".join(str(s) for s in seeds)

    lines = [
        "# Building exploration: 1, 2 and 3 agents",
        "",
        f"Measured by `python benchmarks/bench_building.py --dev-seeds {listed(args.dev_seeds)} "
        f"--held-out-seeds {listed(args.held_out_seeds)} --agents {listed(args.agents)} "
        f"--jobs {args.jobs}` on: {machine()}.",
        "The built-in `office` (a corridor and six rooms, seven places), realistic noise, agents "
        "sharing one simulated world at full speed against a PIKE server on SQLite. Simulated "
        "time is the longest agent clock (real Pioneer time); means over the runs, the range "
        "(lowest to highest) in brackets. `dev`: the seeds the agent's constants were tuned on; "
        "`held-out`: seeds never used for tuning (both named in `benchmarks/bench_building.py`; "
        "a run's seed is the first robot's, robot k has seed + k).",
        "",
        "| set (seeds) | agents | simulated time (min) | wall time (s) | places mapped (of 7) "
        "| gateways linked (of 6) | building accuracy | building coverage | accuracy over "
        "the mapped places |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, seeds, n, m, sp in rows:
        lines.append(
            f"| {label} ({listed(seeds)}) | {n} | {m['sim_min']:.1f} | {m['wall_s']:.1f} | "
            f"{m['places']:.1f} ({sp['places'][0]:.0f}-{sp['places'][1]:.0f}) | "
            f"{m['linked']:.1f} | "
            f"{m['accuracy']:.3f} ({sp['accuracy'][0]:.3f}-{sp['accuracy'][1]:.3f}) | "
            f"{m['coverage']:.3f} | {m['place_accuracy']:.3f} "
            f"({sp['place_accuracy'][0]:.3f}-{sp['place_accuracy'][1]:.3f}) |"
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
