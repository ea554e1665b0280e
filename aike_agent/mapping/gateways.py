"""Gateway determination (paper section 4.3): doorways as gaps in the walls.

A gateway is a run of free cells along a grid row (or column) that is longer than the wall
smoothing threshold and shorter than ``MAX_WIDTH_M``, closed at both ends by wall cells. The
paper's doorways are 0.5-1.1 m (``PAPER_MAX_WIDTH_M``); real buildings have double doors,
archways and open corridor ends up to 3 m (issue 9), so the default admits those. A few unknown
cells inside the run (a sonar's specular miss at a jamb) do not close it. To
keep the false gateways the paper reports out, the walls at both ends must continue in line
with the run (a gap *in a wall*, not between a wall and a free-standing obstacle), and the
cells either side of the gap must be free or unexplored (a passage through the wall).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from aike_agent.mapping.cleanup import SMOOTHING_CELLS
from aike_agent.mapping.planning import home_region
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

MIN_WIDTH_M = 0.5
MAX_WIDTH_M = 3.0
PAPER_MAX_WIDTH_M = 1.1
#: Passages narrower than this are kept out of even before their walls show a doorway.
NARROW_MAX_M = 1.1
#: ...and, under issue 9's rule (a passage that is a pinch), narrower than this: a single door
#: (0.8-0.9 m clear, drawn a cell or two narrower by the sonar's fringe at its jambs). A wider
#: pinch in a sonar map is as often a passage between furniture or between wall fragments of
#: the place's own walls, and keeping out of it left parts of rooms unexplored. Chosen on the
#: development half of the real plans, judged on the held-out half
#: (``benchmarks/bench_pinch_narrow.py`` -> docs/PINCH_NARROW.md: 0.8 to 1.1 m, two seeds).
PINCH_NARROW_MAX_M = 1.0
#: At most this share of a gap's cells may be unknown (not yet seen free).
MAX_UNKNOWN_SHARE = 0.25
#: A gateway with nothing seen behind it is this much less sure.
UNSEEN_CONFIDENCE = 0.5
JAMB_CELLS = 3
#: An occupied component smaller than this is speckle, not a wall that can bound a doorway.
MIN_WALL_CELLS = 4
#: A pinch (issue 9): within this distance across a gap, on both sides, the free space is
#: wider by at least WIDER_M (a door's depth in a wall, and the wall's fringe in a sonar map).
PROBE_M = 0.6
WIDER_M = 0.4
#: A doorway's passage, gap or narrow, runs on at most this far (m) past a gateway's probe:
#: the side of a door in a thick wall is read where the passage ends.
PASSAGE_M = 0.6


@dataclass(frozen=True)
class Gateway:
    """A doorway: centre (x, y) in the map's frame, width in metres, and the axis its gap runs
    along ("x": the door is in a wall running east-west, so it is crossed north-south)."""

    x: float
    y: float
    width: float
    axis: str
    cells: tuple[tuple[int, int], ...] = ()
    confidence: float = 1.0  # 0..1: how much of the gap is seen free, and both sides seen
    #: The heading across the gap (radians, CCW from east) when the gap is not along a grid
    #: axis or its way out of the place is known; None: given by ``axis``.
    across: float | None = None

    @property
    def direction(self) -> float:
        """The heading (radians, CCW from east) of a crossing: across the gap (out of the place
        when known), else northwards for a gap along x, eastwards for one along y."""
        if self.across is not None:
            return self.across
        return math.pi / 2 if self.axis == "x" else 0.0

    @property
    def horizontal(self) -> bool:
        """True when the opening runs along x (what the renderer draws)."""
        return self.axis == "x"

    def as_dict(self) -> dict[str, float | str]:
        """The JSON form: x, y, width, axis, direction (radians), confidence."""
        return {
            "x": round(self.x, 3),
            "y": round(self.y, 3),
            "width": round(self.width, 3),
            "axis": self.axis,
            "direction": round(self.direction, 4),
            "confidence": round(self.confidence, 3),
        }


def _row_gaps(
    data: np.ndarray,
    res: float,
    min_cells: int,
    max_cells: int,
    unknown_share: float,
    stepped: bool = False,
) -> list[tuple[int, int, int]]:
    """(row, first col, last col) of qualifying gaps along rows. ``stepped``: the gap is
    read on the row and the rows either side together (a wall cell in any of them closes
    the row there), and its two jambs lie in line in two rows next to each other (each
    ``JAMB_CELLS`` wall cells along one row): a door whose wall is drawn a cell apart either
    side of it."""
    occ = data == OCCUPIED
    free = data == FREE
    bound = occ
    if stepped:
        bound = occ.copy()
        bound[1:] |= occ[:-1]
        bound[:-1] |= occ[1:]
    open_ = ~bound
    rows, cols = data.shape
    out = []
    for r in range(rows):
        row_free = open_[r]
        if not free[r].any():
            continue
        c = 0
        while c < cols:
            if not row_free[c]:
                c += 1
                continue
            start = c
            while c < cols and row_free[c]:
                c += 1
            end = c - 1
            n = end - start + 1
            if not (min_cells <= n <= max_cells):
                continue
            if not free[r, start] or not free[r, end]:
                continue  # the gap's ends touch its jambs as free cells
            if 1.0 - free[r, start : end + 1].mean() > unknown_share + 1e-9:
                continue
            if start - JAMB_CELLS < 0 or end + JAMB_CELLS >= cols:
                continue
            if stepped:
                west = _jamb_row(occ, r, start - JAMB_CELLS, start)
                east = _jamb_row(occ, r, end + 1, end + 1 + JAMB_CELLS)
                if west is None or east is None or abs(west - east) != 1:
                    continue
            elif not (
                occ[r, start - JAMB_CELLS : start].all()
                and occ[r, end + 1 : end + 1 + JAMB_CELLS].all()
            ):
                continue
            # a passage: the cells just beside the gap (both sides) are mostly not wall
            ok = True
            for side in (-2, 2):
                rr = r + side
                if not (0 <= rr < rows) or occ[rr, start : end + 1].mean() > 0.34:
                    ok = False
            if ok:
                out.append((r, start, end))
    del res
    return out


def _jamb_row(occ: np.ndarray, r: int, c0: int, c1: int) -> int | None:
    """The one row of ``r - 1 .. r + 1`` whose cells ``c0 .. c1 - 1`` are all wall (a jamb
    in line), or None when none or more than one is."""
    rows = [rr for rr in (r - 1, r, r + 1) if 0 <= rr < occ.shape[0] and occ[rr, c0:c1].all()]
    return rows[0] if len(rows) == 1 else None


def _merge(gaps: list[tuple[int, int, int]]) -> list[list[tuple[int, int, int]]]:
    """Group gaps in adjacent rows that overlap (one doorway seen in a thick wall)."""
    groups: list[list[tuple[int, int, int]]] = []
    for g in sorted(gaps):
        for grp in groups:
            r, a, b = grp[-1]
            if g[0] - r <= 1 and not (g[2] < a or g[1] > b):
                grp.append(g)
                break
        else:
            groups.append([g])
    return groups


def _stepped_gaps(
    data: np.ndarray, res: float, min_cells: int, max_cells: int, unknown_share: float
) -> list[tuple[int, int, int]]:
    """The gaps along rows, and those of a wall stepped a cell at its door
    (``_row_gaps(stepped=True)``) that no gap of its own row or the rows beside overlaps (a
    door in a straight wall is read on its row, as without the step)."""
    plain = _row_gaps(data, res, min_cells, max_cells, unknown_share)
    extra = [
        g
        for g in _row_gaps(data, res, min_cells, max_cells, unknown_share, stepped=True)
        if not any(abs(g[0] - p[0]) <= 1 and g[1] <= p[2] and p[1] <= g[2] for p in plain)
    ]
    return plain + extra


def find_gateways(
    grid: OccupancyGrid,
    smoothing_cells: int = SMOOTHING_CELLS,
    max_width_m: float = MAX_WIDTH_M,
    max_unknown_share: float = MAX_UNKNOWN_SHARE,
    stepped: bool = False,
) -> list[Gateway]:
    """All gateways of a (cleaned) place map, from the smallest a body passes to
    ``max_width_m``, with at most ``max_unknown_share`` of a gap's cells unknown (the paper:
    none). ``stepped``: also the doors of walls drawn a cell apart either side of them (the
    belief drifted by a cell between the scans that drew the two pieces), whose jambs lie
    in rows beside each other, so that no one row shows the gap between them."""
    res = grid.resolution_m
    min_cells = max(smoothing_cells + 1, int(np.ceil(MIN_WIDTH_M / res - 1e-9)))
    max_cells = int(np.floor(max_width_m / res - 1e-9))
    gaps = _stepped_gaps if stepped else _row_gaps
    found: list[Gateway] = []
    for axis, data in (("x", grid.data), ("y", grid.data.T)):
        for grp in _merge(gaps(data, res, min_cells, max_cells, max_unknown_share)):
            cells = tuple((r, c) for r, a, b in grp for c in range(a, b + 1))
            r_mid = sum(g[0] for g in grp) / len(grp)
            a = min(g[1] for g in grp)
            b = max(g[2] for g in grp)
            width = (min(g[2] - g[1] for g in grp) + 1) * res
            if axis == "x":
                x, y = grid.cell_to_world(r_mid, (a + b) / 2)
                rc = cells
            else:
                x, y = grid.cell_to_world((a + b) / 2, r_mid)
                rc = tuple((c, r) for r, c in cells)
            seen = float(np.mean([grid.data[r, c] == FREE for r, c in rc]))
            found.append(Gateway(x, y, width, axis, rc, confidence=seen))
    return found


def gateway_mask(grid: OccupancyGrid, gateways: list[Gateway]) -> np.ndarray:
    """Bool mask of the given gateways' cells: a virtual wall keeping a robot in its place."""
    mask = np.zeros(grid.data.shape, dtype=bool)
    for g in gateways:
        for r, c in g.cells:
            mask[r, c] = True
    return mask


def _run_widths(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per cell: the width in cells of its row run between the nearest ``occ`` cells either
    side (a large number where a side has none), and that run's first and last ``occ``
    column."""
    rows, cols = occ.shape
    idx = np.broadcast_to(np.arange(cols), occ.shape)
    prev = np.maximum.accumulate(np.where(occ, idx, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(occ, idx, cols)[:, ::-1], axis=1)[:, ::-1]
    run = np.where((prev >= 0) & (nxt < cols), nxt - prev - 1, 10 * cols)
    return np.where(occ, 0, run), prev, nxt


def _pinched_rows(run: np.ndarray, res: float) -> np.ndarray:
    """Cells whose row run is a pinch: within PROBE_M across it, on both sides, a row run
    through the same column is at least WIDER_M wider (or has no wall on a side). A doorway
    is one; a corridor of one width is none along its length."""
    k = max(1, int(round(PROBE_M / res)))
    margin = int(round(WIDER_M / res))
    wider = {-1: np.zeros(run.shape, dtype=bool), 1: np.zeros(run.shape, dtype=bool)}
    for d in range(1, k + 1):
        wider[1][:-d] |= run[d:] >= run[:-d] + margin
        wider[-1][d:] |= run[:-d] >= run[d:] + margin
    return wider[-1] & wider[1]


def _narrow_rows(
    data: np.ndarray, occ: np.ndarray, res: float, min_cells: int, pinch: bool
) -> np.ndarray:
    """Free cells lying in a row run between two ``occ`` cells narrower than NARROW_MAX_M
    (``pinch``: narrower than PINCH_NARROW_MAX_M, and only runs that are a pinch at their
    middle, ``_pinched_rows``)."""
    run, prev, nxt = _run_widths(occ)
    max_m = PINCH_NARROW_MAX_M if pinch else NARROW_MAX_M
    narrow = (data == FREE) & (run >= min_cells) & (run * res < max_m)
    if not pinch:
        return narrow
    mid = np.clip((prev + nxt) // 2, 0, occ.shape[1] - 1)
    pinched = _pinched_rows(run, res)
    return narrow & np.take_along_axis(pinched, mid, axis=1)


def narrow_mask(
    grid: OccupancyGrid, smoothing_cells: int = SMOOTHING_CELLS, pinch: bool = False
) -> np.ndarray:
    """Free cells of passages narrower than a gateway's maximum width, along a row or a column,
    between walls: where a doorway may be. The explorer does not cross them, so it stays in its
    place even before the doorway's walls are mapped well enough to find the gateway itself.
    ``pinch`` (issue 9): only where the passage is narrower than on both sides of it, so a
    corridor narrower than a door is not cut along its length, and only passages of a single
    door's width (``PINCH_NARROW_MAX_M``)."""
    res = grid.resolution_m
    m = smoothing_cells + 1
    # only walls bound a passage: lone occupied cells (sensor speckle, a bump) do not
    occ = grid.data == OCCUPIED
    labels, n = ndimage.label(occ, structure=np.ones((3, 3), dtype=bool))
    if n:
        sizes = np.bincount(labels.ravel())
        occ = occ & (sizes[labels] >= MIN_WALL_CELLS)
    rows = _narrow_rows(grid.data, occ, res, m, pinch)
    cols = _narrow_rows(grid.data.T, occ.T, res, m, pinch).T
    return rows | cols


def pinches(grid: OccupancyGrid, gateways: list[Gateway]) -> list[Gateway]:
    """The gateways where the free space narrows (``_pinched_rows`` at the gap's middle): a
    cross-section of a corridor, between its two walls, is a gap of the same shape as a door
    but bounds no place (issue 9: corridors were cut into pieces while being explored)."""
    if not gateways:
        return []
    occ = grid.data == OCCUPIED
    res = grid.resolution_m
    pinched = {
        "x": _pinched_rows(_run_widths(occ)[0], res),
        "y": _pinched_rows(_run_widths(occ.T)[0], res).T,
    }
    out = []
    for g in gateways:
        r, c = grid.world_to_cell(g.x, g.y)
        if grid.in_bounds(r, c) and pinched[g.axis][r, c]:
            out.append(g)
    return out


def separating(grid: OccupancyGrid, gateways: list[Gateway], probe_m: float = 0.4) -> list[Gateway]:
    """The gateways whose two sides are not joined by free space around them: a gap between
    two desks in a row, or between a cupboard and a wall, has the room on both sides and does
    not bound a place. A side not seen yet keeps the gateway (it may be a doorway)."""
    if not gateways:
        return []
    base = (grid.data == FREE) & ~narrow_mask(grid)
    out = []
    for g in gateways:
        open_ = base & ~gateway_mask(grid, [g])
        labels, _ = ndimage.label(open_)
        dx, dy = (0.0, probe_m) if g.axis == "x" else (probe_m, 0.0)
        sides = []
        for sgn in (-1, 1):
            r, c = grid.world_to_cell(g.x + sgn * dx, g.y + sgn * dy)
            sides.append(int(labels[r, c]) if grid.in_bounds(r, c) else 0)
        if sides[0] == 0 or sides[1] == 0 or sides[0] != sides[1]:
            out.append(g)
    return out


def place_gateways(
    grid: OccupancyGrid,
    gateways: list[Gateway],
    home: tuple[float, float],
    probe_m: float = 0.4,
    passage_m: float = PASSAGE_M,
) -> list[Gateway]:
    """The gateways that lead out of the place around ``home``: one side of the gap lies in
    the place (free space connected to home without crossing a gap or a narrow passage) and
    the other does not (free space of another place, or space not seen yet). A gap with the
    place on both sides (between a free-standing obstacle and a wall, say) is not a way to
    another place, nor is one with a wall behind it. Each side is read ``probe_m`` off the
    gap's line or, inside the doorway's passage, where the passage ends (``passage_m``
    further at most: a door in a thick wall)."""
    blocked = gateway_mask(grid, gateways) | narrow_mask(grid)
    place = home_region((grid.data == FREE) & ~blocked, grid, home)
    if not place.any():
        return []
    out = []
    for g in gateways:
        sides = [_side(grid, place, blocked, g, sgn, probe_m, passage_m) for sgn in (-1, 1)]
        # the place on one side; on the other, space beyond or space not seen yet (a sonar
        # rarely sees far through a doorway it passes at an angle; an agent checks by
        # feeling for the opening before it crosses)
        if sorted(sides) not in (["beyond", "place"], ["place", "unseen"]):
            continue
        out_heading = g.direction if sides[1] != "place" else g.direction + math.pi
        if g.across is not None:  # the way out of the place, when the heading is free
            g = replace(g, across=math.atan2(math.sin(out_heading), math.cos(out_heading)))
        if "unseen" in sides:
            # nothing seen behind it yet: a doorway, or a gap between wall fragments
            g = replace(g, confidence=g.confidence * UNSEEN_CONFIDENCE)
        out.append(g)
    return out


def _side(
    grid: OccupancyGrid,
    place: np.ndarray,
    blocked: np.ndarray,
    g: Gateway,
    sgn: int,
    probe_m: float,
    passage_m: float,
) -> str:
    """What lies on one side of gateway ``g`` (``sgn``: along its direction or against it):
    "place", "beyond" (free space of another place), "wall" or "unseen". Read ``probe_m``
    from its line and, where that cell is part of the doorway's own passage (a gap or
    narrow passage: a door in a thick wall is one), on past it to the first cell outside
    it, ``passage_m`` at most."""
    ux, uy = math.cos(g.direction), math.sin(g.direction)
    step = grid.resolution_m
    t = probe_m
    while True:
        r, c = grid.world_to_cell(g.x + sgn * ux * t, g.y + sgn * uy * t)
        if not grid.in_bounds(r, c) or grid.data[r, c] == UNKNOWN:
            return "unseen"
        if grid.data[r, c] == OCCUPIED:
            return "wall"
        if place[r, c]:
            return "place"
        if not blocked[r, c] or t >= probe_m + passage_m:
            return "beyond"
        t += step
