"""Gateways where the free space narrows (issue 9): critical points of the distance transform.

The method that leads the room-segmentation benchmark (the Voronoi segmentation) cuts free space
at the *critical points* of its skeleton: points of the skeleton whose clearance is least
around them, with their two nearest walls on opposite sides; the critical line joins those two
wall points. Here, on a cleaned place map (walls: occupied cells; unknown cells are not walls):

1. the distance transform gives each free cell its clearance and its nearest wall cell; a free
   cell is on the *skeleton* when a neighbour's nearest wall cell lies far from its own and on
   the other side of it (the two *basis points*: the jambs of a gap);
2. a skeleton cell is *critical* when its clearance is the least of the skeleton within
   ``PINCH_M`` and the free space within ``PINCH_M`` is wider by ``WIDER_M`` (a door, an
   archway, the open end of a corridor into a hall, but not the middle of a corridor);
3. its gap, jamb to jamb, is ``MIN_WIDTH_M`` to ``MAX_WIDTH_M`` wide; a jamb is a wall's end
   or a wall running on in line with the gap, not a wall met face on in mid-wall (a cut across
   a room to a flat wall); both sides of the line are seen free beyond a wall's thickness (a
   gap between wall fragments with only the sonar's fringe behind it is none); and the two
   sides join by no short way around (the gap between a desk and a wall is none).

Each cluster of critical cells gives one gateway: the centre of the jamb-to-jamb line, its
width, the direction across it (``Gateway.across``) and a confidence (the share of the line
seen free). ``building_gateways`` adds the gaps in walls along the grid that the skeleton
misses (``gateways.find_gateways``) under the same tests of both sides.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy import ndimage

from aike_agent.mapping.gateways import (
    MAX_WIDTH_M,
    MIN_WIDTH_M,
    Gateway,
    find_gateways,
    pinches,
    separating,
)
from shared.grid import FREE, OCCUPIED, OccupancyGrid

#: The two nearest wall points of a skeleton cell lie at least this far apart in angle, seen
#: from it (cosine: 120 degrees).
OPPOSITE_COS = -0.5
#: A critical point's clearance is least on the skeleton within this distance (m)...
PINCH_M = 0.5
#: ...and the free space there is this much wider (m) somewhere.
WIDER_M = 0.4
#: The sides of a gap must join by no way shorter than this many times its width plus
#: AROUND_M (m) through the free space around it.
AROUND_WIDTHS = 2.0
AROUND_M = 2.0
#: Both sides of a gap's line are seen free this far (m) from its middle.
DEPTH_M = 0.3
#: A gap along the grid has free space seen this far (m) on both sides.
GAP_DEPTH_M = 0.2
#: A jamb meets a wall face on when wall cells lie FACE_FROM to FACE_TO cells from it within
#: FACE_HALF_ANGLE (radians) of across the gap, both ways.
FACE_FROM = 3
FACE_TO = 5
FACE_HALF_ANGLE = 0.7
#: Wall components smaller than this (cells) are speckle, not jambs.
MIN_JAMB_CELLS = 3


def _line_cells(
    a: tuple[float, float], b: tuple[float, float], shape: tuple[int, int]
) -> list[tuple[int, int]]:
    """The cells of the segment a-b (row, col floats), 4-connected so that it blocks a flood."""
    n = int(math.ceil(max(abs(b[0] - a[0]), abs(b[1] - a[1])) * 2)) + 1
    cells: list[tuple[int, int]] = []
    for t in np.linspace(0.0, 1.0, n):
        rc = (int(round(a[0] + (b[0] - a[0]) * t)), int(round(a[1] + (b[1] - a[1]) * t)))
        if cells and rc[0] != cells[-1][0] and rc[1] != cells[-1][1]:
            cells.append((cells[-1][0], rc[1]))  # close the diagonal step
        if not cells or cells[-1] != rc:
            cells.append(rc)
    return [(r, c) for r, c in cells if 0 <= r < shape[0] and 0 <= c < shape[1]]


def _joined_around(
    free: np.ndarray, line: list[tuple[int, int]], sides: tuple[tuple[int, int], ...], steps: int
) -> bool:
    """Whether the two side cells join through free space in at most ``steps`` cells, the
    gap's line blocked."""
    (r0, c0), (r1, c1) = sides
    lo_r = max(min(r0, r1) - steps, 0)
    lo_c = max(min(c0, c1) - steps, 0)
    hi_r = min(max(r0, r1) + steps + 1, free.shape[0])
    hi_c = min(max(c0, c1) + steps + 1, free.shape[1])
    win = free[lo_r:hi_r, lo_c:hi_c].copy()
    for r, c in line:
        if lo_r <= r < hi_r and lo_c <= c < hi_c:
            win[r - lo_r, c - lo_c] = False
    seed = np.zeros_like(win)
    seed[r0 - lo_r, c0 - lo_c] = True
    if not win[r0 - lo_r, c0 - lo_c] or not win[r1 - lo_r, c1 - lo_c]:
        return False
    grown = ndimage.binary_dilation(seed, mask=win, iterations=steps)
    return bool(grown[r1 - lo_r, c1 - lo_c])


def face_on(occ: np.ndarray, jamb: tuple[float, float], v: tuple[float, float]) -> bool:
    """Whether the wall at ``jamb`` (row, col) runs on both ways along ``v`` (a unit, across
    the gap): the gap's line then meets a wall face on, in mid-wall (a cut across a room to a
    flat wall), instead of ending at a wall's end or at a wall running on in line with it."""
    rows, cols = occ.shape
    base = math.atan2(v[0], v[1])
    for sgn in (0.0, math.pi):
        hit = False
        for ang in np.linspace(-FACE_HALF_ANGLE, FACE_HALF_ANGLE, 7):
            th = base + sgn + ang
            for k in range(FACE_FROM, FACE_TO + 1):
                r = int(round(jamb[0] + math.sin(th) * k))
                c = int(round(jamb[1] + math.cos(th) * k))
                if 0 <= r < rows and 0 <= c < cols and occ[r, c]:
                    hit = True
                    break
            if hit:
                break
        if not hit:
            return False
    return True


def _skeleton(
    occ: np.ndarray, free: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The Voronoi skeleton of the space between walls: free cells that have two nearest
    wall points far apart and on opposite sides (their own nearest, and a neighbour's).
    Returns (skeleton mask, clearance in cells, basis point 1, basis point 2) per cell,
    basis points as (2, rows, cols) arrays of (row, col)."""
    dist, idx = ndimage.distance_transform_edt(~occ, return_indices=True)
    rows, cols = occ.shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    best = np.zeros(occ.shape)
    other = idx.copy()
    for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        nr = np.clip(rr + dr, 0, rows - 1)
        nc = np.clip(cc + dc, 0, cols - 1)
        qr, qc = idx[0][nr, nc], idx[1][nr, nc]
        sep = np.hypot(qr - idx[0], qc - idx[1])
        # the two basis points lie on opposite sides of the cell
        ar, ac = idx[0] - rr, idx[1] - cc
        br_, bc = qr - rr, qc - cc
        dot = ar * br_ + ac * bc
        norm = np.hypot(ar, ac) * np.hypot(br_, bc) + 1e-9
        opposite = dot / norm <= OPPOSITE_COS
        take = opposite & (sep > best)
        best = np.where(take, sep, best)
        other[0] = np.where(take, qr, other[0])
        other[1] = np.where(take, qc, other[1])
    skel = free & (best >= np.maximum(2.0, 1.5 * dist))
    return skel, dist, idx, other


def critical_gateways(
    grid: OccupancyGrid,
    min_width_m: float = MIN_WIDTH_M,
    max_width_m: float = MAX_WIDTH_M,
) -> list[Gateway]:
    """The gateways of a cleaned map: one per critical point of its free space (a skeleton
    cell whose clearance is least among the skeleton around it) whose gap, wall to wall, is
    ``min_width_m`` to ``max_width_m`` wide, where the space is wider before or behind it."""
    res = grid.resolution_m
    data = grid.data
    occ = data == OCCUPIED
    labels, n = ndimage.label(occ, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return []
    sizes = np.bincount(labels.ravel())
    occ = occ & (sizes[labels] >= MIN_JAMB_CELLS)
    free = data == FREE
    skel, dist, b1, b2 = _skeleton(occ, free)
    span = np.hypot(b1[0] - b2[0], b1[1] - b2[1])
    width = (span - 1) * res
    cand = skel & (width >= min_width_m - 1e-9) & (width <= max_width_m + 1e-9)
    if not cand.any():
        return []
    # least clearance along the skeleton within PINCH_M of the cell (a pinch along it: only
    # the skeleton's own branch counts, not another branch that passes near, by a wall's
    # corner or a desk)
    rad = int(math.ceil(PINCH_M / res))
    low = np.where(skel, dist, np.inf)
    for _ in range(rad):
        low = np.where(skel, np.minimum(low, ndimage.minimum_filter(
            low, size=3, mode="constant", cval=np.inf)), np.inf)
    # the free space is wider somewhere near it (before or behind the gap)
    high = ndimage.maximum_filter(np.where(free, dist, 0.0), size=2 * rad + 1)
    crit = cand & (dist <= low + 0.5) & (high * res >= dist * res + WIDER_M / 2)
    if not crit.any():
        return []
    clusters, k = ndimage.label(crit, structure=np.ones((3, 3), dtype=bool))
    # among a cluster, the cell nearest the widening (most clearance on the skeleton nearby)
    near = ndimage.uniform_filter(np.where(skel, dist, 0.0), size=2 * rad + 1)
    out = []
    for lab in range(1, k + 1):
        pts = np.argwhere(clusters == lab)
        # the cells in that order until one's gap passes the tests (the first may take its
        # basis points from another branch, past a wall's corner)
        order = np.argsort(-(near[pts[:, 0], pts[:, 1]] - 1e-3 * dist[pts[:, 0], pts[:, 1]]),
                           kind="stable")
        for j in order:
            r, c = int(pts[j][0]), int(pts[j][1])
            a = (float(b1[0][r, c]), float(b1[1][r, c]))
            b = (float(b2[0][r, c]), float(b2[1][r, c]))
            gw = _gateway(grid, free, occ, a, b, float(width[r, c]))
            if gw is not None:
                out.append(gw)
                break
    return _dedupe(out)


def _gateway(
    grid: OccupancyGrid,
    free: np.ndarray,
    occ: np.ndarray,
    a: tuple[float, float],
    b: tuple[float, float],
    width: float,
) -> Gateway | None:
    """The gateway between wall cells ``a`` and ``b`` (row, col), or None when a side of its
    line is not seen free beyond the thickness of a wall (a gap between wall fragments with
    the sonar's fringe behind it) or the sides join by a short way around."""
    res = grid.resolution_m
    ur, uc = b[0] - a[0], b[1] - a[1]
    n = math.hypot(ur, uc)
    ur, uc = ur / n, uc / n
    vr, vc = -uc, ur
    if face_on(occ, a, (vr, vc)) or face_on(occ, b, (vr, vc)):
        return None
    # the line from jamb to jamb, wall cells left out
    line = [p for p in _line_cells(a, b, free.shape) if not occ[p]]
    if not line:
        return None
    mr, mc = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
    if not _seen_through(free, (mr, mc), (vr, vc), int(math.ceil(DEPTH_M / res))):
        return None
    sides = tuple((int(round(mr + sgn * vr * 2)), int(round(mc + sgn * vc * 2))) for sgn in (1, -1))
    around = int(math.ceil((AROUND_WIDTHS * width + AROUND_M) / res))
    if _joined_around(free, line, sides, around):
        return None
    x, y = grid.cell_to_world(mr, mc)
    seen = float(np.mean([free[p] for p in line]))
    axis = "x" if abs(uc) >= abs(ur) else "y"
    return Gateway(
        float(x),
        float(y),
        float(width),
        axis,
        tuple(line),
        confidence=seen,
        across=math.atan2(vr, vc),
    )


def _seen_through(
    free: np.ndarray, mid: tuple[float, float], v: tuple[float, float], depth: int
) -> bool:
    """Whether the cells from ``mid`` (row, col) along ``v`` and against it, ``depth`` cells
    each way, are all seen free: free space on both sides of a gap's line, deeper than the
    fringe a sonar leaves beyond a wall."""
    for sgn in (1, -1):
        for k in range(1, depth + 1):
            r = int(round(mid[0] + sgn * v[0] * k))
            c = int(round(mid[1] + sgn * v[1] * k))
            if not (0 <= r < free.shape[0] and 0 <= c < free.shape[1]) or not free[r, c]:
                return False
    return True


def building_gateways(grid: OccupancyGrid, max_width_m: float = MAX_WIDTH_M) -> list[Gateway]:
    """Every opening of a cleaned map: the critical points of its free space, and the gaps in
    its walls along the grid (``find_gateways``: doors the skeleton misses where the wall
    beyond is not seen) where the free space narrows (``pinches``: a corridor's cross-section,
    wall to wall, is a gap of the same shape but bounds no place, as the explorer already
    holds while it explores), that have the place on both sides joined only through them
    (``separating``) and free space seen on both sides; one gateway per opening."""
    free = grid.data == FREE
    res = grid.resolution_m
    depth = int(math.ceil(GAP_DEPTH_M / res))
    gaps = []
    for g in separating(grid, pinches(grid, find_gateways(grid, max_width_m=max_width_m))):
        mid = grid.world_to_cell(g.x, g.y)
        v = (math.sin(g.direction), math.cos(g.direction))
        if _seen_through(free, (float(mid[0]), float(mid[1])), v, depth):
            gaps.append(replace(g, across=g.direction))  # a heading place_gateways may turn
    return _dedupe(critical_gateways(grid, max_width_m=max_width_m) + gaps)


def _dedupe(gateways: list[Gateway]) -> list[Gateway]:
    """One gateway per opening: of two whose centres lie within half the narrower width,
    the narrower (the tighter fit of the same gap)."""
    out: list[Gateway] = []
    for g in sorted(gateways, key=lambda g: g.width):
        if all(math.hypot(g.x - o.x, g.y - o.y) > 0.5 * min(g.width, o.width) for o in out):
            out.append(g)
    return out
