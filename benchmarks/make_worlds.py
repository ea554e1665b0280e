"""Generate the built-in worlds in ``aike_agent/worlds`` (ROS map_server YAML + PGM, 0.05 m/px).

The paper's three test places (section 5, Figure 8) and an office for multi-place runs, sized so
that its step counts (0.5 m moves, a 2 m local grid, 15-40 steps) are plausible:

- ``gateway``: a 4.0 x 3.5 m room with one 0.9 m doorway in its north wall to a 1.5 m deep space;
- ``l-place``: an L-shaped room 5.5 x 5 m overall with 2.5 m wide arms;
- ``complex``: a 5 x 4.5 m room with a cut corner, an alcove and a wall protrusion, plus a
  0.6 x 0.6 m free-standing obstacle at least 1 m from every wall;
- ``office``: a 1.6 x 14 m corridor with six 3.5 x 3.5 m rooms, each behind one doorway.

Walls are 0.2 m thick; outside the outer walls is unknown (solid in a world). Each YAML carries
``start: [x, y]`` and ``doors: [[x, y, width, horizontal], ...]`` besides the map_server keys.

Run ``python benchmarks/make_worlds.py`` (optionally ``--out DIR``, ``--png DIR`` for pictures);
the output is deterministic, so rerunning it reproduces the committed files byte for byte.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from shared.plan import FloorPlan  # noqa: E402
from shared.rosmap import load_world, write_ros_map  # noqa: E402

WALL_M = 0.2


def gateway() -> tuple[FloorPlan, tuple[float, float]]:
    """A rectangular room with one doorway north into a second, 1.5 m deep space."""
    plan = FloorPlan(wall_m=WALL_M)
    plan.free(0.0, 0.0, 4.0, 3.5)
    plan.free(0.0, 3.5 + WALL_M, 4.0, 3.5 + WALL_M + 1.5)
    plan.door_h(2.9, 3.5, 0.9)
    return plan, (1.0, 1.0)


def l_place() -> tuple[FloorPlan, tuple[float, float]]:
    """An L: a 5.5 x 2.5 m arm east and a 2.5 x 5 m arm north sharing the south-west corner."""
    plan = FloorPlan(wall_m=WALL_M)
    plan.free(0.0, 0.0, 5.5, 2.5)
    plan.free(0.0, 0.0, 2.5, 5.0)
    return plan, (1.0, 1.0)


def complex_place() -> tuple[FloorPlan, tuple[float, float]]:
    """Irregular orthogonal walls and one free-standing obstacle."""
    plan = FloorPlan(wall_m=WALL_M)
    plan.free(0.0, 0.0, 3.8, 4.5)  # the room less its north-east corner...
    plan.free(3.8, 0.0, 5.0, 3.4)  # ...which is cut by a 1.2 x 1.1 m step
    plan.free(-0.6, 1.5, 0.0, 2.7)  # an alcove in the west wall
    plan.solid(1.8, 0.0, 2.6, 0.5)  # a protrusion from the south wall
    plan.solid(2.6, 1.9, 3.2, 2.5)  # the free-standing obstacle
    return plan, (1.0, 1.0)


def office() -> tuple[FloorPlan, tuple[float, float]]:
    """A 14 m corridor with three rooms on each side, each joined by one doorway."""
    plan = FloorPlan(wall_m=WALL_M)
    corridor_w = 1.6
    plan.free(0.0, 0.0, 14.0, corridor_w)
    north_y0 = corridor_w + WALL_M
    for (x0, x1), door_x, width in (
        ((0.5, 4.0), 2.6, 0.9),
        ((4.2, 7.7), 5.0, 0.8),
        ((7.9, 11.4), 10.4, 1.0),
    ):
        plan.free(x0, north_y0, x1, north_y0 + 3.5)
        plan.door_h(door_x, corridor_w, width)
    for (x0, x1), door_x, width in (
        ((2.0, 5.5), 3.5, 0.9),
        ((5.7, 9.2), 8.4, 1.0),
        ((9.4, 12.9), 11.0, 0.8),
    ):
        plan.free(x0, -WALL_M - 3.5, x1, -WALL_M)
        plan.door_h(door_x, -WALL_M, width)
    # 2 m into the corridor: room behind for robots set down with the first (``pike demo``)
    return plan, (2.0, 0.8)


WORLDS = {
    "gateway": gateway,
    "l-place": l_place,
    "complex": complex_place,
    "office": office,
}


def write_world(name: str, out_dir: Path) -> Path:
    """Rasterise one world and write its YAML + PGM; returns the YAML path."""
    plan, start = WORLDS[name]()
    grid = plan.to_grid()
    extra = {
        "start": [start[0], start[1]],
        "doors": [door.as_list() for door in plan.doors],
    }
    yaml_path, _ = write_ros_map(grid, out_dir, stem=name, extra=extra)
    return yaml_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "aike_agent" / "worlds")
    parser.add_argument("--png", type=Path, default=None, help="also draw each world here")
    parser.add_argument("names", nargs="*", help=f"worlds to write (default: {list(WORLDS)})")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(WORLDS))
    if unknown:
        parser.error(f"unknown world(s) {unknown}; choose from {list(WORLDS)}")
    args.names = args.names or list(WORLDS)
    for name in args.names:
        yaml_path = write_world(name, args.out)
        world = load_world(str(yaml_path))  # proves the file reads back as a world
        rows, cols = world.occupied.shape
        print(f"{yaml_path}: {cols}x{rows} px, {world.width_m:.2f} x {world.height_m:.2f} m")
        if args.png is not None:
            from shared.render import render_world_png

            args.png.mkdir(parents=True, exist_ok=True)
            render_world_png(world, args.png / f"{name}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
