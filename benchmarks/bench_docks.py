"""Where a fleet is set down when the world names no start (issue 10): ``World.open_spot`` on
every real plan, and the true room it lies in (its area and doorways), beside the rule it
replaced (the whole building's free space as one region, whose centre often lies in a closet).

A dock in a small room with one doorway leaves three robots little room to begin: issue 10
saw a fleet set down in a 4.5 m² room of lab_b_scan register no gateway at all. The plans are
read as benchmarks/bench_realmaps.py reads them (``../shared/maps/ipa`` or
``$AIKE_IPA_DIR``); the split into development and held-out buildings is its split.

Usage: python benchmarks/bench_docks.py [--out docs/DOCKS.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_building import room_at  # noqa: E402
from bench_realmaps import DEV_BUILDINGS, HELD_OUT_BUILDINGS, _commit, load_plan  # noqa: E402

import shared.world as world_module  # noqa: E402
from shared.machine import describe as machine  # noqa: E402

#: A room this small (m²) or smaller is a poor dock for a fleet of three.
SMALL_ROOM_M2 = 20.0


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
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
