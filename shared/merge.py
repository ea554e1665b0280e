"""Map merging (paper 2.4): the place maps combined into one building map.

Each place has its own frame. A linked gateway carries its pose in both places' frames, which
places one frame in the other (the frames share their axes: every robot starts facing north).
Places are laid out breadth-first from a root place through linked gateways, each placement
then refined by grid matching against what is already laid (a small window around the
gateway's estimate), and the maps fused cell by cell: a wall seen in any map stays a wall
(occupancy is persistent, as in the paper), free space seen in any map is free, the rest is
unknown. Each place speaks for its own part (``own_part``): what its mapper glimpsed of the
next place through a doorway only fills in where no place's own map says anything.

Every map is first brought to one resolution (``resample``), so maps made at different
resolutions merge. The work is bounded by what is mapped: a placement is refined against only
the laid maps around it, and a place that would stretch the building map past ``max_cells``
(a link that throws it far away) is left out, with the reason, instead of the whole map
growing with it.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

#: A refinement of a placement: (partial, base, estimate) -> corrected offset (dx, dy).
Refine = Callable[[OccupancyGrid, OccupancyGrid, tuple[float, float]], tuple[float, float]]
#: One place's maps: a grid, or several (one per author) in the place's frame.
PlaceMaps = OccupancyGrid | Sequence[OccupancyGrid]
#: An axis-aligned box (x0, y0, x1, y1) in metres.
Box = tuple[float, float, float, float]


def resample(grid: OccupancyGrid, resolution_m: float) -> OccupancyGrid:
    """``grid`` on a lattice of ``resolution_m`` with the same lower-left corner, covering at
    least the same area: a cell is a wall if any wall of ``grid`` lies in it, else free if any
    free cell does, else unknown (finer grids are pooled, coarser ones split). Costs the larger
    of the two grids' cell counts."""
    if abs(grid.resolution_m - resolution_m) <= 1e-9 * resolution_m:
        return grid
    src = grid.resolution_m
    rows = max(1, int(np.ceil(grid.rows * src / resolution_m - 1e-9)))
    cols = max(1, int(np.ceil(grid.cols * src / resolution_m - 1e-9)))
    if src < resolution_m:
        # pool: each source cell's centre falls in one target cell
        tr = np.minimum(((np.arange(grid.rows) + 0.5) * src / resolution_m).astype(int), rows - 1)
        tc = np.minimum(((np.arange(grid.cols) + 0.5) * src / resolution_m).astype(int), cols - 1)
        target = (tr[:, None] * cols + tc[None, :]).ravel()
        flat = grid.data.ravel()
        occ = np.bincount(target[flat == OCCUPIED], minlength=rows * cols).reshape(rows, cols) > 0
        free = np.bincount(target[flat == FREE], minlength=rows * cols).reshape(rows, cols) > 0
    else:
        # split: each target cell takes the source cell under its centre
        sr = np.minimum(((np.arange(rows) + 0.5) * resolution_m / src).astype(int), grid.rows - 1)
        sc = np.minimum(((np.arange(cols) + 0.5) * resolution_m / src).astype(int), grid.cols - 1)
        cells = grid.data[np.ix_(sr, sc)]
        occ, free = cells == OCCUPIED, cells == FREE
    data = np.full((rows, cols), UNKNOWN, dtype=np.float32)
    data[free] = FREE
    data[occ] = OCCUPIED
    return OccupancyGrid(data, resolution_m, grid.origin, grid.yaw)


def place_offsets(
    places: Sequence[int], gateways: Sequence[Mapping[str, Any]], root: int
) -> dict[int, tuple[float, float]]:
    """For each place reachable from ``root`` through linked gateways, the vector that takes
    its frame's points into the root's frame. Each place is placed once, by the fewest links
    from the root; links that close a loop are not used, so where a loop's links disagree the
    shorter way wins. Ties go to the lower place id, then the smaller offset: the answer does
    not depend on the order the gateways are listed in."""
    links: dict[int, list[tuple[int, float, float]]] = {}
    for g in gateways:
        a, b = g.get("place_a"), g.get("place_b")
        if a is None or b is None or g.get("x_b") is None or g.get("y_b") is None:
            continue
        # p_a = p_b + (x - x_b, y - y_b)
        dx = float(g["x"]) - float(g["x_b"])
        dy = float(g["y"]) - float(g["y_b"])
        if not (np.isfinite(dx) and np.isfinite(dy)):
            continue
        links.setdefault(int(b), []).append((int(a), dx, dy))
        links.setdefault(int(a), []).append((int(b), -dx, -dy))
    offsets = {root: (0.0, 0.0)}
    frontier = [root]
    while frontier:
        # one breadth-first level at a time, each new place by its best link from the level
        found: dict[int, tuple[float, float]] = {}
        for p in sorted(frontier):
            ox, oy = offsets[p]
            for q, dx, dy in sorted(links.get(p, [])):
                # q's frame into p's: p-point = q-point - (dx, dy) when dx, dy map p into q
                if q not in offsets and q not in found and q in places:
                    found[q] = (ox - dx, oy - dy)
        offsets.update(found)
        frontier = list(found)
    return offsets


def _box(grid: OccupancyGrid, offset: tuple[float, float]) -> Box:
    x0, y0 = grid.origin[0] + offset[0], grid.origin[1] + offset[1]
    return (x0, y0, x0 + grid.cols * grid.resolution_m, y0 + grid.rows * grid.resolution_m)


def _union(boxes: Sequence[Box]) -> Box:
    return (min(b[0] for b in boxes), min(b[1] for b in boxes),
            max(b[2] for b in boxes), max(b[3] for b in boxes))


def cells_of(box: Box, res: float) -> int:
    """How many cells ``fuse`` lays out to cover ``box`` at ``res``."""
    bx0, by0 = np.floor(box[0] / res) * res, np.floor(box[1] / res) * res
    cols = int(np.ceil((box[2] - bx0) / res)) + 1
    rows = int(np.ceil((box[3] - by0) / res)) + 1
    return rows * cols


def fuse(grids: Sequence[tuple[OccupancyGrid, tuple[float, float]]],
         within: Box | None = None) -> OccupancyGrid:
    """One grid holding every (grid, offset) pair: walls win, then free, then unknown; with
    ``within``, only the part inside that box (on the same lattice as without it)."""
    if not grids:
        raise ValueError("nothing to merge")
    res = grids[0][0].resolution_m
    boxes = []
    for g, off in grids:
        if abs(g.resolution_m - res) > 1e-9:
            raise ValueError("maps to merge must share a resolution")
        boxes.append(_box(g, off))
    ux0, uy0, ux1, uy1 = _union(boxes)
    if within is not None:
        ux0, uy0 = max(ux0, within[0]), max(uy0, within[1])
        ux1, uy1 = max(min(ux1, within[2]), ux0), max(min(uy1, within[3]), uy0)
    # the lattice is anchored where it would be without ``within``
    ax = np.floor(min(b[0] for b in boxes) / res) * res
    ay = np.floor(min(b[1] for b in boxes) / res) * res
    bx0 = ax + np.floor(round((ux0 - ax) / res, 6)) * res
    by0 = ay + np.floor(round((uy0 - ay) / res, 6)) * res
    cols = int(np.ceil((ux1 - bx0) / res)) + 1
    rows = int(np.ceil((uy1 - by0) / res)) + 1
    occ = np.zeros((rows, cols), dtype=bool)
    free = np.zeros((rows, cols), dtype=bool)
    for (g, _), (x0, y0, _, _) in zip(grids, boxes, strict=True):
        r0 = int(round((y0 - by0) / res))
        c0 = int(round((x0 - bx0) / res))
        # the part of g that falls inside the output
        gr0, gc0 = max(0, -r0), max(0, -c0)
        gr1, gc1 = min(g.rows, rows - r0), min(g.cols, cols - c0)
        if gr1 <= gr0 or gc1 <= gc0:
            continue
        part = g.data[gr0:gr1, gc0:gc1]
        out = (slice(r0 + gr0, r0 + gr1), slice(c0 + gc0, c0 + gc1))
        occ[out] |= part == OCCUPIED
        free[out] |= part == FREE
    data = np.full((rows, cols), UNKNOWN, dtype=np.float32)
    data[free] = FREE
    data[occ] = OCCUPIED
    return OccupancyGrid(data, res, (float(bx0), float(by0)))


@dataclass
class Merged:
    """A building map, where each place's frame lies in it, and the places left out (why)."""

    grid: OccupancyGrid
    offsets: dict[int, tuple[float, float]]
    left_out: dict[int, str] = field(default_factory=dict)


#: How far around a place's own maps the laid maps are looked at to refine its placement
#: (more than any refinement window used here).
REFINE_REACH_M = 1.0


def _as_list(maps: PlaceMaps) -> list[OccupancyGrid]:
    return [maps] if isinstance(maps, OccupancyGrid) else list(maps)


@dataclass
class MergeMemo:
    """What ``merge_building`` may reuse from its last call, so that a new map of one place
    redoes only what that place touches: each place's prepared maps (resampled, its own part),
    under the caller's key for that place's maps, and each placement's refinement, under
    everything the refinement reads (the place's maps and estimate, and which laid maps, where,
    fall in its window). The answer is the one ``merge_building`` gives without a memo. One
    entry a place: it holds no more than the places' maps once. A memo serves one ``refine``
    and one resolution (another resolution starts it afresh)."""

    resolution_m: float | None = None
    #: place id -> (its key, its maps at the resolution, its own part)
    prepared: dict[int, tuple[Hashable, list[OccupancyGrid], OccupancyGrid]] = field(
        default_factory=dict)
    #: place id -> (what its refinement read, the placement it gave)
    refined: dict[int, tuple[Hashable, tuple[float, float]]] = field(default_factory=dict)
    #: refinements computed (memo misses) and reused, over the memo's life
    refines: int = 0
    reused: int = 0

    def nbytes(self) -> int:
        """The bytes of cell data the memo holds."""
        total = 0
        for _key, grids, part in self.prepared.values():
            held = {id(g): g for g in (*grids, part)}
            total += sum(int(g.data.nbytes) for g in held.values())
        return total


def _prepare(pid: int, maps: PlaceMaps, res: float, memo: MergeMemo | None,
             key: Hashable | None) -> tuple[list[OccupancyGrid], OccupancyGrid]:
    """A place's maps at ``res`` and its own part (its authors' own parts fused)."""
    if memo is not None and key is not None:
        hit = memo.prepared.get(pid)
        if hit is not None and hit[0] == key:
            return hit[1], hit[2]
    grids = [resample(g, res) for g in _as_list(maps)]
    own = [own_part(g) for g in grids]
    part = own[0] if len(own) == 1 else fuse([(g, (0.0, 0.0)) for g in own])
    if memo is not None and key is not None:
        memo.prepared[pid] = (key, grids, part)
    return grids, part


def _window_key(laid: Sequence[tuple[OccupancyGrid, tuple[float, float]]],
                laid_boxes: Sequence[Box], laid_keys: Sequence[Hashable], window: Box,
                res: float) -> Hashable:
    """Everything ``fuse(laid, within=window)`` depends on: the lattice's anchor, the box it
    covers, and the laid maps (by key and placement) that reach into that box (two cells of
    margin for the rounding of the box to cells)."""
    boxes = np.array(laid_boxes, dtype=np.float64)
    lo, hi = boxes[:, :2].min(axis=0), boxes[:, 2:].max(axis=0)
    ux0, uy0 = max(float(lo[0]), window[0]), max(float(lo[1]), window[1])
    ux1, uy1 = max(min(float(hi[0]), window[2]), ux0), max(min(float(hi[1]), window[3]), uy0)
    anchor = (float(np.floor(lo[0] / res)), float(np.floor(lo[1] / res)))
    m = 2 * res
    near = ((boxes[:, 0] < ux1 + m) & (boxes[:, 2] > ux0 - m)
            & (boxes[:, 1] < uy1 + m) & (boxes[:, 3] > uy0 - m))
    inside = tuple((laid_keys[i], laid[i][1]) for i in np.flatnonzero(near).tolist())
    return (anchor, (ux0, uy0, ux1, uy1), inside)


def merge_building(
    maps: Mapping[int, PlaceMaps],
    gateways: Sequence[Mapping[str, Any]],
    root: int | None = None,
    refine: Refine | None = None,
    resolution_m: float | None = None,
    max_cells: int | None = None,
    memo: MergeMemo | None = None,
    keys: Mapping[int, Hashable] | None = None,
) -> Merged:
    """The building map in ``root``'s frame (default: the lowest place id) at
    ``resolution_m`` (default: the root's first map's), from each place's maps (several
    authors' maps of one place are fused). Places not joined to the root by linked gateways
    are left out silently; a place whose maps would stretch the building map past
    ``max_cells`` cells is left out with the reason (the root is always kept).

    With ``memo`` and ``keys`` (place id -> a key that changes whenever that place's maps
    change, e.g. their version ids), what the last call with this memo computed for places
    whose key and surroundings did not change is reused (see ``MergeMemo``)."""
    if not maps:
        raise ValueError("no place maps to merge")
    root = min(maps) if root is None else root
    res = resolution_m or _as_list(maps[root])[0].resolution_m
    if memo is not None and memo.resolution_m != res:
        memo.prepared.clear()
        memo.refined.clear()
        memo.resolution_m = res
    keys = keys or {}
    offsets = place_offsets(list(maps), gateways, root)
    order = sorted(offsets, key=lambda p: (p != root, p))
    laid: list[tuple[OccupancyGrid, tuple[float, float]]] = []
    laid_keys: list[Hashable] = []
    laid_boxes: list[Box] = []
    raw: list[tuple[OccupancyGrid, tuple[float, float]]] = []
    placed: dict[int, tuple[float, float]] = {}
    left_out: dict[int, str] = {}
    #: the box of every map laid so far
    extent: list[Box] = []
    for pid in order:
        est = offsets[pid]
        key = keys.get(pid)
        grids, part = _prepare(pid, maps[pid], res, memo, key)
        mine = [_box(g, est) for g in grids]
        if max_cells is not None and pid != root:
            needed = cells_of(_union([*extent, *mine]), res)
            if needed > max_cells:
                left_out[pid] = (f"place {pid} would stretch the building map to {needed} cells "
                                 f"(at most {max_cells}): its maps or links lie too far away")
                continue
        if refine is not None and laid:
            x0, y0, x1, y1 = _union(mine)
            reach = REFINE_REACH_M
            window = (x0 - reach, y0 - reach, x1 + reach, y1 + reach)
            read: Hashable = None
            if memo is not None and key is not None and None not in laid_keys:
                read = ((pid, key), est, _window_key(laid, laid_boxes, laid_keys, window, res))
            hit = memo.refined.get(pid) if memo is not None and read is not None else None
            if memo is not None and hit is not None and hit[0] == read:
                memo.reused += 1
                est = hit[1]
            else:
                est = refine(part, fuse(laid, within=window), est)
                if memo is not None and read is not None:
                    memo.refines += 1
                    memo.refined[pid] = (read, est)
        placed[pid] = est
        extent[:] = [_union([*extent, *(_box(g, est) for g in grids)])]
        laid.append((part, est))
        laid_boxes.append(_box(part, est))
        laid_keys.append((pid, key) if key is not None else None)
        raw.extend((g, est) for g in grids)
    if memo is not None:
        for pid in list(memo.prepared):
            if pid not in maps:
                del memo.prepared[pid]
        for pid in list(memo.refined):
            if pid not in placed:
                del memo.refined[pid]
    # each place speaks for its own part; what one glimpsed of another place through a
    # doorway fills in only where no place's own map says anything (own parts keep their
    # maps' lattices, so both fusions share one)
    return Merged(fill_unknown(fuse(laid), fuse(raw)), placed, left_out)


def building_map(
    maps: Mapping[int, PlaceMaps],
    gateways: Sequence[Mapping[str, Any]],
    root: int | None = None,
    refine: Refine | None = None,
) -> tuple[OccupancyGrid, dict[int, tuple[float, float]]]:
    """``merge_building`` without a cell budget: the map and where each place lies in it."""
    merged = merge_building(maps, gateways, root, refine)
    return merged.grid, merged.offsets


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
