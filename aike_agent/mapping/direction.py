"""``DetermineMoveDirection`` (paper Figure 7): the next 0.5 m move, North, East, South or West.

For each direction in the order N, E, S, W:
- *Range* is true when the block the robot would drive through (its width plus a margin, a
  step plus its radius deep) holds no occupied cell of the local grid;
- *Distance* is how far, along a corridor of the same width in the place map, the first
  unknown cell or the map's edge lies; when an occupied cell comes first the direction is
  *terminal* (mapped out).
The farthest non-terminal distance wins among directions that are in range and do not lead
back to the previous location; ties go to the first in N, E, S, W order. No such direction
gives ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from shared.grid import OCCUPIED, UNKNOWN, OccupancyGrid

STEP_M = 0.5
#: Half the width of the block and the corridor (the Pioneer 1 is 0.4 m wide).
HALF_WIDTH_M = 0.25
BODY_RADIUS_M = 0.22


class Direction(Enum):
    """A compass move; the value is its (row, col) unit step (rows grow northwards)."""

    NORTH = (1, 0)
    EAST = (0, 1)
    SOUTH = (-1, 0)
    WEST = (0, -1)

    @property
    def opposite(self) -> Direction:
        dr, dc = self.value
        return Direction((-dr, -dc))

    @property
    def heading(self) -> float:
        """Heading in radians, CCW from east."""
        return float(np.arctan2(self.value[0], self.value[1]))


ORDER = (Direction.NORTH, Direction.EAST, Direction.SOUTH, Direction.WEST)
TERMINAL = -1.0


@dataclass(frozen=True)
class DirectionInfo:
    """What Figure 7 computes for one direction."""

    direction: Direction
    in_range: bool
    distance_m: float  # TERMINAL when an obstacle comes before anything unknown


def _strip(
    grid: np.ndarray, r: int, c: int, d: Direction, half: int, start: int, depth: int
) -> np.ndarray:
    """Cells of the corridor from robot cell (r, c) along ``d``: shape (depth, 2*half+1), row k
    being the cross-section ``start + k`` cells ahead; cells off the grid are NaN."""
    dr, dc = d.value
    ks = np.arange(start, start + depth)
    ls = np.arange(-half, half + 1)
    # lateral axis is perpendicular to the move
    rr = r + dr * ks[:, None] + (dc != 0) * ls[None, :] * 1
    cc = c + dc * ks[:, None] + (dr != 0) * ls[None, :] * 1
    out = np.full(rr.shape, np.nan, dtype=np.float32)
    ok = (rr >= 0) & (rr < grid.shape[0]) & (cc >= 0) & (cc < grid.shape[1])
    out[ok] = grid[rr[ok], cc[ok]]
    return out


def direction_info(
    grid: OccupancyGrid, x: float, y: float, d: Direction, blocked: np.ndarray | None = None
) -> DirectionInfo:
    """Range and Distance for one direction at (x, y); ``blocked`` marks extra no-go cells
    (for example the gateways of the place, so the robot stays in it)."""
    res = grid.resolution_m
    data = grid.data
    if blocked is not None:
        data = np.where(blocked, OCCUPIED, data).astype(np.float32)
    r, c = grid.world_to_cell(x, y)
    half = int(round(HALF_WIDTH_M / res))
    block_depth = int(np.ceil((STEP_M + BODY_RADIUS_M) / res))
    block = _strip(data, r, c, d, half, 1, block_depth)
    in_range = not bool((block == OCCUPIED).any() or np.isnan(block).any())
    far = int(round(max(grid.rows, grid.cols)))
    strip = _strip(data, r, c, d, half, 1, far)
    distance = TERMINAL
    for k in range(strip.shape[0]):
        row = strip[k]
        if (row == OCCUPIED).any():
            distance = TERMINAL
            break
        if np.isnan(row).any() or (row == UNKNOWN).any():
            distance = (k + 1) * res
            break
    return DirectionInfo(d, in_range, distance)


def determine_move_direction(
    grid: OccupancyGrid,
    x: float,
    y: float,
    previous: Direction | None,
    blocked: np.ndarray | None = None,
) -> Direction | None:
    """Figure 7: the available direction with the most distant unknown, or None."""
    infos = [direction_info(grid, x, y, d, blocked) for d in ORDER]
    return choose(infos, previous)


def choose(infos: list[DirectionInfo], previous: Direction | None) -> Direction | None:
    """The decision rule of Figure 7 over computed Range / Distance values."""
    back = previous.opposite if previous is not None else None
    candidates = [
        i for i in infos if i.in_range and i.distance_m != TERMINAL and i.direction is not back
    ]
    if not candidates:
        return None
    best = max(i.distance_m for i in candidates)
    for i in candidates:  # ORDER is N, E, S, W
        if i.distance_m == best:
            return i.direction
    return None
