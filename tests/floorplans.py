"""Unseen floor plans for tests, as a new user would bring them (issue 2, "It generalises").

``make_floorplan(kind, seed, out_dir)`` draws one room of kind ``rect``, ``L``, ``T`` or ``U``,
3-6 m a side, with 0-2 free-standing obstacles (each at least 0.9 m clear of the walls and of each
other), exactly one doorway 0.6-1.05 m wide to a corridor outside the room, turned and mirrored
at random, and writes it as ROS map_server YAML + PGM at 0.05 m per pixel with an arbitrary,
non-zero origin. Besides the map_server keys its YAML lists ``doors`` ([x, y, width,
horizontal]), ``obstacles`` ([x0, y0, x1, y1]) and ``room`` (the room's free rectangles), all in
world metres, so tests can check what they detect; it has no ``start`` key, like a user's file.

The generator is deterministic in (kind, seed).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy import ndimage

from shared.plan import FloorPlan, Rect
from shared.rosmap import load_world, write_ros_map
from shared.world import World

KINDS = ("rect", "L", "T", "U")
RESOLUTION_M = 0.05
DOOR_MIN_M, DOOR_MAX_M = 0.6, 1.05
OBSTACLE_CLEARANCE_M = 0.9
START_CLEARANCE_M = 0.6
SIDE_MIN_M, SIDE_MAX_M = 3.0, 6.0


def _snap(value: float) -> float:
    """Round to the pixel grid so that rectangles rasterise exactly."""
    return round(round(value / RESOLUTION_M) * RESOLUTION_M, 6)


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return _snap(float(rng.uniform(lo, max(lo, hi))))


def _room_rects(kind: str, rng: np.random.Generator) -> tuple[list[Rect], tuple[float, float]]:
    """The room's free rectangles (local frame, bounding box at the origin) and its bottom span.

    The bottom span is the stretch of the room's south edge (y = 0) where the doorway may go.
    """
    lo_w = 4.0 if kind == "U" else SIDE_MIN_M
    w = _uniform(rng, lo_w, SIDE_MAX_M)
    h = _uniform(rng, SIDE_MIN_M, SIDE_MAX_M)
    if kind == "rect":
        return [(0.0, 0.0, w, h)], (0.0, w)
    if kind == "L":
        a = _uniform(rng, 1.4, w - 1.0)  # width of the north arm
        b = _uniform(rng, 1.4, h - 1.0)  # height of the east arm
        return [(0.0, 0.0, w, b), (0.0, 0.0, a, h)], (0.0, w)
    if kind == "T":
        bar = _uniform(rng, 1.4, h - 1.0)
        stem_w = _uniform(rng, 1.4, w - 1.2)
        stem_x = _uniform(rng, 0.6, w - stem_w - 0.6)
        return [(0.0, h - bar, w, h), (stem_x, 0.0, stem_x + stem_w, h - bar)], (
            stem_x,
            stem_x + stem_w,
        )
    if kind == "U":
        base = _uniform(rng, 1.2, h - 1.0)
        arm1 = _uniform(rng, 1.2, (w - 0.8) / 2)
        arm2 = _uniform(rng, 1.2, w - 0.8 - arm1)
        return [(0.0, 0.0, w, base), (0.0, 0.0, arm1, h), (w - arm2, 0.0, w, h)], (0.0, w)
    raise ValueError(f"unknown floor plan kind {kind!r}; choose from {KINDS}")


def _mask(rects: list[Rect], shape: tuple[int, int], origin: tuple[float, float]) -> np.ndarray:
    out = np.zeros(shape, dtype=bool)
    for x0, y0, x1, y1 in rects:
        c0, c1 = (round((v - origin[0]) / RESOLUTION_M) for v in (x0, x1))
        r0, r1 = (round((v - origin[1]) / RESOLUTION_M) for v in (y0, y1))
        out[r0:r1, c0:c1] = True
    return out


def _clear_px(clearance_m: float) -> float:
    # pixel-centre distance that guarantees clearance_m between pixel edges (diagonal included)
    return clearance_m / RESOLUTION_M + 1.5


def _place_obstacles(room: list[Rect], count: int, rng: np.random.Generator) -> list[Rect]:
    """Up to ``count`` obstacles 0.3-0.7 m a side, each >= 0.9 m clear of walls and each other."""
    x1 = max(r[2] for r in room)
    y1 = max(r[3] for r in room)
    origin = (-1.0, -1.0)
    shape = (round((y1 + 2.0) / RESOLUTION_M), round((x1 + 2.0) / RESOLUTION_M))
    free = _mask(room, shape, origin)
    placed: list[Rect] = []
    for _ in range(count):
        dist = ndimage.distance_transform_edt(free)
        for _try in range(200):
            ow = _uniform(rng, 0.3, 0.7)
            oh = _uniform(rng, 0.3, 0.7)
            ox = _uniform(rng, 0.9, x1 - 0.9 - ow)
            oy = _uniform(rng, 0.9, y1 - 0.9 - oh)
            rect = (ox, oy, _snap(ox + ow), _snap(oy + oh))
            cells = _mask([rect], shape, origin)
            if cells.any() and dist[cells].min() >= _clear_px(OBSTACLE_CLEARANCE_M):
                placed.append(rect)
                free &= ~cells
                break
    return placed


def _transform(
    k: int, mirror: bool, shift: tuple[float, float]
) -> tuple[Callable[[float, float], tuple[float, float]], Callable[[Rect], Rect]]:
    """A point map: optional mirror x -> -x, then k quarter turns, then a shift."""

    def point(x: float, y: float) -> tuple[float, float]:
        if mirror:
            x = -x
        for _ in range(k):
            x, y = -y, x
        return x + shift[0], y + shift[1]

    def rect(r: Rect) -> Rect:
        ax, ay = point(r[0], r[1])
        bx, by = point(r[2], r[3])
        return (
            round(min(ax, bx), 6),
            round(min(ay, by), 6),
            round(max(ax, bx), 6),
            round(max(ay, by), 6),
        )

    return point, rect


def make_floorplan(
    kind: str, seed: int, out_dir: str | Path
) -> tuple[Path, tuple[float, float], World]:
    """Write a new room of ``kind`` (rect, L, T, U) for ``seed``; return (yaml, start, truth).

    ``truth`` is the World read back from the written files, with ``default_start`` set to the
    start; ``start`` lies inside the room, at least 0.6 m from walls and obstacles.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown floor plan kind {kind!r}; choose from {KINDS}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind)])
    wall = float(rng.choice([0.15, 0.2]))
    room, (span0, span1) = _room_rects(kind, rng)
    n_obstacles = int(rng.integers(0, 3))
    obstacles = _place_obstacles(room, n_obstacles, rng)

    door_w = _snap(float(rng.uniform(DOOR_MIN_M, DOOR_MAX_M)))
    door_w = min(max(door_w, DOOR_MIN_M), DOOR_MAX_M)
    door_x = _uniform(rng, span0 + 0.2, span1 - 0.2 - door_w)
    door = (door_x, -wall, _snap(door_x + door_w), 0.0)
    width = max(r[2] for r in room)
    depth = _uniform(rng, 1.2, 1.8)
    corridor = (
        -_uniform(rng, 0.3, 1.5),
        _snap(-wall - depth),
        _snap(width + _uniform(rng, 0.3, 1.5)),
        -wall,
    )

    # the start: a room pixel well clear of walls, the doorway and obstacles (local frame)
    height = max(r[3] for r in room)
    origin = (-1.0, -1.0)
    shape = (round((height + 2.0) / RESOLUTION_M), round((width + 2.0) / RESOLUTION_M))
    free = _mask(room, shape, origin) & ~_mask(obstacles, shape, origin)
    ok = ndimage.distance_transform_edt(free) >= _clear_px(START_CLEARANCE_M)
    rows, cols = np.nonzero(ok)
    pick = int(rng.integers(len(rows)))
    start_local = (
        origin[0] + (cols[pick] + 0.5) * RESOLUTION_M,
        origin[1] + (rows[pick] + 0.5) * RESOLUTION_M,
    )

    k = int(rng.integers(4))
    mirror = bool(rng.integers(2))
    shift = (_snap(float(rng.uniform(-30, 30))), _snap(float(rng.uniform(-30, 30))))
    point, rect = _transform(k, mirror, shift)

    plan = FloorPlan(resolution_m=RESOLUTION_M, wall_m=wall, margin_m=0.25)
    for r in [*room, corridor]:
        plan.free(*rect(r))
    doorway = plan.door_rect(*rect(door))
    for r in obstacles:
        plan.solid(*rect(r))
    grid = plan.to_grid()

    # a sub-pixel shift of the whole map makes the origin arbitrary, not a multiple of 5 cm
    dx, dy = (round(float(v), 4) for v in rng.uniform(0.005, 0.045, size=2))
    grid.origin = (round(grid.origin[0] + dx, 6), round(grid.origin[1] + dy, 6))

    def moved(r: Rect) -> list[float]:
        a = rect(r)
        return [round(a[0] + dx, 6), round(a[1] + dy, 6), round(a[2] + dx, 6), round(a[3] + dy, 6)]

    sx, sy = point(*start_local)
    start = (round(float(sx) + dx, 6), round(float(sy) + dy, 6))
    extra = {
        "doors": [
            [
                round(doorway.x + dx, 6),
                round(doorway.y + dy, 6),
                round(doorway.width, 6),
                doorway.horizontal,
            ]
        ],
        "obstacles": [moved(r) for r in obstacles],
        "room": [moved(r) for r in room],
        "kind": kind,
        "seed": int(seed),
    }
    yaml_path, _ = write_ros_map(grid, out_dir, stem=f"{kind.lower()}-{seed}", extra=extra)
    truth = dataclasses.replace(load_world(str(yaml_path)), default_start=start)
    return yaml_path, start, truth
