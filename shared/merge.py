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

import hashlib
import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import fft as sp_fft
from scipy import ndimage, signal

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.matching import PRIOR_PER_M, planes, rotated_origin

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
    x0, y0, x1, y1 = zip(*boxes, strict=True)
    return (min(x0), min(y0), max(x1), max(y1))


def cells_of(box: Box, res: float) -> int:
    """How many cells ``fuse`` lays out to cover ``box`` at ``res``."""
    bx0, by0 = np.floor(box[0] / res) * res, np.floor(box[1] / res) * res
    cols = int(np.ceil((box[2] - bx0) / res)) + 1
    rows = int(np.ceil((box[3] - by0) / res)) + 1
    return rows * cols


def _lattice(boxes: Sequence[Box], res: float,
             within: Box | None = None) -> tuple[float, float, int, int]:
    """The lattice ``fuse`` lays out for maps with these boxes (with ``within``, the part of
    it inside that box): its lower-left corner, rows and columns."""
    ux0, uy0, ux1, uy1 = lo_x, lo_y, _, _ = _union(boxes)
    if within is not None:
        ux0, uy0 = max(ux0, within[0]), max(uy0, within[1])
        ux1, uy1 = max(min(ux1, within[2]), ux0), max(min(uy1, within[3]), uy0)
    # the lattice is anchored where it would be without ``within``
    ax = np.floor(lo_x / res) * res
    ay = np.floor(lo_y / res) * res
    bx0 = ax + np.floor(round((ux0 - ax) / res, 6)) * res
    by0 = ay + np.floor(round((uy0 - ay) / res, 6)) * res
    cols = int(np.ceil((ux1 - bx0) / res)) + 1
    rows = int(np.ceil((uy1 - by0) / res)) + 1
    return float(bx0), float(by0), rows, cols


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
    return _fuse([g for g, _ in grids], boxes, res, _lattice(boxes, res, within))


def _fuse(grids: Sequence[OccupancyGrid], boxes: Sequence[Box], res: float,
          lattice: tuple[float, float, int, int]) -> OccupancyGrid:
    """``fuse`` of the maps (each with its box where it lies) on ``lattice``."""
    bx0, by0, rows, cols = lattice
    occ = np.zeros((rows, cols), dtype=bool)
    free = np.zeros((rows, cols), dtype=bool)
    for g, (x0, y0, _, _) in zip(grids, boxes, strict=True):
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


#: Where a map lies in a grid: rows r0:r1 and columns c0:c1 of the grid take the map's cells
#: from its row gr and column gc on (r0, r1, c0, c1, gr, gc).
Rect = tuple[int, int, int, int, int, int]
#: A window of a grid's cells: rows r0:r1, columns c0:c1.
Window = tuple[int, int, int, int]


@dataclass
class Merged:
    """A building map, where each place's frame lies in it, and the places left out (why).

    ``changed``: where the grid may differ from ``since`` (the grid data of the last merge
    with the same memo, which it was patched from); None when it was painted whole."""

    grid: OccupancyGrid
    offsets: dict[int, tuple[float, float]]
    left_out: dict[int, str] = field(default_factory=dict)
    changed: list[Window] | None = None
    since: np.ndarray | None = None


#: How far around a place's own maps the laid maps are looked at to refine its placement
#: (more than any refinement window used here).
REFINE_REACH_M = 1.0


def _as_list(maps: PlaceMaps) -> list[OccupancyGrid]:
    return [maps] if isinstance(maps, OccupancyGrid) else list(maps)


#: One map as painted into the building map: its place, the map, where it lies.
Painted = tuple[int, OccupancyGrid, Rect]


@dataclass
class Painting:
    """The last building map a memo's merge painted: its lattice (corner, rows, columns), the
    maps in it (the places' own parts, the places' maps), and its cells."""

    lattice: tuple[float, float, int, int, float]
    own: list[Painted]
    other: list[Painted]
    data: np.ndarray


@dataclass
class MergeMemo:
    """What ``merge_building`` may reuse from its last call, so that a new map of one place
    redoes only what that place touches: each place's prepared maps (resampled, its own part),
    under the caller's key for that place's maps; each placement's refinement, under
    everything the refinement reads (the place's maps and estimate, and which laid maps, where,
    fall in its window) and, when that changed, under the cells it reads (a new map of a
    neighbour that leaves the window's cells as they were changes nothing); the links'
    layout; the walk through the places (those before the first that changed are taken as
    they were); and the building map's cells, of which only the windows of places whose maps
    or placement changed are painted again. The answer is the one ``merge_building`` gives
    without a memo. One entry a place: it holds no more than the places' maps once, and the
    last building map. A memo serves one ``refine`` and one resolution (another resolution
    starts it afresh)."""

    resolution_m: float | None = None
    #: place id -> (its key, its maps at the resolution, its own part)
    prepared: dict[int, tuple[Hashable, list[OccupancyGrid], OccupancyGrid]] = field(
        default_factory=dict)
    #: place id -> (what its refinement read, a digest of the cells it read, the placement)
    refined: dict[int, tuple[Hashable, bytes | None, tuple[float, float]]] = field(
        default_factory=dict)
    #: (places, links, root) -> the places' offsets through the links
    offsets: tuple[Hashable, dict[int, tuple[float, float]]] | None = None
    painted: Painting | None = None
    walk: _Walk | None = None
    #: refinements computed (memo misses), reused as read, reused as the same cells read,
    #: and building maps patched (not painted whole), over the memo's life
    refines: int = 0
    reused: int = 0
    same_cells: int = 0
    patched: int = 0

    def clear(self) -> None:
        """Forget everything (the next merge computes all again)."""
        self.prepared.clear()
        self.refined.clear()
        self.offsets = self.painted = self.walk = None

    def nbytes(self) -> int:
        """The bytes of cell data the memo holds."""
        total = 0
        for _key, grids, part in self.prepared.values():
            held = {id(g): g for g in (*grids, part)}
            total += sum(int(g.data.nbytes) for g in held.values())
        if self.painted is not None:
            total += int(self.painted.data.nbytes)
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


def _offsets(places: Sequence[int], gateways: Sequence[Mapping[str, Any]], root: int,
             memo: MergeMemo | None) -> dict[int, tuple[float, float]]:
    """``place_offsets``, from the memo when the places and links are those of its last
    call (only the fields ``place_offsets`` reads are compared)."""
    if memo is None:
        return place_offsets(places, gateways, root)
    key = (root, tuple(sorted(places)), tuple(
        (g.get("place_a"), g.get("place_b"), g.get("x"), g.get("y"), g.get("x_b"), g.get("y_b"))
        for g in gateways))
    if memo.offsets is None or memo.offsets[0] != key:
        memo.offsets = (key, place_offsets(places, gateways, root))
    return dict(memo.offsets[1])


def _clip(lo: tuple[float, float], hi: tuple[float, float], window: Box) -> Box:
    """The box ``fuse(laid, within=window)`` covers, for laid maps whose union has the
    corners ``lo`` and ``hi``."""
    ux0, uy0 = max(lo[0], window[0]), max(lo[1], window[1])
    return (ux0, uy0, max(min(hi[0], window[2]), ux0), max(min(hi[1], window[3]), uy0))


def _touches(boxes: Sequence[Box], clipped: Box, res: float) -> bool:
    """Whether any of ``boxes`` reaches into ``clipped`` (with ``_near``'s margin)."""
    ux0, uy0, ux1, uy1 = clipped
    m = 2 * res
    return any(b[0] < ux1 + m and b[2] > ux0 - m and b[1] < uy1 + m and b[3] > uy0 - m
               for b in boxes)


def _near(boxes: np.ndarray, lo: tuple[float, float], hi: tuple[float, float],
          window: Box, res: float) -> tuple[Box, list[int]]:
    """The box ``fuse(laid, within=window)`` covers, and which laid maps reach into it (two
    cells of margin for the rounding of the box to cells: every map that has a cell in that
    fusion is one of them). ``boxes``: the laid maps' boxes (an array of rows x0, y0, x1,
    y1); ``lo``, ``hi``: their union's corners."""
    ux0, uy0, ux1, uy1 = _clip(lo, hi, window)
    m = 2 * res
    near = ((boxes[:, 0] < ux1 + m) & (boxes[:, 2] > ux0 - m)
            & (boxes[:, 1] < uy1 + m) & (boxes[:, 3] > uy0 - m))
    return (ux0, uy0, ux1, uy1), np.flatnonzero(near).tolist()


def _window_key(lo: tuple[float, float], clipped: Box, near: Sequence[int],
                laid: Sequence[tuple[OccupancyGrid, tuple[float, float]]],
                laid_keys: Sequence[Hashable], res: float) -> Hashable:
    """Everything ``fuse(laid, within=window)`` depends on: the lattice's anchor, the box it
    covers, and the laid maps (by key and placement) that reach into that box (``_near``)."""
    anchor = (math.floor(lo[0] / res), math.floor(lo[1] / res))
    return (anchor, clipped, tuple((laid_keys[i], laid[i][1]) for i in near))


def _cells_read(part: OccupancyGrid, base: OccupancyGrid, est: tuple[float, float]) -> bytes:
    """A digest of everything a refinement reads: both grids (cells, corner, resolution) and
    the estimate."""
    h = hashlib.blake2b(digest_size=20)
    for g in (part, base):
        h.update(repr((g.data.shape, str(g.data.dtype), g.origin, g.resolution_m,
                       g.yaw)).encode())
        h.update(np.ascontiguousarray(g.data).tobytes())
    h.update(repr(est).encode())
    return h.digest()


def _rects(maps: Sequence[OccupancyGrid], boxes: Sequence[Box],
           inner: tuple[float, float, int, int], shift: tuple[int, int],
           outer: tuple[int, int], res: float) -> list[Rect | None]:
    """Where each map (its box where it is laid) lies in the building map, as ``fuse`` lays
    it on the lattice ``inner`` and that lattice (at ``shift`` cells) on the building map's
    (``outer``: rows, columns): clipped to both, as the two fusions clip (None: nothing of it
    inside). All maps at once (``np.rint`` rounds half to even, as ``round`` does)."""
    if not maps:
        return []
    bx0, by0, rows, cols = inner
    corner = np.array([b[:2] for b in boxes], dtype=np.float64)
    size = np.array([g.data.shape for g in maps], dtype=np.int64)
    r0 = np.rint((corner[:, 1] - by0) / res).astype(np.int64)
    c0 = np.rint((corner[:, 0] - bx0) / res).astype(np.int64)
    r, c = r0 + shift[0], c0 + shift[1]
    zero = np.zeros_like(r0)
    # rows of g inside the inner lattice, then inside the outer one
    gr0 = np.maximum(np.maximum(zero, -r0), -r)
    gr1 = np.minimum(np.minimum(size[:, 0], rows - r0), outer[0] - r)
    gc0 = np.maximum(np.maximum(zero, -c0), -c)
    gc1 = np.minimum(np.minimum(size[:, 1], cols - c0), outer[1] - c)
    rects = zip((r + gr0).tolist(), (r + gr1).tolist(), (c + gc0).tolist(),
                (c + gc1).tolist(), gr0.tolist(), gc0.tolist(), strict=True)
    inside = ((gr1 > gr0) & (gc1 > gc0)).tolist()
    return [rect if ok else None for ok, rect in zip(inside, rects, strict=True)]


def _paint(data: np.ndarray, window: Window, own: Sequence[Painted],
           other: Sequence[Painted]) -> None:
    """``data[window]`` from the maps: what the places' own parts say (walls win, then free),
    and where they say nothing, what the rest says (walls win, then free), else unknown."""
    wr0, wr1, wc0, wc1 = window
    shape = (wr1 - wr0, wc1 - wc0)
    layers = []
    for maps in (other, own):
        occ = np.zeros(shape, dtype=bool)
        free = np.zeros(shape, dtype=bool)
        for _pid, g, (r0, r1, c0, c1, gr, gc) in maps:
            a0, a1, b0, b1 = max(r0, wr0), min(r1, wr1), max(c0, wc0), min(c1, wc1)
            if a1 <= a0 or b1 <= b0:
                continue
            part = g.data[gr + a0 - r0:gr + a1 - r0, gc + b0 - c0:gc + b1 - c0]
            at = (slice(a0 - wr0, a1 - wr0), slice(b0 - wc0, b1 - wc0))
            occ[at] |= part == OCCUPIED
            free[at] |= part == FREE
        layers.append((occ, free))
    out = np.full(shape, UNKNOWN, dtype=np.float32)
    for occ, free in layers:  # the own parts last: they override where they know
        out[free] = FREE
        out[occ] = OCCUPIED
    data[wr0:wr1, wc0:wc1] = out


def _changed_windows(last: Painting, own: Sequence[Painted], other: Sequence[Painted]
                     ) -> list[Window]:
    """The windows of the building map that may differ from ``last`` (same lattice): for each
    place whose maps or their cells' places changed, the box of its cells before and after
    (its own part's and its maps', one window a place)."""
    def by_place(maps: Sequence[Painted]) -> dict[int, list[tuple[OccupancyGrid, Rect]]]:
        out: dict[int, list[tuple[OccupancyGrid, Rect]]] = {}
        for pid, g, rect in maps:
            out.setdefault(pid, []).append((g, rect))
        return out

    windows: dict[int, Window] = {}

    def grow(pid: int, rects: Sequence[Rect]) -> None:
        w = windows.get(pid)
        boxes = [r[:4] for r in rects] + ([w] if w is not None else [])
        windows[pid] = (min(b[0] for b in boxes), max(b[1] for b in boxes),
                        min(b[2] for b in boxes), max(b[3] for b in boxes))

    for a_maps, b_maps in ((last.own, own), (last.other, other)):
        if len(a_maps) == len(b_maps) and all(
                a[0] == b[0] for a, b in zip(a_maps, b_maps, strict=True)):
            # the same places' maps in the same order (the common case): compared one by one
            for (pid, ga, ra), (_b, gb, rb) in zip(a_maps, b_maps, strict=True):
                if ga is not gb or ra != rb:
                    grow(pid, (ra, rb))
            continue
        was, now = by_place(a_maps), by_place(b_maps)
        for pid in was.keys() | now.keys():
            a, b = was.get(pid, []), now.get(pid, [])
            if len(a) == len(b) and all(ga is gb and ra == rb
                                        for (ga, ra), (gb, rb) in zip(a, b, strict=True)):
                continue
            grow(pid, [r for _g, r in (*a, *b)])
    return list(windows.values())


@dataclass
class _Laid:
    """Maps as laid: each with its place and its box where it lies."""

    grids: list[OccupancyGrid] = field(default_factory=list)
    pids: list[int] = field(default_factory=list)
    boxes: list[Box] = field(default_factory=list)

    def add(self, pid: int, grid: OccupancyGrid, box: Box) -> None:
        self.grids.append(grid)
        self.pids.append(pid)
        self.boxes.append(box)


@dataclass
class _Walk:
    """A merge's walk through the places in lay-out order: what each place was laid from (its
    id, estimate and key), the walk's state before each place and at the end (maps laid,
    maps, union of the laid boxes' corners, extent), and what it laid."""

    setting: tuple[float, int | None, int]
    refine: Refine | None
    seen: list[tuple[int, tuple[float, float], Hashable]]
    before: list[tuple[int, int, tuple[float, float], tuple[float, float], list[Box]]]
    laid: list[tuple[OccupancyGrid, tuple[float, float]]]
    laid_keys: list[Hashable]
    laid_boxes: np.ndarray
    own: _Laid
    raw: _Laid
    placed: dict[int, tuple[float, float]]
    left_out: dict[int, str]


def _building_grid(laid: _Laid, raw: _Laid, memo: MergeMemo | None
                   ) -> tuple[OccupancyGrid, list[Window] | None, np.ndarray | None]:
    """``fill_unknown(fuse(laid), fuse(raw))``, cell for cell, painted in one pass on the
    lattice that gives; with ``memo``, the last building map patched where it changed (when
    the lattice is the same): the grid, the windows patched and the data patched from."""
    # the lattices of fuse(laid), fuse(raw) and of fill_unknown over them (at the resolution
    # fuse takes: the first map's)
    res = laid.grids[0].resolution_m
    lb = _lattice(laid.boxes, res)
    rb = _lattice(raw.boxes, res)
    boxes = [(x0 + 0.0, y0 + 0.0, x0 + cols * res, y0 + rows * res)
             for x0, y0, rows, cols in (lb, rb)]
    fx0, fy0, frows, fcols = _lattice(boxes, res)
    shifts = [(int(round((b[1] - fy0) / res)), int(round((b[0] - fx0) / res))) for b in boxes]
    own, other = ([(pid, g, rect) for pid, g, rect in zip(
        maps.pids, maps.grids, _rects(maps.grids, maps.boxes, lat, shift, (frows, fcols), res),
        strict=True) if rect is not None] for maps, lat, shift in ((laid, lb, shifts[0]),
                                                                   (raw, rb, shifts[1])))
    lattice = (fx0, fy0, frows, fcols, res)
    last = memo.painted if memo is not None else None
    windows: list[Window] | None = None
    since: np.ndarray | None = None
    if last is not None and last.lattice == lattice:
        windows = _changed_windows(last, own, other)
        if sum((w[1] - w[0]) * (w[3] - w[2]) for w in windows) > frows * fcols // 4:
            windows = None  # most of it: painted whole
    if last is not None and windows is not None:
        data = last.data.copy()
        for w in windows:
            _paint(data, w, own, other)
        since = last.data
    else:
        data = np.empty((frows, fcols), dtype=np.float32)
        _paint(data, (0, frows, 0, fcols), own, other)
    if memo is not None:
        memo.painted = Painting(lattice, own, other, data)
        memo.patched += windows is not None
    return OccupancyGrid(data, res, (fx0, fy0)), windows, since


#: Past this many own parts laid differently from the last walk, every later place is
#: refined (or found in the memo) as usual, not checked against each of them.
_MOVED_MAX = 64


def _placement(refine: Refine, memo: MergeMemo | None, place: tuple[int, Hashable | None],
               part: OccupancyGrid, est: tuple[float, float], window: Box,
               laid: Sequence[tuple[OccupancyGrid, tuple[float, float]]],
               laid_keys: Sequence[Hashable], laid_boxes: np.ndarray, boxes: Sequence[Box],
               lo: tuple[float, float], hi: tuple[float, float], res: float
               ) -> tuple[float, float]:
    """A place's placement refined against the laid maps in ``window``: from the memo when
    the refinement reads what it read (by key, else by the cells), else computed."""
    pid, key = place
    clipped, near = _near(laid_boxes, lo, hi, window, res)
    read: Hashable = None
    if memo is not None and key is not None and None not in laid_keys:
        read = (place, est, _window_key(lo, clipped, near, laid, laid_keys, res))
    hit = memo.refined.get(pid) if memo is not None else None
    if memo is not None and hit is not None and read is not None and hit[0] == read:
        memo.reused += 1
        return hit[2]
    # fuse(laid, within=window), from the maps that reach into it
    lres = laid[0][0].resolution_m
    base = _fuse([laid[n][0] for n in near], [boxes[n] for n in near], lres,
                 _lattice([(lo[0], lo[1], hi[0], hi[1])], lres, window))
    cells = _cells_read(part, base, est) if memo is not None else None
    if memo is not None and hit is not None and hit[1] == cells:
        memo.same_cells += 1
        fixed = hit[2]
    else:
        fixed = refine(part, base, est)
        if memo is not None:
            memo.refines += 1
    if memo is not None:
        memo.refined[pid] = (read, cells, fixed)
    return fixed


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
        memo.clear()
        memo.resolution_m = res
    keys = keys or {}
    offsets = _offsets(list(maps), gateways, root, memo)
    order = sorted(offsets, key=lambda p: (p != root, p))
    laid: list[tuple[OccupancyGrid, tuple[float, float]]] = []
    laid_keys: list[Hashable] = []
    #: the laid maps' boxes (the first len(laid) rows), and their union's corners
    laid_boxes = np.empty((len(order), 4), dtype=np.float64)
    lo, hi = (np.inf, np.inf), (-np.inf, -np.inf)
    own_maps, raw = _Laid(), _Laid()
    placed: dict[int, tuple[float, float]] = {}
    left_out: dict[int, str] = {}
    #: the box of every map laid so far
    extent: list[Box] = []
    seen = [(pid, offsets[pid], keys.get(pid)) for pid in order]
    setting = (res, max_cells, root)
    start = 0
    walk = memo.walk if memo is not None else None
    #: the last walk by place: where each was in it, and its own part (and box) as laid
    last_at: dict[int, int] = {}
    last_laid: dict[int, tuple[OccupancyGrid, Box]] = {}
    #: the boxes, then and now, of the own parts not laid as the last walk laid them: a
    #: place as it was, in a walk as it was, whose window none of them reaches, reads the
    #: cells its refinement read then, and is placed where it was
    moved: list[Box] = []
    if walk is not None and walk.setting == setting and walk.refine is refine:
        # the places before the first that changed (same place, estimate and key, in the
        # same order) are laid as the last walk laid them: it is what walking them gives
        while (start < min(len(seen), len(walk.seen)) and seen[start][2] is not None
               and seen[start] == walk.seen[start]):
            start += 1
        nl, nr, lo, hi, ext = walk.before[start]
        laid, laid_keys = walk.laid[:nl], walk.laid_keys[:nl]
        laid_boxes[:nl] = walk.laid_boxes[:nl]
        own_maps = _Laid(walk.own.grids[:nl], walk.own.pids[:nl], walk.own.boxes[:nl])
        raw = _Laid(walk.raw.grids[:nr], walk.raw.pids[:nr], walk.raw.boxes[:nr])
        placed = {p: walk.placed[p] for p in order[:start] if p in walk.placed}
        left_out = {p: walk.left_out[p] for p in order[:start] if p in walk.left_out}
        extent = list(ext)
        last_at = {p[0]: j for j, p in enumerate(walk.seen)}
        last_laid = {p: (g, b) for p, g, b in zip(walk.own.pids, walk.own.grids,
                                                  walk.own.boxes, strict=True)}
        now = set(order)
        moved = [b for p, (_g, b) in last_laid.items() if p not in now]
    before = walk.before[:start] if walk is not None else []
    for i in range(start, len(order)):
        pid = order[i]
        state = (lo, hi, list(extent))
        before.append((len(laid), len(raw.grids), *state))
        est = offsets[pid]
        key = keys.get(pid)
        grids, part = _prepare(pid, maps[pid], res, memo, key)
        mine = [_box(g, est) for g in grids]
        if max_cells is not None and pid != root:
            needed = cells_of(_union([*extent, *mine]), res)
            if needed > max_cells:
                left_out[pid] = (f"place {pid} would stretch the building map to {needed} cells "
                                 f"(at most {max_cells}): its maps or links lie too far away")
                if pid in last_laid:
                    moved.append(last_laid[pid][1])
                continue
        if refine is not None and laid:
            x0, y0, x1, y1 = _union(mine)
            reach = REFINE_REACH_M
            window = (x0 - reach, y0 - reach, x1 + reach, y1 + reach)
            j = last_at.get(pid)
            if (walk is not None and j is not None and key is not None
                    and seen[i] == walk.seen[j] and walk.before[j][2:] == state
                    and pid in walk.placed and len(moved) <= _MOVED_MAX
                    and not _touches(moved, _clip(lo, hi, window), res)):
                # as it was, in a walk as it was, nothing laid differently near it: placed
                # where refining it placed it then
                assert memo is not None
                memo.reused += 1
                est = walk.placed[pid]
            else:
                est = _placement(refine, memo, (pid, key), part, est, window, laid, laid_keys,
                                 laid_boxes[:len(laid)], own_maps.boxes, lo, hi, res)
        placed[pid] = est
        if est != offsets[pid]:
            mine = [_box(g, est) for g in grids]
        extent[:] = [_union([*extent, *mine])]
        box = _box(part, est)
        laid_boxes[len(laid)] = box
        lo, hi = (min(lo[0], box[0]), min(lo[1], box[1])), (max(hi[0], box[2]),
                                                            max(hi[1], box[3]))
        laid.append((part, est))
        laid_keys.append((pid, key) if key is not None else None)
        own_maps.add(pid, part, box)
        for g, b in zip(grids, mine, strict=True):
            raw.add(pid, g, b)
        was = last_laid.get(pid)
        if was is None or was[0] is not part or was[1] != box:
            moved.extend([box] if was is None else [was[1], box])
    before.append((len(laid), len(raw.grids), lo, hi, list(extent)))
    if memo is not None:
        memo.walk = _Walk(setting, refine, seen, before, laid, laid_keys, laid_boxes, own_maps,
                          raw, dict(placed), dict(left_out))
        for pid in list(memo.prepared):
            if pid not in maps:
                del memo.prepared[pid]
        for pid in list(memo.refined):
            if pid not in placed:
                del memo.refined[pid]
    # each place speaks for its own part; what one glimpsed of another place through a
    # doorway fills in only where no place's own map says anything (own parts keep their
    # maps' lattices, so both fusions share one)
    grid, changed, since = _building_grid(own_maps, raw, memo)
    return Merged(grid, placed, left_out, changed, since)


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
#: is off by much more (a robot that crossed lost). Judged apart from those runs by
#: ``benchmarks/bench_merge_margin.py`` (``docs/MERGE_MARGIN.md``): on office runs of the
#: held-out seeds 0.2 scored at least as well as no refinement and as 0, 0.05, 0.1 and 0.4 in
#: every run (mean 0.892; 0.05: 0.871).
REFINE_MARGIN = 0.2


def refine_by_matching(window_m: float = 0.4, margin: float = REFINE_MARGIN) -> Refine:
    """A ``Refine`` that corrects a placement by grid matching within ``window_m``, when the
    grids agree better elsewhere by more than ``margin``: ``shared.matching.match`` (no
    rotations, near the estimate) within ``window_m``, against its score at the estimate
    (within half a cell of it). Both come from one set of correlations (``_near_scores``),
    with the same values the two ``match`` calls give."""

    def refine(
        part: OccupancyGrid, base: OccupancyGrid, est: tuple[float, float]
    ) -> tuple[float, float]:
        scores = _near_scores(part, base, est)
        if scores is None:
            return est
        (wide, _), (_, here) = (_best_near(*scores, est, w) for w in (window_m,
                                                                       part.resolution_m / 2))
        if wide is not None and wide[2] - here > margin:
            return wide[0], wide[1]
        return est

    return refine


def _near_scores(part: OccupancyGrid, base: OccupancyGrid, est: tuple[float, float]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """What ``shared.matching.match(part, base, rotations=False, near=est)`` scores, for every
    offset (full-mode correlation, the same operations, so the same values): the scores with
    the prior's cost taken, and the offsets' dy (rows) and dx (columns); None when ``part``
    knows no cell."""
    if abs(part.resolution_m - base.resolution_m) > 1e-9:
        raise ValueError("maps must share a resolution")
    res = base.resolution_m
    p_occ, p_free = planes(base.data)
    q_occ, q_free = planes(part.data)
    n_known = q_occ.sum() + q_free.sum()
    if n_known == 0:
        return None
    if min(*p_occ.shape, *q_occ.shape) > 1:
        # signal.correlate(p, q, mode="full", method="fft") is, step for step, the inverse
        # transform of the product of p's and reversed q's transforms at the next fast
        # lengths, cut to the full size: each plane's transform is taken once, not twice
        full = [a + b - 1 for a, b in zip(p_occ.shape, q_occ.shape, strict=True)]
        fshape = [sp_fft.next_fast_len(n, True) for n in full]
        cut = (slice(full[0]), slice(full[1]))
        po, pf, qo, qf = (sp_fft.rfftn(x, fshape, axes=[0, 1]) for x in (
            p_occ, p_free, q_occ[::-1, ::-1].conj(), q_free[::-1, ::-1].conj()))

        def corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return np.asarray(sp_fft.irfftn(a * b, fshape, axes=[0, 1]))[cut]

        agree = corr(po, qo) + corr(pf, qf)
        clash = corr(po, qf) + corr(pf, qo)
    else:  # an axis of length 1 is broadcast, not transformed: as correlate does it
        agree = signal.correlate(p_occ, q_occ, mode="full", method="fft")
        agree += signal.correlate(p_free, q_free, mode="full", method="fft")
        clash = signal.correlate(p_occ, q_free, mode="full", method="fft")
        clash += signal.correlate(p_free, q_occ, mode="full", method="fft")
    score = (agree - 2.0 * clash) / n_known
    h, w = part.data.shape
    ox, oy = rotated_origin(part, 0)  # the corner of part's frame as match takes it
    dys = base.origin[1] + (np.arange(score.shape[0]) - h + 1) * res - oy
    dxs = base.origin[0] + (np.arange(score.shape[1]) - w + 1) * res - ox
    dist = np.hypot(dys - est[1], 0)[:, None] + np.abs(dxs - est[0])[None, :]
    return score - PRIOR_PER_M * dist, dys, dxs


def _best_near(score: np.ndarray, dys: np.ndarray, dxs: np.ndarray, est: tuple[float, float],
               window_m: float) -> tuple[tuple[float, float, float] | None, float]:
    """``match``'s answer within ``window_m`` of ``est``: (dx, dy, score) of the first best
    offset in row-major order (None when the window holds no offset), and its score (-inf
    when none). The window is a rectangle of rows and columns: the first best in it is the
    first best of the whole array with everything outside it at -inf."""
    rows = np.flatnonzero(~(np.abs(dys - est[1]) > window_m))
    cols = np.flatnonzero(~(np.abs(dxs - est[0]) > window_m))
    sub = score[np.ix_(rows, cols)]
    if not np.isfinite(sub).any():
        return None, -np.inf
    i, j = np.unravel_index(int(np.argmax(sub)), sub.shape)
    best = float(sub[i, j])
    if not best > -np.inf:
        return None, -np.inf
    return (float(dxs[cols[j]]), float(dys[rows[i]]), best), best
