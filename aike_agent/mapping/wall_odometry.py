"""Wall odometry: the walls a robot sees square-on tell how far its dead reckoning slipped.

The paper assumes orthogonal walls, and the maps are drawn on the odometry frame's axes. A
sonar pointed along an axis at a wall square to it reads the perpendicular distance whatever
small heading error the robot has (the 30 degree cone holds the normal), so each full-turn
scan places the walls to the east, north, west and south at a coordinate in the odometry
frame. The walls do not move: when the same wall is seen at a different coordinate after a
move, the belief slipped by that much along that axis. The slip across the direction of the
move is the heading error the robot drove with.

Only clear evidence counts: several beams agreeing on the wall, the wall near enough for a
plateau of echoes, and the same wall before and after (a doorway, or another robot, shows up
as a jump and is ignored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aike_agent.robot.base import ScanRay, normalize_angle
from shared.grid import OCCUPIED, UNKNOWN, OccupancyGrid

#: Beams within this of an axis count as pointing along it.
AXIS_TOL_RAD = math.radians(3.0)
#: Walls nearer than this give a plateau of echoes (farther, the cone's footprint grows).
MAX_WALL_M = 3.5
MIN_BEAMS = 3
#: Beams on one wall agree within this.
WALL_SPREAD_M = 0.05
#: A wall that moved more than this between two scans is not the same wall.
SAME_WALL_M = 0.15
#: Walls on both sides of one axis agree within this, or the axis is not used.
AXIS_AGREE_M = 0.05
#: A move shorter than this says too little about heading.
MIN_MOVE_FOR_HEADING_M = 0.3

#: The four axis directions: east, north, west, south.
AXES = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


def wall_coordinates(rays: list[ScanRay]) -> list[float | None]:
    """Per axis (east, north, west, south): where the wall square to it lies in the odometry
    frame, as the coordinate along that axis's own line (x for east/west, y for north/south),
    or None when the scan does not show one clearly."""
    out: list[float | None] = []
    for k, (ux, uy) in enumerate(AXES):
        axis_angle = math.atan2(uy, ux)
        vals = []
        for r in rays:
            if r.range_m is None or r.range_m > MAX_WALL_M:
                continue
            if abs(normalize_angle(r.bearing - axis_angle)) > AXIS_TOL_RAD:
                continue
            along = r.x * ux + r.y * uy + r.range_m  # distance along the axis
            vals.append(along)
        if len(vals) < MIN_BEAMS:
            out.append(None)
            continue
        v = np.sort(np.asarray(vals))
        # the nearest echoes are the wall; farther ones are side lobes through a gap
        near = v[: max(MIN_BEAMS, len(v) // 2)]
        if near[-1] - near[0] > WALL_SPREAD_M:
            out.append(None)
            continue
        w = float(np.median(near))
        out.append(w if k < 2 else -w)  # west and south: back to the x / y coordinate
    return out


def shift_walls(walls: list[float | None], dx: float, dy: float) -> list[float | None]:
    """Wall coordinates (as ``wall_coordinates`` gives them) with (dx, dy) taken off: in a
    frame whose origin lies at (dx, dy)."""
    return [None if w is None else w - (dx if k % 2 == 0 else dy) for k, w in enumerate(walls)]


@dataclass(frozen=True)
class Slip:
    """How much the belief slipped between two scans: position (dx, dy) and heading."""

    dx: float
    dy: float
    dtheta: float | None  # None when the move says nothing about heading


def slip_between(
    before: list[float | None],
    after: list[float | None],
    moved: tuple[float, float],
    same_wall_m: float = SAME_WALL_M,
) -> Slip | None:
    """The belief's slip from the walls seen ``before`` and ``after`` a move of ``moved``
    (believed, odometry frame). None when no axis shows the same wall twice (walls more
    than ``same_wall_m`` apart are not the same)."""
    per_axis: list[float | None] = []
    for axis in range(2):  # x from east/west walls, y from north/south
        diffs = [
            a - b
            for b, a in ((before[axis], after[axis]), (before[axis + 2], after[axis + 2]))
            if a is not None and b is not None and abs(a - b) <= same_wall_m
        ]
        if not diffs or (len(diffs) == 2 and abs(diffs[0] - diffs[1]) > AXIS_AGREE_M):
            per_axis.append(None)
        else:
            per_axis.append(float(np.mean(diffs)))
    ex, ey = per_axis
    if ex is None and ey is None:
        return None
    mx, my = moved
    dist = math.hypot(mx, my)
    dtheta = None
    if dist >= MIN_MOVE_FOR_HEADING_M:
        # only the slip across the move tells the heading: it needs that axis
        lateral_x, lateral_y = -my / dist, mx / dist
        needs_x, needs_y = abs(lateral_x) > 0.2, abs(lateral_y) > 0.2
        if not (needs_x and ex is None) and not (needs_y and ey is None):
            cross = mx * (ey or 0.0) - my * (ex or 0.0)
            dtheta = cross / (dist * dist)  # belief heading minus true heading
    return Slip(ex or 0.0, ey or 0.0, dtheta)


def map_walls(grid: OccupancyGrid, x: float, y: float) -> list[float | None]:
    """Per axis (east, north, west, south): where a map has the first wall seen from (x, y)
    along that axis (the wall cell's middle, as ``wall_coordinates`` gives a scan's), or None
    when the map shows none within ``MAX_WALL_M`` (or unknown space comes first)."""
    res = grid.resolution_m
    r0, c0 = grid.world_to_cell(x, y)
    out: list[float | None] = []
    for ux, uy in AXES:
        found: float | None = None
        for k in range(1, int(MAX_WALL_M / res) + 1):
            r, c = r0 + int(uy) * k, c0 + int(ux) * k
            if not grid.in_bounds(r, c) or grid.data[r, c] == UNKNOWN:
                break
            if grid.data[r, c] == OCCUPIED:
                wx, wy = grid.cell_to_world(r, c)
                found = wx if ux else wy
                break
        out.append(found)
    return out
