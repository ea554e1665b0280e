"""The building map's refinement margin judged apart from where it was chosen (issue 16).

``shared.merge.REFINE_MARGIN`` (0.2) says how much better a placement found by matching must
score than the gateways' estimate to replace it. It was chosen by re-merging six saved office
runs (a diagnostic, not committed). Here it is judged on runs of the office by three agents
on the development seeds of ``bench_building.py`` (``DEV_SEEDS``) and on its held-out seeds
(``HELD_OUT_SEEDS``), which no constant of the merge was chosen on.

Each run is one ``pike demo``-like fleet (a PIKE server on SQLite in a thread, three simulated
agents, full speed) to its end. Its library is then merged again from what the server
serves (every place's newest map of each author, the gateways) with each margin of
``MARGINS`` and with no refinement at all (the gateways' estimates only), and each merged map
is scored with the paper's metric over the whole building (``shared.accuracy``, building
mode). A control row: the server's own ``GET /map`` scored the same way, which the
``REFINE_MARGIN`` merge must equal (the same merge, the same maps).

Measured, never asserted. Usage:

    python benchmarks/bench_merge_margin.py [--dev-seeds 0,1,2,3] [--held-out-seeds 10,20,30,40]
        [--jobs 1] [--out docs/MERGE_MARGIN.md]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_building import (  # noqa: E402
    DEV_SEEDS,
    FLEET,
    HELD_OUT_SEEDS,
    OP,
    _commit,
    _seeds,
)

from aike_agent.client import PikeClient  # noqa: E402
from pike_server.app import create_app  # noqa: E402
from pike_server.demo import DemoFleet, ServerThread  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared import merge  # noqa: E402
from shared.accuracy import accuracy  # noqa: E402
from shared.grid import OccupancyGrid  # noqa: E402
from shared.machine import describe as machine  # noqa: E402
from shared.rosmap import load_world  # noqa: E402

AGENTS = 3
#: The margins tried, beside no refinement at all (None).
MARGINS: tuple[float | None, ...] = (None, 0.0, 0.05, 0.1, merge.REFINE_MARGIN, 0.4)
#: A bound on one fleet's wall time (a hang only; every run here ended well before it).
WALL_LIMIT_S = 1800.0


def library(op: PikeClient) -> tuple[dict[int, list[OccupancyGrid]], list[dict[str, Any]]]:
    """Every place's newest map of each author (authors in the order of their first
    version, as the server's merge takes them), and the gateways."""
    maps: dict[int, list[OccupancyGrid]] = {}
    for p in op.places():
        pid = int(p["id"])
        newest: dict[Any, tuple[int, int]] = {}  # author -> (first version, newest version)
        for m in op.maps(pid):
            author, version = m.get("author_id"), int(m["version"])
            first, last = newest.get(author, (version, version))
            newest[author] = (min(first, version), max(last, version))
        grids = [op.map(pid, last).grid for _first, last in sorted(newest.values())]
        if grids:
            maps[pid] = grids
    return maps, op.gateways()


def remerge(maps: dict[int, list[OccupancyGrid]], gateways: list[dict[str, Any]],
            margin: float | None, res: float) -> OccupancyGrid:
    """The building map of ``maps`` with refinement at ``margin`` (None: none)."""
    per_place = {pid: [merge.resample(g, res) for g in grids] for pid, grids in maps.items()}
    refine = None if margin is None else merge.refine_by_matching(margin=margin)
    return merge.merge_building(per_place, gateways, min(per_place), refine, res).grid


def one_run(seed: int) -> dict[str, Any]:
    """One office fleet to its end; the building accuracy of its library at each margin."""
    world = load_world("office")
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(data_dir=Path(d), operator_key=OP, fleet_key=FLEET, dev=True)
        srv = ServerThread(create_app(settings)).start()
        fleet = DemoFleet(srv.url, FLEET, "office", AGENTS, seed=seed)
        t0 = time.perf_counter()
        fleet.start()
        finished = fleet.join(WALL_LIMIT_S)
        op = PikeClient(srv.url, OP)
        try:
            start = fleet.frame_origin
            served = OccupancyGrid.from_wire(op._json("GET", "/map"))  # noqa: SLF001
            maps, gateways = library(op)
        finally:
            op.close()
            fleet.stop()
            srv.stop()
    res = served.resolution_m
    scores = {}
    for margin in MARGINS:
        acc, _cov = accuracy(remerge(maps, gateways, margin, res), world, start, building=True)
        scores["none" if margin is None else f"{margin:g}"] = acc
    served_acc, _ = accuracy(served, world, start, building=True)
    return {"seed": seed, "finished": finished, "wall_s": time.perf_counter() - t0,
            "places": len(maps), "linked": sum(1 for g in gateways if g["place_b"] is not None),
            "served": served_acc, "scores": scores}


def report(runs: Sequence[dict[str, Any]], dev: Sequence[int], held: Sequence[int],
           command: str, started: str, minutes: float) -> str:
    cols = list(runs[0]["scores"]) if runs else []
    out = [
        "# The building map's refinement margin, judged on held-out runs (issue 16)", "",
        f"Measured by `{command}` on: {machine()}; {started}, at commit {_commit()}; "
        f"{minutes:.0f} min in all.", "",
        "`shared.merge.REFINE_MARGIN` "
        f"({merge.REFINE_MARGIN:g}): how much better a placement found by matching must score "
        "than the gateways' estimate to replace it. Chosen on six saved office runs (a "
        "diagnostic); judged here on the office by three agents, on `bench_building.py`'s "
        f"development seeds ({', '.join(map(str, dev))}) and on its held-out seeds "
        f"({', '.join(map(str, held))}), which no merge constant was chosen on. Each run's "
        "library is merged again at each margin (`none`: no refinement, the gateways' "
        "estimates only) and scored over the whole building (the paper's metric); `served`: "
        "the server's own `GET /map`, which the "
        f"{merge.REFINE_MARGIN:g} column must equal. Runs differ with the threads' timing.",
        "",
        "| half | seed | places | linked | served | " + " | ".join(cols) + " |",
        "|---|---:|---:|---:|---:|" + "---:|" * len(cols),
    ]
    for r in runs:
        half = "dev" if r["seed"] in dev else "held-out"
        out.append(f"| {half} | {r['seed']} | {r['places']} | {r['linked']} | "
                   f"{r['served']:.3f} | "
                   + " | ".join(f"{r['scores'][c]:.3f}" for c in cols) + " |")
    out += ["", "| half | runs | " + " | ".join(f"mean {c}" for c in cols) + " |",
            "|---|---:|" + "---:|" * len(cols)]
    for half, seeds in (("dev", dev), ("held-out", held)):
        rs = [r for r in runs if r["seed"] in seeds]
        if rs:
            out.append(f"| {half} | {len(rs)} | " + " | ".join(
                f"{statistics.mean(r['scores'][c] for r in rs):.3f}" for c in cols) + " |")
    out += ["", "Raw rows:", "", "```json", json.dumps(list(runs), indent=1), "```", ""]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dev-seeds", type=_seeds, default=DEV_SEEDS)
    ap.add_argument("--held-out-seeds", type=_seeds, default=HELD_OUT_SEEDS)
    ap.add_argument("--jobs", type=int, default=1, help="fleets run at once (processes)")
    ap.add_argument("--out", default=str(REPO / "docs" / "MERGE_MARGIN.md"))
    args = ap.parse_args()
    started = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    t0 = time.perf_counter()
    seeds = [*args.dev_seeds, *args.held_out_seeds]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        runs = list(pool.map(one_run, seeds))
    for r in runs:
        print(json.dumps(r), flush=True)
    command = ("python benchmarks/bench_merge_margin.py --dev-seeds "
               f"{','.join(map(str, args.dev_seeds))} --held-out-seeds "
               f"{','.join(map(str, args.held_out_seeds))} --jobs {args.jobs}")
    Path(args.out).write_text(report(runs, args.dev_seeds, args.held_out_seeds, command,
                                     started, (time.perf_counter() - t0) / 60))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
