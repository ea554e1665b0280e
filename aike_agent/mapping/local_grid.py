"""The sonar model and the 2 m sliding local grid (paper section 4.1, Figure 6).

``update_local_grid`` copies the place map under the robot into a 2 m x 2 m local grid,
``map_local_grid`` writes one full-turn scan's evidence into it, and ``update_local_map``
puts it back. A cell inside a sonar cone and short of its echo is free; a cell on the echo's
arc is occupied. The scan is consolidated before anything is committed, as the paper asks
("get the best possible data before committing"): within one scan, a cell that more beams saw
through than saw as an echo is free. Occupied cells are persistent: once committed, no later
free reading clears them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from aike_agent.robot.base import SONAR_CONE_RAD, ScanRay
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

LOCAL_SIZE_M = 2.0
#: The echo's arc covers cells whose centre lies from ``ARC_NEAR_M`` short of the range to
#: ``ARC_FAR_M`` beyond it: the cell holding the wall's face. The band leans outward because
#: the lowest of several noisy readings falls a little short of the true range.
ARC_NEAR_M = 0.03
ARC_FAR_M = 0.07
#: A sonar echoes from a wall met within this angle of its normal.
ECHO_LIMIT_RAD = np.radians(25.0)
#: Half-width of the arc kept from a beam that heard a corner or an edge.
AXIS_HALF_RAD = np.radians(4.0)


def local_window(
    grid: OccupancyGrid, x: float, y: float, size_m: float = LOCAL_SIZE_M
) -> tuple[slice, slice]:
    """Row and column slices of the ``size_m`` square of cells centred on (x, y), clipped."""
    half = int(round(size_m / grid.resolution_m / 2))
    r, c = grid.world_to_cell(x, y)
    return (
        slice(max(r - half, 0), min(r + half, grid.rows)),
        slice(max(c - half, 0), min(c + half, grid.cols)),
    )


def update_local_grid(grid: OccupancyGrid, window: tuple[slice, slice]) -> np.ndarray:
    """Figure 6 ``updateLocalGrid``: the place map's cells under the local grid (a copy)."""
    return grid.data[window].copy()


def scan_evidence(
    grid: OccupancyGrid,
    window: tuple[slice, slice],
    rays: Sequence[ScanRay],
    wall_within_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per local-grid cell, how many beams of the scan saw it as an echo and as free space.

    The paper assumes orthogonal walls (section 3), and a sonar echoes from a wall only near
    its normal. So a beam whose cone is within ``ECHO_LIMIT + half the cone`` of a grid axis
    heard the wall whose normal is that axis: the echo came from the ray nearest the normal,
    the wall lies on the line at perpendicular distance ``d`` and the occupied evidence is that
    line (not the arc, which bends into free space). Free space is the cone short of that
    line. A beam far from every axis heard a corner or an edge: its evidence is the arc near
    its axis, free space the cone short of the range. With ``wall_within_m``, echoes farther
    than that give no wall evidence (a far echo is often a multipath or a smeared cone: free
    space is trusted further than walls)."""
    rs, cs = window
    rows = np.arange(rs.start, rs.stop)
    cols = np.arange(cs.start, cs.stop)
    cx = grid.origin[0] + (cols + 0.5) * grid.resolution_m
    cy = grid.origin[1] + (rows + 0.5) * grid.resolution_m
    gx, gy = np.meshgrid(cx, cy)  # (rows, cols)
    valid = [r for r in rays if r.range_m is not None]
    shape = gx.shape
    if not valid:
        return np.zeros(shape, dtype=np.int32), np.zeros(shape, dtype=np.int32)
    sx = np.array([r.x for r in valid])[:, None, None]
    sy = np.array([r.y for r in valid])[:, None, None]
    phi = np.array([r.bearing for r in valid])[:, None, None]
    rng = np.array([r.range_m for r in valid], dtype=np.float64)[:, None, None]
    half = SONAR_CONE_RAD / 2
    # the grid axis nearest each beam, and how far off it the beam points
    normal = np.round(phi / (np.pi / 2)) * (np.pi / 2)
    beam_off = _wrap(phi - normal)
    walled = np.abs(beam_off) <= ECHO_LIMIT_RAD + half
    echo_off = np.clip(-beam_off, -half, half) + beam_off  # echo ray's angle from the normal
    d = rng * np.cos(echo_off)  # perpendicular distance of the wall line
    dx, dy = gx[None] - sx, gy[None] - sy
    rho = np.hypot(dx, dy)
    ang = np.arctan2(dy, dx)
    in_cone = np.abs(_wrap(ang - phi)) <= half
    depth = dx * np.cos(normal) + dy * np.sin(normal)
    off_n = np.abs(_wrap(ang - normal))
    line = (
        walled
        & in_cone
        & (off_n < ECHO_LIMIT_RAD)
        & (depth > d - ARC_NEAR_M)
        & (depth <= d + ARC_FAR_M)
    )
    line_free = walled & in_cone & (depth <= d - ARC_NEAR_M) & (rho <= rng - ARC_NEAR_M)
    axis = np.abs(_wrap(ang - phi)) <= AXIS_HALF_RAD
    arc = ~walled & axis & (rho > rng - ARC_NEAR_M) & (rho <= rng + ARC_FAR_M)
    arc_free = ~walled & in_cone & (rho <= rng - ARC_NEAR_M)
    occ = line | arc
    if wall_within_m is not None:
        occ &= rho <= wall_within_m
    n_occ = occ.sum(axis=0).astype(np.int32)
    n_free = (line_free | arc_free).sum(axis=0).astype(np.int32)
    return n_occ, n_free


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def map_local_grid(local: np.ndarray, n_occ: np.ndarray, n_free: np.ndarray) -> np.ndarray:
    """Figure 6 ``mapLocalGrid``: commit consolidated evidence; occupied stays occupied."""
    out = local.copy()
    occ = (n_occ > 0) & (n_occ > n_free)
    free = (n_free > 0) & ~occ
    out[free & (out == UNKNOWN)] = FREE
    out[occ] = OCCUPIED
    return out


def update_local_map(grid: OccupancyGrid, window: tuple[slice, slice], local: np.ndarray) -> None:
    """Figure 6 ``updateLocalMap``: write the local grid back into the place map."""
    grid.data[window] = local


def apply_scan(
    grid: OccupancyGrid,
    x: float,
    y: float,
    rays: Sequence[ScanRay],
    size_m: float = LOCAL_SIZE_M,
    wall_within_m: float | None = None,
) -> np.ndarray:
    """One MapPlace mapping pass at (x, y): map -> local grid -> sonar evidence -> map, the
    local grid ``size_m`` square (the paper's: 2 m), walls only from echoes within
    ``wall_within_m`` when given. Returns the updated local grid."""
    window = local_window(grid, x, y, size_m)
    local = update_local_grid(grid, window)
    n_occ, n_free = scan_evidence(grid, window, rays, wall_within_m)
    local = map_local_grid(local, n_occ, n_free)
    update_local_map(grid, window, local)
    return local
