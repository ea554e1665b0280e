"""Map merging (paper 2.4): the place maps combined into one building map.

Each place has its own frame. A linked gateway carries its pose in both places' frames, which
places one frame in the other (the frames share their axes: every robot starts facing north).
Places are laid out breadth-first from a root place through linked gateways, each placement
then refined by grid matching against what is already laid (a small window around the
gateway's estimate), and the maps fused cell by cell: a wall seen in any map stays a wall
(occupancy is persistent, as in the paper), free space seen in any map is free, the rest is
unknown.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

#: A refinement of a placement: (partial, base, estimate) -> corrected offset (dx, dy).
Refine = Callable[[OccupancyGrid, OccupancyGrid, tuple[float, float]], tuple[float, float]]


def place_offsets(
    places: Sequence[int], gateways: Sequence[Mapping[str, Any]], root: int
) -> dict[int, tuple[float, float]]:
    """For each place reachable from ``root`` through linked gateways, the vector that takes
    its frame's points into the root's frame."""
    links: dict[int, list[tuple[int, float, float]]] = {}
    for g in gateways:
        a, b = g.get("place_a"), g.get("place_b")
        if a is None or b is None or g.get("x_b") is None or g.get("y_b") is None:
            continue
        # p_a = p_b + (x - x_b, y - y_b)
        dx = float(g["x"]) - float(g["x_b"])
        dy = float(g["y"]) - float(g["y_b"])
        links.setdefault(int(b), []).append((int(a), dx, dy))
        links.setdefault(int(a), []).append((int(b), -dx, -dy))
    offsets = {root: (0.0, 0.0)}
    queue = deque([root])
    while queue:
        p = queue.popleft()
        ox, oy = offsets[p]
        for q, dx, dy in links.get(p, []):
            # q's frame into p's: p-point = q-point - (dx, dy) when dx, dy map p into q
            if q not in offsets and q in places:
                offsets[q] = (ox - dx, oy - dy)
                queue.append(q)
    return offsets


def fuse(grids: Sequence[tuple[OccupancyGrid, tuple[float, float]]]) -> OccupancyGrid:
    """One grid holding every (grid, offset) pair: walls win, then free, then unknown."""
    if not grids:
        raise ValueError("nothing to merge")
    res = grids[0][0].resolution_m
    boxes = []
    for g, (ox, oy) in grids:
        if abs(g.resolution_m - res) > 1e-9:
            raise ValueError("maps to merge must share a resolution")
        x0, y0 = g.origin[0] + ox, g.origin[1] + oy
        boxes.append((x0, y0, x0 + g.cols * res, y0 + g.rows * res))
    bx0 = np.floor(min(b[0] for b in boxes) / res) * res
    by0 = np.floor(min(b[1] for b in boxes) / res) * res
    cols = int(np.ceil((max(b[2] for b in boxes) - bx0) / res)) + 1
    rows = int(np.ceil((max(b[3] for b in boxes) - by0) / res)) + 1
    occ = np.zeros((rows, cols), dtype=bool)
    free = np.zeros((rows, cols), dtype=bool)
    for (g, _), (x0, y0, _, _) in zip(grids, boxes, strict=True):
        r0 = int(round((y0 - by0) / res))
        c0 = int(round((x0 - bx0) / res))
        occ[r0 : r0 + g.rows, c0 : c0 + g.cols] |= g.data == OCCUPIED
        free[r0 : r0 + g.rows, c0 : c0 + g.cols] |= g.data == FREE
    data = np.full((rows, cols), UNKNOWN, dtype=np.float32)
    data[free] = FREE
    data[occ] = OCCUPIED
    return OccupancyGrid(data, res, (float(bx0), float(by0)))


def building_map(
    maps: Mapping[int, OccupancyGrid],
    gateways: Sequence[Mapping[str, Any]],
    root: int | None = None,
    refine: Refine | None = None,
) -> tuple[OccupancyGrid, dict[int, tuple[float, float]]]:
    """The building map in ``root``'s frame (default: the lowest place id) and where each
    place's frame lies in it. Places not joined to the root by linked gateways are left out."""
    if not maps:
        raise ValueError("no place maps to merge")
    root = min(maps) if root is None else root
    offsets = place_offsets(list(maps), gateways, root)
    laid: list[tuple[OccupancyGrid, tuple[float, float]]] = [(maps[root], (0.0, 0.0))]
    for pid in sorted(offsets, key=lambda p: (p != root, p)):
        if pid == root:
            continue
        est = offsets[pid]
        if refine is not None:
            est = refine(maps[pid], fuse(laid), est)
            offsets[pid] = est
        laid.append((maps[pid], est))
    return fuse(laid), offsets


def refine_by_matching(window_m: float = 0.4) -> Refine:
    """A ``Refine`` that corrects a placement by grid matching within ``window_m``."""
    from shared.matching import match

    def refine(
        part: OccupancyGrid, base: OccupancyGrid, est: tuple[float, float]
    ) -> tuple[float, float]:
        m = match(part, base, rotations=False, near=est, window_m=window_m)
        # keep the gateways' estimate unless the grids clearly agree better elsewhere
        here = match(part, base, rotations=False, near=est, window_m=part.resolution_m / 2)
        return (m.dx, m.dy) if m.score - here.score > 0.05 else est

    return refine
