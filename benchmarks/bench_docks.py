"""Where a fleet is set down when the world names no start (issue 10): ``World.open_spot`` on
every real plan, and the true room it lies in (its area and doorways), beside the rule it
replaced (the whole building's free space as one region, whose centre often lies in a closet).

A dock in a small room with one doorway leaves three robots little room to begin: issue 10
saw a fleet set down in a 4.5 m² room of lab_b_scan register no gateway at all. The plans are
read as benchmarks/bench_realmaps.py reads them (``../shared/maps/ipa`` or
``$AIKE_IPA_DIR``); the split into development and held-out buildings is its split.

The second table: robots set down together. ``pike demo`` stands the others close behind the
first (``pike_server.demo.demo_starts``); a robot beside the first one reads to its sonar as a
wall wider than itself, and two of them can close it in with the walls. At random docks on every
plan (``--walled-docks`` per plan, seeded), the first robot explores with the others standing,
for ``CAP_STEPS`` steps; it was *walled in* when its exploration ended ``done`` within
``EARLY_STEPS`` steps. Rule *floor* is today's (each spot keeps half the floor around the dock
within the first robot's reach: ``KEEP_SHARE``); *nearest* the earlier one (the nearest spots
behind it, whichever side: the same code with ``KEEP_SHARE`` 0). A dock where the first robot
also stops that early alone (a closet) is counted apart.

Usage: python benchmarks/bench_docks.py [--out docs/DOCKS.md] [--walled-docks 6]
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_building import room_at  # noqa: E402
from bench_realmaps import DEV_BUILDINGS, HELD_OUT_BUILDINGS, _commit, load_plan  # noqa: E402

import shared.world as world_module  # noqa: E402
from aike_agent.place_map import FLEET_STRATEGY as FLEET_STRATEGY_NAME  # noqa: E402
from pike_server.demo import SEEN_ROBOT_M as SEEN_M  # noqa: E402
from shared.machine import describe as machine  # noqa: E402

#: A room this small (m²) or smaller is a poor dock for a fleet of three.
SMALL_ROOM_M2 = 20.0
#: The first robot's steps in the walled-in test, and within how many a stop is "walled in".
CAP_STEPS = 8
EARLY_STEPS = 6
#: Where the random docks may lie: this clear of walls (the demo's standing room).
DOCK_CLEAR_M = 0.45


def walled_in(world: Any, dock: tuple[float, float], count: int, seed: int) -> bool:
    """Whether the first of ``count`` robots set down at ``dock`` (the others where
    ``demo_starts`` stands them) ends its exploration ``done`` within EARLY_STEPS steps."""
    from aike_agent.explorer import Explorer
    from aike_agent.robot.shared_world import SharedWorld
    from aike_agent.strategies import make_strategy
    from pike_server.demo import demo_starts

    shared = SharedWorld(world)
    starts = demo_starts(world, count, dock)
    robots = [shared.add(f"r{k}", s, seed=seed + k) for k, s in enumerate(starts)]
    result = Explorer(robots[0], make_strategy(FLEET_STRATEGY_NAME), max_steps=CAP_STEPS,
                      seed=seed).run()
    return result.stop_reason == "done" and result.steps <= EARLY_STEPS


def random_docks(world: Any, n: int, rng: random.Random) -> list[tuple[float, float]]:
    """``n`` spots of ``world`` at least DOCK_CLEAR_M from any wall, drawn by ``rng``."""
    from scipy import ndimage

    clear = ndimage.distance_transform_edt(~world.occupied) * world.resolution_m
    rows, cols = np.nonzero(clear >= DOCK_CLEAR_M)
    picks = [rng.randrange(len(rows)) for _ in range(n)]
    res = world.resolution_m
    return [(round(float(world.origin[0] + (cols[k] + 0.5) * res), 2),
             round(float(world.origin[1] + (rows[k] + 0.5) * res), 2)) for k in picks]


def walled_rows(n: int) -> list[str]:
    """The walled-in table: per half, docks where the first robot was walled in, by rule."""
    import pike_server.demo as demo

    rng = random.Random(0)
    out = []
    for half, names in (("dev", DEV_BUILDINGS), ("held-out", HELD_OUT_BUILDINGS)):
        counts = {"floor": 0, "nearest": 0, "alone": 0}
        total = 0
        for name in names:
            world = load_plan(name).world
            for k, xy in enumerate(random_docks(world, n, rng)):
                total += 1
                if walled_in(world, xy, 1, k):
                    counts["alone"] += 1  # a closet: stops as early with nobody beside it
                    continue
                saved = demo.KEEP_SHARE
                for rule, share in (("floor", saved), ("nearest", 0.0)):
                    demo.KEEP_SHARE = share
                    try:
                        counts[rule] += walled_in(world, xy, 3, k)
                    finally:
                        demo.KEEP_SHARE = saved
        out.append(f"| {half} | {total} | {counts['floor']} | {counts['nearest']} | "
                   f"{counts['alone']} |")
    return out


def dock(name: str, rule: str) -> tuple[tuple[float, float], dict[str, float] | None]:
    """The spot ``open_spot`` picks on plan ``name`` under ``rule`` ("rooms": doorways
    separate rooms; "building": the free space a robot fits through, as one region)."""
    plan = load_plan(name)
    saved = world_module.ROOM_FLOOR_M
    if rule == "building":
        world_module.ROOM_FLOOR_M = world_module.ROBOT_FITS_M
    try:
        xy = plan.world.open_spot()
    finally:
        world_module.ROOM_FLOOR_M = saved
    return xy, room_at(plan, xy)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/DOCKS.md")
    ap.add_argument("--walled-docks", type=int, default=6,
                    help="random docks per plan for the walled-in table (0: none)")
    args = ap.parse_args()
    started = time.time()
    rows, small = [], {"rooms": 0, "building": 0}
    for half, names in (("dev", DEV_BUILDINGS), ("held-out", HELD_OUT_BUILDINGS)):
        for name in names:
            cells = [half, name]
            for rule in ("rooms", "building"):
                (x, y), room = dock(name, rule)
                area = room["area_m2"] if room else 0.0
                small[rule] += area <= SMALL_ROOM_M2
                where = (f"{area:.1f} m², {int(room['doorways'])} doorways" if room
                         else "on no room (a doorway's line)")
                cells.append(f"({x:.2f}, {y:.2f}): {where}")
            rows.append("| " + " | ".join(cells) + " |")
    n = len(rows)
    lines = [
        "# Where the fleet is set down (issue 10)",
        "",
        f"Measured by `python benchmarks/bench_docks.py` on: {machine()}; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, at commit {_commit()}; "
        f"{time.time() - started:.0f} s.",
        "",
        "`World.open_spot` picks the dock of `pike demo`, `aike run --robot sim:FILE` and "
        "`aike explore` when neither the world nor the user names a start: the most central "
        "clear spot of the largest open region. *rooms* is today's rule (the floor at least "
        f"{world_module.ROOM_FLOOR_M} m from any wall, so a doorway up to twice that wide "
        "separates the rooms either side of it); *building* the earlier one (the free space a "
        "robot fits through as one region: the whole building). The room is the plan's "
        "ground-truth room the dock lies in.",
        "",
        "| half | plan | dock, rooms rule | dock, building rule |",
        "|---|---|---|---|",
        *rows,
        "",
        f"Docks in a room of {SMALL_ROOM_M2:.0f} m² or less: {small['rooms']} of {n} with the "
        f"rooms rule, {small['building']} of {n} with the building rule. Why the others "
        "still dock in a small room this benchmark does not say (rooms joined to a corridor "
        "by openings wider than 1 m make one region whose centre can fall in a room; a "
        "corridor under 1 m wide has no such floor at all): still open.",
        "",
    ]
    if args.walled_docks > 0:
        lines += [
            "## Robots set down together: is the first one walled in?",
            "",
            f"{args.walled_docks} random docks per plan (at least {DOCK_CLEAR_M} m from any "
            f"wall; seed 0), three robots where `demo_starts` stands them; the first explores "
            f"for {CAP_STEPS} steps ({FLEET_STRATEGY_NAME}, realistic noise) and is *walled "
            f"in* when it ends `done` within {EARLY_STEPS}. *floor*: today's rule (each spot "
            "keeps half the floor within 6 m of the dock within the first robot's reach, "
            "another robot a disc of "
            f"{SEEN_M} m); *nearest*: the nearest spots behind it, whichever side (the same "
            "code with no floor rule). *closets*: docks where the first robot stops that "
            "early alone, left out of both counts.",
            "",
            "| half | docks | walled in, floor | walled in, nearest | closets |",
            "|---|---|---|---|---|",
            *walled_rows(args.walled_docks),
            "",
        ]
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
