"""The strategy interface: given the map and the robot's pose, what to do next.

A strategy returns one of: ``Move`` (a 0.5 m N/E/S/W step), ``Path`` (waypoints to follow),
``Rescan`` (map the same location again) or ``None`` (the place is done). A new strategy is
one module with a ``Strategy`` subclass registered in ``aike_agent.strategies``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from aike_agent.mapping.direction import Direction
from aike_agent.mapping.frontier import frontier_cells, frontier_clusters, spiral_search
from aike_agent.mapping.planning import astar, free_space, reachable, simplify
from shared.grid import OccupancyGrid

#: A frontier counts as seen from a cell within this distance.
VIEW_M = 0.6
#: Goals this close to a pose already scanned are not tried again.
VISITED_M = 0.3


@dataclass
class Context:
    """What a strategy sees: the place map, the believed pose, and the run's history."""

    grid: OccupancyGrid
    x: float
    y: float
    previous: Direction | None
    blocked: np.ndarray  # cells the robot must not enter (gateways of the place)
    visited: list[tuple[float, float]] = field(default_factory=list)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))


@dataclass(frozen=True)
class Move:
    """One 0.5 m step in a compass direction."""

    direction: Direction


@dataclass(frozen=True)
class Path:
    """Waypoints (x, y) in the map's frame, the first being the next one to drive to."""

    waypoints: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Rescan:
    """Map the same location again (Figure 6, after a first no-move)."""


Action = Move | Path | Rescan | None


class Strategy(ABC):
    """An exploration strategy for one place."""

    name: str = "base"

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget per-run state (called before a run)."""

    @abstractmethod
    def next_action(self, ctx: Context) -> Action:
        """The next thing to do at this pose."""


def frontier_path(ctx: Context, nearest_by_path: bool = False) -> Path | None:
    """A planned path to a frontier of the place: the first frontier met by the increasing
    spiral search (paper 4.1), or the nearest by path length (Yamauchi). None when no
    reachable frontier remains."""
    grid = ctx.grid
    space = free_space(grid, ctx.blocked)
    start = grid.world_to_cell(ctx.x, ctx.y)
    if not (0 <= start[0] < grid.rows and 0 <= start[1] < grid.cols):
        return None
    if not space[start]:
        # the believed pose sits too close to a wall: start from the nearest free cell
        dist, (ir, ic) = ndimage.distance_transform_edt(~space, return_indices=True)
        if not space.any() or dist[start] * grid.resolution_m > 0.4:
            return None
        start = (int(ir[start]), int(ic[start]))
    reach = reachable(space, start)
    fmask = frontier_cells(grid.data, ctx.blocked)
    clusters = frontier_clusters(fmask)
    if not clusters:
        return None
    big = np.zeros_like(fmask)
    for cl in clusters:
        big[cl[:, 0], cl[:, 1]] = True
    # goal cells: reachable cells from which a frontier cell is in view, not yet visited
    near_frontier = ndimage.distance_transform_edt(~big) * grid.resolution_m <= VIEW_M
    goals = reach & near_frontier
    if ctx.visited:
        rr, cc = np.mgrid[0 : grid.rows, 0 : grid.cols]
        for vx, vy in ctx.visited:
            vr, vc = grid.world_to_cell(vx, vy)
            lo_r, hi_r = max(vr - 4, 0), min(vr + 5, grid.rows)
            lo_c, hi_c = max(vc - 4, 0), min(vc + 5, grid.cols)
            sub = (rr[lo_r:hi_r, lo_c:hi_c] - vr) ** 2 + (cc[lo_r:hi_r, lo_c:hi_c] - vc) ** 2
            goals[lo_r:hi_r, lo_c:hi_c] &= sub * grid.resolution_m**2 > VISITED_M**2
    if not goals.any():
        return None
    if nearest_by_path:
        goal = _nearest_by_path(reach, start, goals)
    else:
        # the spiral finds the frontier; drive to the goal cell nearest to it
        seen = big & (ndimage.distance_transform_edt(~goals) * grid.resolution_m <= VIEW_M)
        f = spiral_search(seen, start)
        if f is None:
            return None
        pts = np.argwhere(goals)
        d = (pts[:, 0] - f[0]) ** 2 + (pts[:, 1] - f[1]) ** 2
        goal = (int(pts[int(np.argmin(d))][0]), int(pts[int(np.argmin(d))][1]))
    if goal is None:
        return None
    cells = astar(reach, start, goal)
    if cells is None:
        return None
    cells = simplify(cells, reach)[1:] or [goal]
    return Path(tuple(grid.cell_to_world(r, c) for r, c in cells))


def _nearest_by_path(
    space: np.ndarray, start: tuple[int, int], goals: np.ndarray
) -> tuple[int, int] | None:
    """Breadth-first (8-connected, unit cost) search for the nearest goal cell."""
    from collections import deque

    rows, cols = space.shape
    seen = np.zeros_like(space)
    seen[start] = True
    q = deque([start])
    while q:
        r, c = q.popleft()
        if goals[r, c]:
            return (r, c)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if 0 <= nr < rows and 0 <= nc < cols and space[nr, nc] and not seen[nr, nc]:
                    seen[nr, nc] = True
                    q.append((nr, nc))
    return None


def heading_to(x: float, y: float, tx: float, ty: float) -> float:
    """Bearing from (x, y) to (tx, ty), radians CCW from east."""
    return math.atan2(ty - y, tx - x)
