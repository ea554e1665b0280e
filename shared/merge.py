"""Map merging (paper 2.4): the place maps combined into one building map.

Each place has its own frame. A linked gateway carries its pose in both places' frames, which
places one frame in the other (the frames share their axes: every robot starts facing north).
Places are laid out breadth-first from a root place through linked gateways, each placement
then refined by grid matching against what is already laid (a small window around the
gateway's estimate), and the maps fused cell by cell: a wall seen in any map stays a wall
(occupancy is persistent, as in the paper), free space seen in any map is free, the rest is
unknown. Each place speaks for its own part (``own_part``): what its mapper glimpsed of the
next place through a doorway only fills in where no place's own map says anything.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import ndimage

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
    own = {pid: own_part(maps[pid]) for pid in offsets}
    order = sorted(offsets, key=lambda p: (p != root, p))
    laid: list[tuple[OccupancyGrid, tuple[float, float]]] = []
    for pid in order:
        est = offsets[pid]
        if refine is not None and laid:
            est = refine(own[pid], fuse(laid), est)
            offsets[pid] = est
        laid.append((own[pid], est))
    # each place speaks for its own part; what one glimpsed of another place through a
    # doorway fills in only where no place's own map says anything (own parts keep their
    # maps' lattices, so both fusions share one)
    glimpses = fuse([(maps[pid], offsets[pid]) for pid in order])
    return fill_unknown(fuse(laid), glimpses), offsets


def fill_unknown(base: OccupancyGrid, extra: OccupancyGrid) -> OccupancyGrid:
    """``base`` (both maps in one frame, on one lattice) with the cells it does not know
    taken from ``extra``; the result covers both."""
    blank = OccupancyGrid(np.full_like(extra.data, UNKNOWN), extra.resolution_m, extra.origin)
    under = fuse([(base, (0.0, 0.0)), (blank, (0.0, 0.0))])
    over = fuse([(base, (0.0, 0.0)), (extra, (0.0, 0.0))])  # the same box: the same lattice
    data = np.where(under.data != UNKNOWN, under.data, over.data).astype(np.float32)
    return OccupancyGrid(data, under.resolution_m, under.origin)


#: A place's own part: free space at least this far from walls, joined to where its mapper
#: began (doorways are narrower), and the cells out to this much beyond it (its walls).
OWN_CORE_M = 0.5
OWN_RING_M = 0.25


def own_part(grid: OccupancyGrid) -> OccupancyGrid:
    """The part of a place map that is the place itself, on the map's own lattice: what its
    mapper saw through doorways of other places is unknown here. The place is the free space
    around the frame's origin (where its mapper began) that stays ``OWN_CORE_M`` clear of
    walls, widened by ``OWN_CORE_M + OWN_RING_M`` to take in the walls around it. A map with
    no such space near its origin is kept whole."""
    res = grid.resolution_m
    clear = ndimage.distance_transform_edt(grid.data != OCCUPIED) * res
    core = (grid.data == FREE) & (clear >= OWN_CORE_M)
    labels, n = ndimage.label(core)
    r, c = grid.world_to_cell(0.0, 0.0)
    if n == 0 or not grid.in_bounds(r, c):
        return grid
    dist, (ir, ic) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    if dist[r, c] * res > 2 * OWN_CORE_M:
        return grid
    mine = labels == labels[ir[r, c], ic[r, c]]
    keep = ndimage.distance_transform_edt(~mine) * res <= OWN_CORE_M + OWN_RING_M
    return OccupancyGrid(
        np.where(keep, grid.data, UNKNOWN).astype(grid.data.dtype), res, grid.origin
    )


#: How much better (in match score) a placement found by matching must be than the gateways'
#: estimate to replace it. Neighbouring places share little more than the two faces of a
#: wall, and matching likes to lay those faces on each other: a shift by the wall's thickness
#: scores a few hundredths better than the truth. Re-merging six saved office runs (a
#: diagnostic, not a committed benchmark), a margin of 0.05 cost 0.005 to 0.02 of building
#: accuracy against the gateways' own estimates, 0.2 nothing; it still catches a link that
#: is off by much more (a robot that crossed lost).
REFINE_MARGIN = 0.2


def refine_by_matching(window_m: float = 0.4, margin: float = REFINE_MARGIN) -> Refine:
    """A ``Refine`` that corrects a placement by grid matching within ``window_m``, when the
    grids agree better elsewhere by more than ``margin``."""
    from shared.matching import match

    def refine(
        part: OccupancyGrid, base: OccupancyGrid, est: tuple[float, float]
    ) -> tuple[float, float]:
        m = match(part, base, rotations=False, near=est, window_m=window_m)
        here = match(part, base, rotations=False, near=est, window_m=part.resolution_m / 2)
        return (m.dx, m.dy) if m.score - here.score > margin else est

    return refine
