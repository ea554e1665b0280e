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
from aike_agent.mapping.gateways import MAX_WIDTH_M
from aike_agent.mapping.local_grid import LOCAL_SIZE_M
from aike_agent.mapping.planning import (
    anchor_cell,
    astar,
    free_space,
    home_region,
    reachable,
    simplify,
)
from shared.grid import FREE, OccupancyGrid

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
    home: tuple[float, float] = (0.0, 0.0)  # where the mapping of this place began
    trail: list[tuple[float, float]] = field(default_factory=list)  # scan poses, in order
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    #: Cells of ``blocked`` that are gateways to look through (their unknown side counts as
    #: a frontier to see from this side); None: none.
    gates: np.ndarray | None = None
    #: Ends of planned paths the robot did not reach (a stall on the way): a way back into
    #: the place is not retraced to them again.
    unreached: list[tuple[float, float]] = field(default_factory=list)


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
    #: The widest gap the explorer takes for a gateway and keeps the robot out of.
    gateway_max_m: float = MAX_WIDTH_M
    #: The paper's gateways (section 4.3): every gap found bounds the place, and the robot
    #: does not look through one. Otherwise (issue 9) a gap with the place on both sides is
    #: none, and the robot looks once through each gateway (record it, leave it for later).
    paper_gateways: bool = False
    #: Also the doors of a wall drawn a cell apart either side of them (``find_gateways``'s
    #: ``stepped``): no one grid row shows such a gap between its jambs.
    stepped_jambs: bool = False
    #: The side of the local grid a scan is mapped into (the paper's: 2 m).
    local_grid_m: float = LOCAL_SIZE_M
    #: Walls only from echoes this near (None: any echo in the local grid, as the paper).
    wall_within_m: float | None = None

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget per-run state (called before a run)."""

    @abstractmethod
    def next_action(self, ctx: Context) -> Action:
        """The next thing to do at this pose."""


def place_region(ctx: Context) -> np.ndarray:
    """The cells of the place being mapped: where the body fits, connected to the start
    without crossing a gateway or a narrow passage."""
    space = free_space(ctx.grid, ctx.blocked)
    home = anchor_cell(space, ctx.grid.world_to_cell(*ctx.home), ctx.grid)
    if home is None:
        return np.zeros_like(space)
    return reachable(space, home)


def own_side(ctx: Context) -> np.ndarray:
    """Free cells on the place's side of its gateways (connected to the start without crossing
    a gateway or a narrow passage), with the cells touching them."""
    own = home_region((ctx.grid.data == FREE) & ~ctx.blocked, ctx.grid, ctx.home)
    return ndimage.binary_dilation(own, structure=np.ones((3, 3), dtype=bool))


def in_place(ctx: Context, region: np.ndarray | None = None) -> bool:
    """Whether the robot is inside the place it is mapping (it may have strayed through a
    doorway whose walls it had not yet seen)."""
    region = place_region(ctx) if region is None else region
    r, c = ctx.grid.world_to_cell(ctx.x, ctx.y)
    if not ctx.grid.in_bounds(r, c):
        return False
    near = region[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3]
    return bool(near.any())


def back_into_place(ctx: Context) -> Path | None:
    """The way the robot came, retraced to the last scan pose inside its place: for a robot
    that strayed through a doorway the map shows too narrow to plan through again."""
    region = place_region(ctx)
    back: list[tuple[float, float]] = []
    for x, y in reversed(ctx.trail):
        back.append((x, y))
        if any(math.hypot(x - ux, y - uy) < VISITED_M for ux, uy in ctx.unreached):
            continue  # retraced to before and stalled on the way: further back
        r, c = ctx.grid.world_to_cell(x, y)
        if ctx.grid.in_bounds(r, c) and region[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3].any():
            return Path(tuple(back))
    return None


def leave_or_return(ctx: Context) -> Path | None:
    """Outside its place: plan back to a frontier of the place, or retrace the way in."""
    return frontier_path(ctx) or back_into_place(ctx)


def frontier_path(ctx: Context, nearest_by_path: bool = False) -> Path | None:
    """A planned path to a frontier of the place: the first frontier met by the increasing
    spiral search (paper 4.1), or the nearest by path length (Yamauchi). Goals lie in the
    place (``place_region``); the path may cross back through a doorway to reach them. None
    when no reachable frontier remains."""
    grid = ctx.grid
    region = place_region(ctx)
    space = free_space(grid)
    start = anchor_cell(space, grid.world_to_cell(ctx.x, ctx.y), grid)
    if start is None:
        return None
    reach = reachable(space, start)
    # the unknown boundary of this place only: frontiers behind a gateway's line belong to
    # the place beyond it (recorded, left for later); the gateway's own unknown side is one,
    # to see through it once from this side
    if ctx.gates is None:  # the paper's rule: every frontier the spiral meets
        fmask = frontier_cells(grid.data, ctx.blocked)
    else:
        fmask = frontier_cells(grid.data, ctx.blocked & ~ctx.gates) & own_side(ctx)
    clusters = frontier_clusters(fmask)
    if not clusters:
        return None
    big = np.zeros_like(fmask)
    for cl in clusters:
        big[cl[:, 0], cl[:, 1]] = True
    # goal cells: cells of the place from which a frontier cell is in view, not yet visited
    near_frontier = ndimage.distance_transform_edt(~big) * grid.resolution_m <= VIEW_M
    goals = reach & region & near_frontier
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
