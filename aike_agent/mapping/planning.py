"""Where the robot's body fits, and A* paths over known free cells (frontier moves).

The configuration space is the set of known free cells whose distance to the nearest
occupied (or blocked) cell is at least the body radius plus a margin.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from scipy import ndimage

from shared.grid import FREE, OCCUPIED, OccupancyGrid

CLEARANCE_M = 0.30
SQRT2 = math.sqrt(2.0)


def clearance_m(grid: OccupancyGrid, blocked: np.ndarray | None = None) -> np.ndarray:
    """Metres from each cell to the nearest occupied or blocked cell."""
    obstacle = grid.data == OCCUPIED
    if blocked is not None:
        obstacle = obstacle | blocked
    if not obstacle.any():
        return np.full(grid.data.shape, np.inf)
    return ndimage.distance_transform_edt(~obstacle) * grid.resolution_m


def free_space(
    grid: OccupancyGrid, blocked: np.ndarray | None = None, clearance: float = CLEARANCE_M
) -> np.ndarray:
    """Known free cells where the body fits."""
    return (grid.data == FREE) & (clearance_m(grid, blocked) >= clearance)


def reachable(space: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Cells of ``space`` connected to ``start`` by paths that ``astar`` can take (diagonal
    steps never cut a corner, so 4-connectivity decides); empty when the start is not in it."""
    r, c = start
    if not (0 <= r < space.shape[0] and 0 <= c < space.shape[1]) or not space[r, c]:
        return np.zeros_like(space)
    labels, _ = ndimage.label(space)
    return labels == labels[r, c]


def anchor_cell(
    space: np.ndarray, cell: tuple[int, int], grid: OccupancyGrid
) -> tuple[int, int] | None:
    """``cell`` if the body fits there, else the nearest cell of ``space`` within 0.4 m."""
    r, c = cell
    if not (0 <= r < space.shape[0] and 0 <= c < space.shape[1]) or not space.any():
        return None
    if space[r, c]:
        return (r, c)
    dist, (ir, ic) = ndimage.distance_transform_edt(~space, return_indices=True)
    if dist[r, c] * grid.resolution_m > 0.4:
        return None
    return (int(ir[r, c]), int(ic[r, c]))


def astar(
    space: np.ndarray, start: tuple[int, int], goal: tuple[int, int]
) -> list[tuple[int, int]] | None:
    """Shortest 8-connected path of cells through ``space`` from start to goal, or None."""
    rows, cols = space.shape
    if not (space[start] and space[goal]):
        return None
    g = {start: 0.0}
    came: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(0.0, start)]
    moves = [
        (dr, dc, SQRT2 if dr and dc else 1.0) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc
    ]
    gr, gc = goal
    while heap:
        _, cur = heapq.heappop(heap)
        if cur == goal:
            path = [cur]
            while cur in came:
                cur = came[cur]
                path.append(cur)
            return path[::-1]
        base = g[cur]
        r, c = cur
        for dr, dc, cost in moves:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols) or not space[nr, nc]:
                continue
            if dr and dc and not (space[r, nc] and space[nr, c]):
                continue  # no corner cutting
            ng = base + cost
            nxt = (nr, nc)
            if ng < g.get(nxt, math.inf):
                g[nxt] = ng
                came[nxt] = cur
                h = math.hypot(nr - gr, nc - gc)
                heapq.heappush(heap, (ng + h, nxt))
    return None


def simplify(path: list[tuple[int, int]], space: np.ndarray) -> list[tuple[int, int]]:
    """Drop waypoints while the straight segment stays inside ``space`` (fewer turns)."""
    if len(path) <= 2:
        return path
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not _line_clear(space, path[i], path[j]):
            j -= 1
        out.append(path[j])
        i = j
    return out


def waypoints(
    grid: OccupancyGrid,
    space: np.ndarray,
    start: tuple[float, float],
    goal: tuple[float, float],
    loose_start: bool = False,
) -> list[tuple[float, float]] | None:
    """The turns (x, y) of an A* path through ``space`` from ``start`` to ``goal``, both
    anchored in it (``anchor_cell``), simplified, the start left out; None when the goal is
    out of reach. ``loose_start``: a start off ``space`` plans from its own cell (the robot
    stands where it stands, whatever the map says)."""
    a = anchor_cell(space, grid.world_to_cell(*start), grid)
    if a is None and loose_start:
        a = grid.world_to_cell(*start)
    b = anchor_cell(space, grid.world_to_cell(*goal), grid)
    if a is None or b is None:
        return None
    cells = astar(space, a, b)
    if cells is None:
        return None
    return [grid.cell_to_world(r, c) for r, c in simplify(cells, space)[1:]]


def _line_clear(space: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]))) * 2 + 1
    rr = np.rint(np.linspace(a[0], b[0], n)).astype(int)
    cc = np.rint(np.linspace(a[1], b[1], n)).astype(int)
    return bool(space[rr, cc].all())


def home_region(open_: np.ndarray, grid: OccupancyGrid, home: tuple[float, float]) -> np.ndarray:
    """The 4-connected component of ``open_`` cells holding ``home`` (x, y), or the one
    nearest to it when home's cell is not open; empty when no cell is open."""
    labels, _ = ndimage.label(open_)
    r, c = grid.world_to_cell(*home)
    if not grid.in_bounds(r, c) or labels[r, c] == 0:
        pts = np.argwhere(labels > 0)
        if len(pts) == 0:
            return np.zeros_like(open_, dtype=bool)
        k = int(np.argmin((pts[:, 0] - r) ** 2 + (pts[:, 1] - c) ** 2))
        r, c = int(pts[k][0]), int(pts[k][1])
    return labels == labels[r, c]
