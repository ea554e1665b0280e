"""Exploration of real floor plans (issue 9): every place explored to its end, every opening found.

The plans are the room-segmentation benchmark maps of Fraunhofer IPA (``../shared/maps/ipa``
beside the checkout, or ``$AIKE_IPA_DIR``; 0.05 m per pixel), read as their own evaluation reads
them (the reader lives here, not in the product):

- a **room** (a place) is an 8-connected region white (grey > 250) in both the map and the
  ground-truth image, of at least 1 m²;
- a **doorway** (a gateway) is an 8-connected group of pixels free in the map but not white in
  the ground truth: a line across an opening; its width is the line's length.

Each sampled place is explored from its most open point (facing north) by each strategy and
seed, with realistic noise and the product's defaults. Accuracy is the paper's metric
(shared/accuracy.py: matching cells at the best translation) over the true place: the room's
pixels and the ring of wall cells around it (doorway cells count for neither). Gateways are right
when their centre lies within 0.5 m of a true doorway's line of that room, matched one to one.

Places are split by building into a development half (constants are tuned there) and a held-out
half (only reported), so tuning is judged on unseen places.

Usage: python benchmarks/bench_realmaps.py [--quick] [--seeds 2] [--strategies aike,frontier]
       [--out docs/REALMAPS.md]
"""

from __future__ import annotations

import argparse
import itertools
import math
import multiprocessing
import os
import pickle
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aike_agent.explorer import (  # noqa: E402
    VIEW_MARGIN_CELLS,
    ExplorationResult,
    Explorer,
    StepRecord,
)
from aike_agent.mapping.cleanup import clean_map, crop_known  # noqa: E402
from aike_agent.mapping.gateways import find_gateways, narrow_mask  # noqa: E402
from aike_agent.robot.sim import SimRobot  # noqa: E402
from aike_agent.strategies import make_strategy  # noqa: E402
from shared.accuracy import EIGHT, Scorer  # noqa: E402
from shared.grid import FREE, OCCUPIED, OccupancyGrid  # noqa: E402
from shared.machine import describe as machine  # noqa: E402
from shared.rosmap import decode_image, load_world  # noqa: E402
from shared.world import World  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
WHITE = 250  # grey above this is free (the maps' own convention)
MIN_ROOM_M2 = 1.0
#: A non-white group shorter than this is a speck of the drawing, not a doorway line.
MIN_DOOR_M = 0.3
MATCH_M = 0.5
#: A scan is taken outside its place when the robot truly stands farther than this from the
#: true room: more than half its body past a doorway's line (issue 9: the explorer stays on
#: its side of a gateway).
OUTSIDE_M = 0.3
#: A drift of the belief past this (m) is more than the explorer's half step: a place map
#: drawn with it has walls where they are not.
DRIFT_BAD_M = 0.5
#: Gateways at least this confident have free space seen behind them (the rest: nothing seen
#: behind yet, a doorway or a gap between wall fragments).
SURE = 0.75
#: The explorer's place map is 40 m square around the start: longer places are left out.
MAX_EXTENT_M = 34.0
MAX_CORRIDOR_M = 30.0

DEV_BUILDINGS = ("Freiburg101_scan", "lab_f_scan", "office_c", "office_c_furnitures", "office_e")
HELD_OUT_BUILDINGS = (
    "NLB",
    "lab_a_scan",
    "lab_a_scan_furnitures",
    "lab_b_scan",
    "lab_intel",
    "office_d",
    "office_f",
)
KINDS = ("room", "large room", "hall", "corridor", "L/U", "round", "furnished")
#: Places drawn per kind and half (fewer when a half has fewer).
PER_KIND = {
    "room": 4,
    "large room": 3,
    "hall": 2,
    "corridor": 4,
    "L/U": 3,
    "round": 2,
    "furnished": 4,
}
QUICK_PER_KIND = {"room": 1, "corridor": 1, "round": 1, "furnished": 1}


def data_dir() -> Path:
    """Where the plans are: ``$AIKE_IPA_DIR`` or ``../shared/maps/ipa`` beside the checkout."""
    env = os.environ.get("AIKE_IPA_DIR")
    return Path(env) if env else REPO.parent / "shared" / "maps" / "ipa"


# --- the ground truth -----------------------------------------------------------------------
@dataclass(frozen=True)
class Doorway:
    """A true doorway: its line's ends (x, y metres, world frame), width, and the rooms it joins."""

    a: tuple[float, float]
    b: tuple[float, float]
    width_m: float
    rooms: tuple[int, ...]

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.a[0] + self.b[0]) / 2, (self.a[1] + self.b[1]) / 2)

    def distance_m(self, x: float, y: float) -> float:
        """Distance from (x, y) to the doorway's line segment."""
        ax, ay = self.a
        bx, by = self.b
        dx, dy = bx - ax, by - ay
        n = dx * dx + dy * dy
        t = 0.0 if n == 0 else min(1.0, max(0.0, ((x - ax) * dx + (y - ay) * dy) / n))
        return math.hypot(x - (ax + t * dx), y - (ay + t * dy))


@dataclass
class GroundTruth:
    """Rooms and doorways of one plan on its own pixels (row 0 the bottom row)."""

    free: np.ndarray  # bool: free in the map
    rooms: np.ndarray  # int: room label per pixel (0 none)
    room_ids: list[int]
    doorways: list[Doorway]
    resolution_m: float
    origin: tuple[float, float]


def read_ground_truth(
    map_grey: np.ndarray,
    gt_grey: np.ndarray,
    resolution_m: float,
    origin: tuple[float, float] = (0.0, 0.0),
) -> GroundTruth:
    """Rooms and doorways from a plan and its ground-truth image (grey, top row first)."""
    if map_grey.shape != gt_grey.shape:
        raise ValueError(f"plan {map_grey.shape} and ground truth {gt_grey.shape} differ in size")
    free = np.flipud(map_grey > WHITE)
    white = np.flipud(gt_grey > WHITE)
    labels, n = ndimage.label(free & white, structure=EIGHT)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    min_px = MIN_ROOM_M2 / resolution_m**2
    keep = np.zeros(n + 1, dtype=bool)
    keep[1:] = sizes[1:] >= min_px
    rooms = np.where(keep[labels], labels, 0)
    room_ids = [int(k) for k in np.nonzero(keep)[0]]
    doorways = []
    dl, nd = ndimage.label(free & ~white, structure=EIGHT)
    for sl_k, sl in enumerate(ndimage.find_objects(dl), start=1):
        if sl is None:
            continue
        pts = np.argwhere(dl[sl] == sl_k) + np.array([sl[0].start, sl[1].start])
        door = _doorway(pts, rooms, resolution_m, origin)
        if door is not None:
            doorways.append(door)
    del nd
    return GroundTruth(free, rooms, room_ids, doorways, resolution_m, origin)


def _doorway(
    pts: np.ndarray, rooms: np.ndarray, res: float, origin: tuple[float, float]
) -> Doorway | None:
    """The line through one group of doorway pixels (its principal axis), or None for a speck."""
    xy = np.column_stack([pts[:, 1] + 0.5, pts[:, 0] + 0.5]) * res + np.array(origin)
    mean = xy.mean(axis=0)
    if len(xy) > 1:
        _, _, vt = np.linalg.svd(xy - mean, full_matrices=False)
        axis = vt[0]
    else:
        axis = np.array([1.0, 0.0])
    t = (xy - mean) @ axis
    width = float(t.max() - t.min()) + res
    if width < MIN_DOOR_M:
        return None
    a = mean + axis * (t.min() - res / 2)
    b = mean + axis * (t.max() + res / 2)
    lo = np.maximum(pts.min(axis=0) - 2, 0)
    hi = pts.max(axis=0) + 3
    near = rooms[lo[0] : hi[0], lo[1] : hi[1]]
    joined = tuple(int(k) for k in np.unique(near) if k)
    if not joined:
        return None
    return Doorway((float(a[0]), float(a[1])), (float(b[0]), float(b[1])), width, joined)


# --- places -----------------------------------------------------------------------------------
@dataclass
class Place:
    """One true place of one plan, with its kind and the start the robot is put at."""

    building: str
    room: int
    kind: str
    area_m2: float
    length_m: float
    start: tuple[float, float]
    half: str

    @property
    def name(self) -> str:
        return f"{self.building}#{self.room}"


@dataclass
class Plan:
    """A plan as the simulator sees it (the world) and its ground truth."""

    name: str
    world: World
    truth: GroundTruth


def load_plan(name: str, root: Path | None = None) -> Plan:
    """The world of ``NAME.yaml`` and the ground truth of ``NAME_gt_segmentation.png``."""
    root = data_dir() if root is None else root
    world = load_world(root / f"{name}.yaml")
    base = name.replace("_furnitures", "")
    grey, _ = decode_image((root / f"{name}.png").read_bytes(), name)
    gt, _ = decode_image((root / f"{base}_gt_segmentation.png").read_bytes(), base)
    truth = read_ground_truth(grey, gt, world.resolution_m, world.origin)
    return Plan(name, world, truth)


def classify(mask: np.ndarray, res: float, furnished: bool) -> tuple[str, float, float]:
    """(kind, area m², length m) of one room mask: its principal-axis extents, how wide it is
    at its widest (twice the largest distance to its edge), how convex and how round."""
    pts = np.argwhere(mask).astype(float)
    area = len(pts) * res * res
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    t = (pts - mean) @ vt.T
    ext = (t.max(axis=0) - t.min(axis=0) + 1) * res
    length = float(ext.max())
    width = 2 * float(ndimage.distance_transform_edt(np.pad(mask, 1)).max()) * res
    try:
        hull = ConvexHull(pts).volume * res * res
    except QhullError:
        hull = area
    solidity = area / max(hull, 1e-9)
    box_fill = area / float(ext[0] * ext[1])
    if furnished:
        kind = "furnished"
    elif solidity < 0.75:
        kind = "L/U"
    elif length / max(width, 1e-9) >= 3.0 and width <= 3.5:
        kind = "corridor"
    elif box_fill < 0.83 and solidity > 0.92 and float(ext.min() / ext.max()) > 0.6:
        kind = "round"
    elif area >= 60.0:
        kind = "hall"
    elif area >= 30.0:
        kind = "large room"
    else:
        kind = "room"
    return kind, area, length


def places_of(plan: Plan, half: str) -> list[Place]:
    """Every room of ``plan`` that fits the explorer's place map, classified, with its start
    (the point farthest from its edge)."""
    gt = plan.truth
    res = gt.resolution_m
    out = []
    for sl_k, sl in enumerate(ndimage.find_objects(gt.rooms), start=1):
        if sl is None or sl_k not in gt.room_ids:
            continue
        mask = gt.rooms[sl] == sl_k
        kind, area, length = classify(mask, res, "_furnitures" in plan.name)
        if length > (MAX_CORRIDOR_M if kind == "corridor" else MAX_EXTENT_M):
            continue
        dist = ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]
        if dist.max() * res < 0.45:  # the robot does not fit anywhere in it
            continue
        r, c = np.unravel_index(int(np.argmax(dist)), dist.shape)
        x = gt.origin[0] + (sl[1].start + c + 0.5) * res
        y = gt.origin[1] + (sl[0].start + r + 0.5) * res
        out.append(Place(plan.name, sl_k, kind, area, length, (float(x), float(y)), half))
    return out


def sample(places: Sequence[Place], per_kind: dict[str, int]) -> list[Place]:
    """Up to ``per_kind[kind]`` places of each kind, spread evenly over the sorted list
    (sorted by building then size, so the sample spans buildings and sizes)."""
    out = []
    for kind, n in per_kind.items():
        pool = sorted((p for p in places if p.kind == kind), key=lambda p: (p.area_m2, p.name))
        if not pool or n <= 0:
            continue
        idx = np.unique(np.linspace(0, len(pool) - 1, min(n, len(pool))).round().astype(int))
        out += [pool[i] for i in idx]
    return out


# --- scoring over the true place -------------------------------------------------------------
def place_scorer(
    plan: Plan,
    room: int,
    resolution_m: float,
    origin: tuple[float, float],
    shape: tuple[int, int],
    start_world: tuple[float, float],
    search: int = 2,
) -> Scorer:
    """The paper's metric (``shared.accuracy.Scorer``) with the true room as the baseline: the
    room's cells and the ring of wall cells around it, on the explorer's lattice."""
    gt = plan.truth
    outside = World(~(gt.rooms == room), gt.resolution_m, gt.origin)

    def interior(
        occ: np.ndarray,
        world_origin: tuple[float, float],
        big: tuple[int, int],
        start_rc: tuple[int, int],
    ) -> np.ndarray:
        # a lattice cell belongs to the room when the room covers its centre
        del start_rc
        return ~rasterize_centres(outside, resolution_m, world_origin, big) & ~occ

    return Scorer(plan.world, resolution_m, origin, shape, start_world, search, interior=interior)


def rasterize_centres(
    world: World, res: float, origin: tuple[float, float], shape: tuple[int, int]
) -> np.ndarray:
    """``world.occupied`` sampled at the centres of a lattice's cells (outside: occupied)."""
    ys = origin[1] + (np.arange(shape[0]) + 0.5) * res
    xs = origin[0] + (np.arange(shape[1]) + 0.5) * res
    r = np.floor((ys - world.origin[1]) / world.resolution_m).astype(int)
    c = np.floor((xs - world.origin[0]) / world.resolution_m).astype(int)
    rows, cols = world.occupied.shape
    ok_r = (r >= 0) & (r < rows)
    ok_c = (c >= 0) & (c < cols)
    out = np.ones(shape, dtype=bool)
    sub = world.occupied[np.clip(r, 0, rows - 1)][:, np.clip(c, 0, cols - 1)]
    out[np.ix_(ok_r, ok_c)] = sub[np.ix_(ok_r, ok_c)]
    return out


# --- one run ------------------------------------------------------------------------------------
@dataclass
class GatewayScore:
    """One-to-one matching of detected gateways to the true doorways of a place."""

    detected: int
    true: int
    matched: int
    wide_true: int  # true doorways wider than 1.5 m
    wide_matched: int


@dataclass
class RunResult:
    """One exploration of one place, scored."""

    place: Place
    strategy: str
    seed: int
    accuracy: float
    coverage: float
    steps: int
    distance_m: float
    sim_time_s: float
    wall_time_s: float
    path_to_95_m: float
    stop_reason: str
    gateways: GatewayScore
    seen_through: GatewayScore  # only the gateways with space seen behind them
    result: ExplorationResult = field(repr=False)
    shift: tuple[int, int] = (0, 0)
    #: The true doorways as the final map shows them: open (free), unseen, closed (wall).
    doors_mapped: tuple[int, int, int] = (0, 0, 0)
    #: The gateways against the true doorways the map shows open only.
    gateways_open: GatewayScore | None = None
    #: The share of its scans the robot took outside the true place (``outside_share``).
    outside: float = 0.0
    #: Each time it left the place: why (``CAUSES``) and the doorway's width.
    crossings: list[tuple[str, float]] = field(default_factory=list)
    #: How far the belief drifted from the truth at worst (``drift_of``).
    drift_m: float = 0.0


def outside_of(truth: GroundTruth, room: int) -> Callable[[float, float], bool]:
    """Whether a world point lies farther than OUTSIDE_M from the true room ``room``."""
    res = truth.resolution_m
    sl = ndimage.find_objects((truth.rooms == room).astype(np.int32))[0]
    pad = int(math.ceil(OUTSIDE_M / res)) + 1
    r0, c0 = max(sl[0].start - pad, 0), max(sl[1].start - pad, 0)
    box = truth.rooms[r0 : sl[0].stop + pad, c0 : sl[1].stop + pad] != room
    far = ndimage.distance_transform_edt(box) * res > OUTSIDE_M

    def outside(x: float, y: float) -> bool:
        r = int(math.floor((y - truth.origin[1]) / res)) - r0
        c = int(math.floor((x - truth.origin[0]) / res)) - c0
        return not (0 <= r < far.shape[0] and 0 <= c < far.shape[1]) or bool(far[r, c])

    return outside


def outside_share(truth: GroundTruth, room: int, positions: Sequence[tuple[float, float]]) -> float:
    """The share of ``positions`` (world x, y: the robot's true ones at its scans) farther
    than OUTSIDE_M from the true room ``room``: scans taken in another place."""
    if not positions:
        return 0.0
    outside = outside_of(truth, room)
    return sum(outside(x, y) for x, y in positions) / len(positions)


def drift_of(trace: Sequence[StepRecord]) -> list[float]:
    """At each scan of a run: how far the belief's way since the first scan lies from the
    true way (the distance between the two displacements). The odometry frame starts on the
    world's axes (the robot set down facing north, as both believe), so no rotation is
    taken out: a heading error the dead reckoning picked up shows as the drift it causes."""
    known = [
        (t.x, t.y, t.true_x, t.true_y)
        for t in trace
        if t.true_x is not None and t.true_y is not None
    ]
    if not known:
        return []
    x0, y0, tx0, ty0 = known[0]
    return [math.hypot((x - x0) - (tx - tx0), (y - y0) - (ty - ty0)) for x, y, tx, ty in known]


def match_gateways(
    detected: Iterable[tuple[float, float]], doors: Sequence[Doorway], wide_m: float = 1.5
) -> GatewayScore:
    """Detections (world x, y) matched one to one to doorways whose line lies within MATCH_M,
    nearest pairs first."""
    det = list(detected)
    pairs = sorted(
        (d.distance_m(x, y), i, j)
        for i, (x, y) in enumerate(det)
        for j, d in enumerate(doors)
        if d.distance_m(x, y) <= MATCH_M
    )
    used_i: set[int] = set()
    used_j: set[int] = set()
    for _, i, j in pairs:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
    wide = [j for j, d in enumerate(doors) if d.width_m > wide_m]
    return GatewayScore(
        len(det), len(doors), len(used_j), len(wide), sum(1 for j in wide if j in used_j)
    )


def line_cells(
    grid: OccupancyGrid, door: Doorway, offset: tuple[float, float]
) -> list[tuple[int, int]]:
    """The cells (row, col) of a map (robot frame; ``offset``: the world position of its
    origin) along a true doorway's line, every half cell, its ends left out."""
    ox, oy = offset
    n = max(2, int(door.width_m / (grid.resolution_m / 2)))
    return [
        grid.world_to_cell(
            door.a[0] + (door.b[0] - door.a[0]) * t - ox,
            door.a[1] + (door.b[1] - door.a[1]) * t - oy,
        )
        for t in np.linspace(0.05, 0.95, n)
    ]


#: Why the explorer left its place through a doorway, read on its map at the scan before:
#: the doorway's line was kept out of (and crossed all the same), a gap in a wall was found
#: there but dropped, a passage there is narrow but no pinch, or nothing narrows there.
CAUSES = ("kept out", "gap dropped", "narrow, no pinch", "no narrowing")


def crossing_causes(
    explorer: Explorer,
    result: ExplorationResult,
    truth: GroundTruth,
    place: Place,
    offset: tuple[float, float],
) -> list[tuple[str, float]]:
    """Each time the robot truly left the place (``outside_share``), the cause (``CAUSES``)
    and the width of the true doorway of the place nearest to where it went out."""
    doors = [d for d in truth.doorways if place.room in d.rooms]
    outside = outside_of(truth, place.room)
    out = []
    inside = True
    for i, rec in enumerate(result.trace):
        if rec.true_x is None or rec.true_y is None:
            continue
        now = not outside(rec.true_x, rec.true_y)
        if inside and not now and i > 0 and doors:
            tx, ty = rec.true_x, rec.true_y
            door = min(doors, key=lambda d: d.distance_m(tx, ty))
            grid = OccupancyGrid(
                explorer.snapshots[i - 1], explorer.grid.resolution_m, explorer.grid.origin
            )
            view = crop_known(grid, margin=VIEW_MARGIN_CELLS)
            cells = [rc for rc in line_cells(view, door, offset) if view.in_bounds(*rc)]
            kept, _ = explorer.keep_out(view, result.home)
            cleaned = clean_map(view)
            gaps = find_gateways(cleaned, max_width_m=explorer.strategy.gateway_max_m)
            cx, cy = door.centre[0] - offset[0], door.centre[1] - offset[1]
            if any(kept[rc] for rc in cells):
                cause = CAUSES[0]
            elif any(math.hypot(g.x - cx, g.y - cy) <= MATCH_M for g in gaps):
                cause = CAUSES[1]
            elif narrow_mask(cleaned)[tuple(np.array(cells).T)].any() if cells else False:
                cause = CAUSES[2]
            else:
                cause = CAUSES[3]
            out.append((cause, door.width_m))
        inside = now
    return out


def door_state(grid: OccupancyGrid, door: Doorway, offset: tuple[float, float]) -> str:
    """How a map (robot frame; ``offset`` is the world position of its origin) shows a true
    doorway's line: "open" (half or more of it free), "closed" (a third or more of it wall:
    a doorway the sonar's echoes at its jambs closed), else "unseen"."""
    v = np.array(
        [
            float(grid.data[rc]) if grid.in_bounds(*rc) else 0.5
            for rc in line_cells(grid, door, offset)
        ]
    )
    if (v == FREE).mean() >= 0.5:
        return "open"
    if (v == OCCUPIED).mean() >= 0.3:
        return "closed"
    return "unseen"


def explore_place(
    plan: Plan, place: Place, strategy: str, seed: int, max_steps: int | None = None
) -> RunResult:
    """Explore one place as ``aike explore`` does (realistic noise) and score it."""
    t0 = time.perf_counter()
    robot = SimRobot(plan.world, place.start, noise="realistic", seed=seed)
    res, origin, shape = Explorer.lattice()
    scorer = place_scorer(plan, place.room, res, origin, shape, place.start)
    # the budget as ``aike explore`` sets it: None lets the explorer scale it with the place
    explorer = Explorer(
        robot,
        make_strategy(strategy),
        max_steps=max_steps,
        seed=seed,
        truth_pose=lambda: robot.true_pose,
    )
    result = explorer.run()
    truly = [
        (t.true_x, t.true_y) for t in result.trace if t.true_x is not None and t.true_y is not None
    ]
    outside = outside_share(plan.truth, place.room, truly)
    drift = max(drift_of(result.trace), default=0.0)
    full = explorer.grid.copy()
    full.data[:] = 0.5
    r0, c0 = full.world_to_cell(result.grid.origin[0] + 1e-6, result.grid.origin[1] + 1e-6)
    full.data[r0 : r0 + result.grid.rows, c0 : c0 + result.grid.cols] = result.grid.data
    shift = scorer.best_shift(full.data)
    acc, cov = scorer.score(full.data, shift)
    curve = [scorer.score(snap, shift)[0] for snap in explorer.snapshots]
    path95 = next(
        (rec.distance_m for rec, a in zip(result.trace, curve, strict=True) if a >= 0.95 * acc),
        result.distance_m,
    )
    sx, sy = place.start
    dx, dy = shift[1] * res, shift[0] * res
    doors = [d for d in plan.truth.doorways if place.room in d.rooms]
    gws = match_gateways(((g.x + sx + dx, g.y + sy + dy) for g in result.gateways), doors)
    sure = [g for g in result.gateways if g.confidence >= SURE]
    seen = match_gateways(((g.x + sx + dx, g.y + sy + dy) for g in sure), doors)
    states = [door_state(result.grid, d, (sx + dx, sy + dy)) for d in doors]
    open_doors = [d for d, st in zip(doors, states, strict=True) if st == "open"]
    gws_open = match_gateways(((g.x + sx + dx, g.y + sy + dy) for g in result.gateways), open_doors)
    wall_s = time.perf_counter() - t0  # the diagnosis of the crossings below not counted
    crossings = crossing_causes(explorer, result, plan.truth, place, (sx + dx, sy + dy))
    return RunResult(
        place,
        strategy,
        seed,
        acc,
        cov,
        result.steps,
        result.distance_m,
        result.sim_time_s,
        wall_s,
        path95,
        result.stop_reason,
        gws,
        seen,
        result,
        shift,
        (states.count("open"), states.count("unseen"), states.count("closed")),
        gws_open,
        outside,
        crossings,
        drift,
    )


# --- the report ---------------------------------------------------------------------------------
def f1(scores: Sequence[GatewayScore]) -> tuple[float, float, float, float]:
    """Precision, recall, F1, and recall on openings wider than 1.5 m, pooled over runs."""
    det = sum(g.detected for g in scores)
    tru = sum(g.true for g in scores)
    hit = sum(g.matched for g in scores)
    wide = sum(g.wide_true for g in scores)
    wide_hit = sum(g.wide_matched for g in scores)
    p = hit / det if det else 0.0
    rc = hit / tru if tru else 0.0
    f = 2 * p * rc / (p + rc) if p + rc else 0.0
    return p, rc, f, (wide_hit / wide if wide else float("nan"))


def by_half(
    runs: Sequence[RunResult], strategies: Sequence[str]
) -> Iterable[tuple[str, str, list[RunResult]]]:
    """(half, strategy, its runs) for each half and strategy that has runs."""
    for half in ("dev", "held-out"):
        for s in strategies:
            rs = [r for r in runs if r.place.half == half and r.strategy == s]
            if rs:
                yield half, s, rs


def summary_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """One table row per half and strategy."""
    lines = [
        "| half | strategy | runs | mean accuracy | lowest | coverage | steps | distance m "
        "| path to 95 % m | sim min | wall s | budget stops | gateway P / R / F1 | R > 1.5 m "
        "| seen-through P / R / F1 | scans outside |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for half, s, rs in by_half(runs, strategies):
        p, rc, f, w = f1([r.gateways for r in rs])
        sp, sr, sf, _ = f1([r.seen_through for r in rs])
        lines.append(
            f"| {half} | {s} | {len(rs)} | {statistics.mean(r.accuracy for r in rs):.3f} | "
            f"{min(r.accuracy for r in rs):.3f} | "
            f"{statistics.mean(r.coverage for r in rs):.3f} | "
            f"{statistics.mean(r.steps for r in rs):.0f} | "
            f"{statistics.mean(r.distance_m for r in rs):.1f} | "
            f"{statistics.mean(r.path_to_95_m for r in rs):.1f} | "
            f"{statistics.mean(r.sim_time_s for r in rs) / 60:.1f} | "
            f"{statistics.mean(r.wall_time_s for r in rs):.1f} | "
            f"{sum(r.stop_reason == 'max_steps' for r in rs)} | "
            f"{p:.2f} / {rc:.2f} / {f:.2f} | {w:.2f} | {sp:.2f} / {sr:.2f} / {sf:.2f} | "
            f"{100 * statistics.mean(r.outside for r in rs):.0f} % |"
        )
    return lines


def target_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """Each of issue 9's targets per half and strategy: the measured value, met or missed."""
    lines = ["| target | half | " + " | ".join(strategies) + " |"]
    lines.append("|---|---|" + "---|" * len(strategies))

    def cell(value: float, ok: bool) -> str:
        return "-" if math.isnan(value) else f"{value:.3f} {'met' if ok else '**missed**'}"

    for half in ("dev", "held-out"):
        by = {s: [r for r in runs if r.place.half == half and r.strategy == s] for s in strategies}
        rows: dict[str, list[str]] = {
            "mean accuracy ≥ 0.93": [],
            "every place ≥ 0.85 (lowest)": [],
            "gateway F1 ≥ 0.85": [],
            "recall > 1.5 m ≥ 0.8": [],
        }
        for s in strategies:
            rs = by[s]
            if not rs:
                for v in rows.values():
                    v.append("-")
                continue
            mean = statistics.mean(r.accuracy for r in rs)
            low = min(r.accuracy for r in rs)
            _, _, f, w = f1([r.gateways for r in rs])
            rows["mean accuracy ≥ 0.93"].append(cell(mean, mean >= 0.93))
            rows["every place ≥ 0.85 (lowest)"].append(cell(low, low >= 0.85))
            rows["gateway F1 ≥ 0.85"].append(cell(f, f >= 0.85))
            rows["recall > 1.5 m ≥ 0.8"].append(cell(w, w >= 0.8))
        for name, cells in rows.items():
            lines.append(f"| {name} | {half} | " + " | ".join(cells) + " |")
        if "aike" in strategies and "frontier" in strategies and by["aike"] and by["frontier"]:
            a = statistics.mean(r.accuracy for r in by["aike"])
            fr = statistics.mean(r.accuracy for r in by["frontier"])
            pa = statistics.mean(r.path_to_95_m for r in by["aike"])
            pf = statistics.mean(r.path_to_95_m for r in by["frontier"])
            ok = a >= fr and pa < pf
            lines.append(
                f"| aike ≥ frontier, shorter path to 95 % | {half} | "
                + " | ".join(
                    (
                        f"{a:.3f} vs {fr:.3f}, {pa:.1f} m vs {pf:.1f} m "
                        f"{'met' if ok else '**missed**'}"
                    )
                    if s == "aike"
                    else "-"
                    for s in strategies
                )
                + " |"
            )
    return lines


def door_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """How the final maps show the true doorways, and the gateways' recall on those shown
    open: what the detector could find, against what exploration left unseen."""
    lines = [
        "| half | strategy | true doorways | mapped open | unseen | closed (wall) "
        "| recall on open | recall on all |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for half, s, rs in by_half(runs, strategies):
        o = sum(r.doors_mapped[0] for r in rs)
        u = sum(r.doors_mapped[1] for r in rs)
        c = sum(r.doors_mapped[2] for r in rs)
        hit = sum(r.gateways_open.matched for r in rs if r.gateways_open is not None)
        _, rc, _, _ = f1([r.gateways for r in rs])
        lines.append(
            f"| {half} | {s} | {o + u + c} | {o} | {u} | {c} | "
            f"{hit / o if o else float('nan'):.2f} | {rc:.2f} |"
        )
    return lines


def crossing_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """Per half and strategy: how often the robot left its place, by cause and by the
    doorway's width."""
    bands = (("< 1.0 m", 0.0, 1.0), ("1.0-1.5 m", 1.0, 1.5), ("≥ 1.5 m", 1.5, math.inf))
    lines = [
        "| half | strategy | runs | times left | "
        + " | ".join(CAUSES)
        + " | "
        + " | ".join(b[0] for b in bands)
        + " |",
        "|---|---|---|---|" + "---|" * (len(CAUSES) + len(bands)),
    ]
    for half, s, rs in by_half(runs, strategies):
        xs = [x for r in rs for x in r.crossings]
        row = f"| {half} | {s} | {len(rs)} | {len(xs)} | "
        row += " | ".join(str(sum(c == cause for c, _ in xs)) for cause in CAUSES)
        row += " | " + " | ".join(str(sum(lo <= w < hi for _, w in xs)) for _, lo, hi in bands)
        lines.append(row + " |")
    return lines


def drift_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """Per half and strategy: each run's largest drift of the belief (``drift_of``), as
    median, 90th percentile and largest over the runs, how many runs drifted over
    ``DRIFT_BAD_M``, and the accuracy of those against the others."""
    lines = [
        "| half | strategy | runs | largest drift, median (m) | p90 (m) | max (m) | runs over "
        f"{DRIFT_BAD_M:g} m | their mean accuracy | the others' |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for half, s, rs in by_half(runs, strategies):
        d = sorted(r.drift_m for r in rs)
        bad = [r.accuracy for r in rs if r.drift_m > DRIFT_BAD_M]
        good = [r.accuracy for r in rs if r.drift_m <= DRIFT_BAD_M]
        lines.append(
            f"| {half} | {s} | {len(rs)} | {statistics.median(d):.2f} | "
            f"{d[min(len(d) - 1, int(0.9 * len(d)))]:.2f} | {d[-1]:.2f} | {len(bad)} | "
            f"{statistics.mean(bad) if bad else float('nan'):.3f} | "
            f"{statistics.mean(good) if good else float('nan'):.3f} |"
        )
    return lines


def kind_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """Mean and lowest accuracy per kind of place and strategy (both halves)."""
    lines = ["| kind | " + " | ".join(strategies) + " |", "|---|" + "---|" * len(strategies)]
    for kind in KINDS:
        cells = []
        for s in strategies:
            rs = [r.accuracy for r in runs if r.place.kind == kind and r.strategy == s]
            cells.append(f"{statistics.mean(rs):.3f} (lowest {min(rs):.3f})" if rs else "-")
        if any(c != "-" for c in cells):
            lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    return lines


def place_rows(runs: Sequence[RunResult], strategies: Sequence[str]) -> list[str]:
    """One row per place: its kind and size, and per strategy the mean over seeds."""
    head = "| place | half | kind | area m² | length m | doorways |"
    head += "".join(
        f" {s} acc | {s} steps | {s} out | {s} drift m | {s} gw found / detected |"
        for s in strategies
    )
    lines = [head, "|" + "---|" * (6 + 5 * len(strategies))]
    names = sorted(
        {r.place.name for r in runs}, key=lambda n: (n.split("#")[0], int(n.split("#")[1]))
    )
    for name in names:
        rs = [r for r in runs if r.place.name == name]
        p = rs[0].place
        row = (
            f"| {name} | {p.half} | {p.kind} | {p.area_m2:.0f} | {p.length_m:.1f} | "
            f"{rs[0].gateways.true} |"
        )
        for s in strategies:
            ss = [r for r in rs if r.strategy == s]
            if not ss:
                row += " - | - | - | - | - |"
                continue
            row += (
                f" {statistics.mean(r.accuracy for r in ss):.3f} |"
                f" {statistics.mean(r.steps for r in ss):.0f} |"
                f" {100 * statistics.mean(r.outside for r in ss):.0f} % |"
                f" {statistics.mean(r.drift_m for r in ss):.2f} |"
                f" {sum(r.gateways.matched for r in ss)} / {sum(r.gateways.detected for r in ss)} |"
            )
        lines.append(row)
    return lines


def render_building(plan: Plan, runs: Sequence[RunResult], path: Path) -> None:
    """The plan (grey walls), the true rooms explored (pale), each map over it (blue free, red
    walls), true doorways (orange) and detected gateways (green: right, magenta: wrong)."""
    from PIL import Image, ImageDraw

    gt = plan.truth
    rows, cols = gt.free.shape
    rgb = np.where(gt.free[..., None], 255, 90).astype(np.uint8).repeat(3, axis=2)
    for r in runs:
        m = gt.rooms == r.place.room
        rgb[m] = (235, 235, 200)
    res = gt.resolution_m
    for r in runs:
        g = r.result.grid
        cell_px = max(1, int(round(g.resolution_m / res)))
        sx, sy = r.place.start
        ox = g.origin[0] + sx + r.shift[1] * g.resolution_m - gt.origin[0]
        oy = g.origin[1] + sy + r.shift[0] * g.resolution_m - gt.origin[1]
        a, b = np.nonzero(g.data != 0.5)
        pr = np.floor((oy + (a + 0.5) * g.resolution_m) / res).astype(int)
        pc = np.floor((ox + (b + 0.5) * g.resolution_m) / res).astype(int)
        ok = (pr >= 0) & (pr < rows - 1) & (pc >= 0) & (pc < cols - 1)
        occ = g.data[a, b] == OCCUPIED
        for dr in range(cell_px):
            for dc in range(cell_px):
                for sel, colour in ((ok & ~occ, (150, 190, 255)), (ok & occ, (210, 30, 30))):
                    rgb[pr[sel] + dr, pc[sel] + dc] = colour
    img = Image.fromarray(np.flipud(rgb))
    draw = ImageDraw.Draw(img)

    def px(x: float, y: float) -> tuple[float, float]:
        return ((x - gt.origin[0]) / res, rows - (y - gt.origin[1]) / res)

    rooms = {r.place.room for r in runs}
    for d in gt.doorways:
        if rooms & set(d.rooms):
            draw.line([px(*d.a), px(*d.b)], fill=(255, 140, 0), width=3)
    for r in runs:
        sx, sy = r.place.start
        dx, dy = r.shift[1] * 0.1, r.shift[0] * 0.1
        doors = [d for d in gt.doorways if r.place.room in d.rooms]
        for gw in r.result.gateways:
            x, y = gw.x + sx + dx, gw.y + sy + dy
            ok = any(d.distance_m(x, y) <= MATCH_M for d in doors)
            u, v = px(x, y)
            draw.ellipse(
                [u - 5, v - 5, u + 5, v + 5], outline=(0, 170, 0) if ok else (220, 0, 220), width=2
            )
    img.save(path)


#: What a run of this benchmark executes: a change there (uncommitted) is said in the report.
MEASURED = (
    "aike_agent/explorer.py",
    "aike_agent/mapping",
    "aike_agent/strategies",
    "aike_agent/robot",
    "shared",
    "benchmarks/bench_realmaps.py",
)


def _commit() -> str:
    """The checkout's commit (short), with "+changes" when what the benchmark runs differs
    from it."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *MEASURED],
            cwd=REPO,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return (head or "unknown") + (" +changes" if dirty else "")


def write_report(
    args: argparse.Namespace,
    runs: list[RunResult],
    plans: dict[str, Plan],
    chosen: list[Place],
    per_kind: dict[str, int],
    every: dict[str, int],
    seeds: range,
    t0: float,
    pictures: bool,
) -> None:
    """Write the report (and, with ``pictures``, a picture per building)."""
    strategies = [s for s in args.strategies.split(",") if s]
    meta = dict(_META) or {
        "total_s": time.perf_counter() - t0,
        "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": _commit(),
    }
    total = float(meta["total_s"])
    done = len({r.place.name for r in runs})
    img_dir = Path(args.img)
    img_dir.mkdir(parents=True, exist_ok=True)
    drawn = []
    for name, plan in plans.items() if pictures else ():
        rs = [
            r
            for r in runs
            if r.place.building == name and r.strategy == strategies[0] and r.seed == 0
        ]
        if rs:
            render_building(plan, rs, img_dir / f"{name}.png")
            drawn.append(name)
    cmd = "python benchmarks/bench_realmaps.py" + (
        " --quick" if args.quick else f" --seeds {args.seeds}"
    )
    jobs = int(meta.get("jobs", args.jobs))
    cmd += f" --strategies {args.strategies}" + (f" --jobs {jobs}" if jobs > 1 else "")
    when = meta["when"]
    lines = [
        "# Real floor plans (issue 9)",
        "",
        f"Measured by `{cmd}` on: {machine()}; {when}, at commit {meta['commit']}; "
        f"{total / 60:.0f} min in all"
        + (f" ({jobs} explorations at once: wall times are each run's own)." if jobs > 1 else "."),
        "",
        "Plans: the room-segmentation benchmark maps of Fraunhofer IPA (`../shared/maps/ipa`, "
        "0.05 m/px), read as their evaluation reads them (rooms: 8-connected regions white in map "
        "and ground truth, at least 1 m²; doorways: groups free in the map but not white in the "
        "ground truth). Each place is explored from its most open point, facing north, realistic "
        "noise, the explorer's default budget; accuracy is the paper's metric over the true room "
        "and its wall ring. A gateway is right when its centre lies within 0.5 m of a true "
        "doorway's line of that room, one to one. *Scans outside*: the share of the robot's "
        f"scans taken with its true position more than {OUTSIDE_M:g} m outside the true room "
        "(through a doorway, in another place: issue 9 asks the explorer to stay on its side "
        "of a gateway's line).",
        "",
        f"Development buildings: {', '.join(DEV_BUILDINGS)}. Held out (never tuned on): "
        f"{', '.join(HELD_OUT_BUILDINGS)}.",
        f"Sample: up to {per_kind} places per kind and half, spread over sizes "
        f"(places of each kind available: {every}); rooms longer than {MAX_EXTENT_M:g} m "
        f"(corridors {MAX_CORRIDOR_M:g} m) are left out (the place map is 40 m square). "
        f"{len(chosen)} places, seeds {list(seeds)}"
        + ("." if done == len(chosen) else f"; {done} places done so far (run in progress)."),
        "",
        "## Summary",
        "",
        *summary_rows(runs, strategies),
        "",
        "## Targets (issue 9)",
        "",
        *target_rows(runs, strategies),
        "",
        "## How each rule finds gateways",
        "",
        "- `paper`: section 4.3 as published: runs of free cells along a row or column, 0.5 to "
        "1.1 m, closed by wall cells at both ends, none unknown "
        "(`aike_agent/mapping/gateways.py`).",
        "- `aike` (issue 9): on the finished, cleaned place map, the critical points of the "
        "skeleton of its free space (`aike_agent/mapping/critical_points.py`): skeleton cells "
        "whose two nearest wall cells lie on opposite sides, with the least clearance of the "
        "skeleton within 0.5 m and wider free space within 0.5 m; the gap, jamb to jamb, 0.5 to "
        "3.0 m; a jamb must not be a wall met face on; both sides of the line seen free beyond "
        "a wall's fringe; no way around shorter than twice the width plus 2 m. The gaps in "
        "walls along the grid are added under the same tests of both sides. Each gateway has "
        "its centre, width, the direction across it out of the place and a confidence (the "
        "share of its line seen free; half that with nothing seen behind it), in `aike explore "
        "--json`. A gateway leads out of the place when the place lies on one side of it, read "
        "0.4 m off its line or, inside a doorway's passage (a thick wall), where the passage "
        "ends. Before the place is done, each gateway with nothing seen behind it is looked at "
        "with one more scan from 0.45 m in front of it (a wall whose echoes were missed closes "
        "the gap; a doorway is seen through). While exploring, the rule keeps to the place by "
        "the gaps along the grid, as before.",
        "- `frontier`: the same gateways as `aike` (Yamauchi's moves: the nearest frontier by "
        "path).",
        "",
        "## Doorways in the maps",
        "",
        "Each true doorway of an explored place, as its final map shows the doorway's line: "
        "open (half of it or more free), closed (a third or more wall: the sonar's echoes at "
        "the jambs closed it), or unseen (exploration left it unknown). A detector can find "
        "only the open ones.",
        "",
        *door_rows(runs, strategies),
        "",
        "## Where the explorer left its place",
        "",
        "Each time the robot truly went from the place into another, read on its map at the "
        "scan before: the doorway's line was kept out of (*kept out*, and crossed all the "
        "same: where its map lies off the truth, or by a stall's back-off), a gap in a wall "
        "was found there but dropped (*gap dropped*: the free space does not narrow on both "
        "sides, or the room lies on both), a passage there is narrow but no pinch (*narrow, "
        "no pinch*), or nothing narrows there in the map (*no narrowing*: a doorway wider "
        "than the 1.0 m the explorer keeps out of, or a line the ground truth draws where the "
        "walls run on). By the true doorway's width on the right.",
        "",
        *crossing_rows(runs, strategies),
        "",
        "## How far the belief drifted",
        "",
        "The place map is drawn where the robot believes it is: dead reckoning with the "
        "explorer's wall odometry (the slip the walls seen square-on show between two scans). "
        "The drift at a scan: how far the belief's way since the first scan lies from the true "
        "way. Per run its largest; by place in the table below (*drift*).",
        "",
        *drift_rows(runs, strategies),
        "",
        "## By kind",
        "",
        *kind_rows(runs, strategies),
        "",
        "## Places",
        "",
        *place_rows(runs, strategies),
        "",
        "## Pictures",
        "",
        f"Maps of `{strategies[0]}` seed 0 over the plan: pale = the true rooms explored, blue = "
        "mapped free, red = mapped wall, orange = true doorways, green circle = a right gateway, "
        "magenta = a wrong one.",
        "",
    ]
    for name in drawn:
        rel = os.path.relpath(img_dir / f"{name}.png", Path(args.out).parent)
        lines += [f"### {name}", "", f"![{name}]({rel})", ""]
    Path(args.out).write_text("\n".join(lines))


#: When, at which commit and how long a run saved by ``--save`` ran (set by ``--load``).
_META: dict[str, float | str] = {}

#: The plans loaded by ``main``, by name (worker processes inherit them).
_PLANS: dict[str, Plan] = {}


def choose_places(
    per_kind: dict[str, int], only: Sequence[str] = (), root: Path | None = None
) -> tuple[dict[str, Plan], list[Place], dict[str, int]]:
    """The plans of both halves, the places explored (``only`` these NAME#ROOM, else the
    sample of ``per_kind``; development first), and how many places of each kind there are."""
    plans: dict[str, Plan] = {}
    chosen: list[Place] = []
    every: dict[str, int] = {}
    for half, names in (("dev", DEV_BUILDINGS), ("held-out", HELD_OUT_BUILDINGS)):
        pool: list[Place] = []
        for name in names:
            plans[name] = load_plan(name, root)
            pool += places_of(plans[name], half)
        for p in pool:
            every[p.kind] = every.get(p.kind, 0) + 1
        chosen += [p for p in pool if p.name in only] if only else sample(pool, per_kind)
    return plans, chosen, every


def _run_task(task: tuple[Place, str, int], max_steps: int | None) -> RunResult:
    """One exploration of the run's list: (place, strategy, seed)."""
    place, strategy, seed = task
    return explore_place(_PLANS[place.building], place, strategy, seed, max_steps)


def _done(r: RunResult) -> RunResult:
    """Print one finished run's line and hand it back."""
    print(
        f"{r.place.name:28s} {r.place.kind:10s} {r.strategy:8s} seed {r.seed}: "
        f"acc {r.accuracy:.3f} cov {r.coverage:.3f} steps {r.steps} ({r.stop_reason}) gw "
        f"{r.gateways.matched}/{r.gateways.detected} of {r.gateways.true} {r.wall_time_s:.1f} s",
        flush=True,
    )
    return r


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a few places, one seed (development)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--strategies", default="aike,frontier")
    ap.add_argument(
        "--max-steps", type=int, default=None, help="the explorer's budget (default: its own)"
    )
    ap.add_argument("--places", default="", help="only these places (NAME#ROOM,...)")
    ap.add_argument("--jobs", type=int, default=1, help="explorations run at once (processes)")
    ap.add_argument("--save", default="", help="keep the runs in this file (pickle)")
    ap.add_argument("--load", default="", help="write the report from runs saved by --save")
    ap.add_argument("--out", default="docs/REALMAPS.md")
    ap.add_argument("--img", default="docs/img/realmaps")
    args = ap.parse_args(argv)
    root = data_dir()
    if not root.is_dir():
        sys.exit(f"bench_realmaps: no plans at {root} (set AIKE_IPA_DIR)")
    strategies = [s for s in args.strategies.split(",") if s]
    per_kind = QUICK_PER_KIND if args.quick else PER_KIND
    seeds = range(1 if args.quick else args.seeds)
    only = [n for n in args.places.split(",") if n]
    plans, chosen, every = choose_places(per_kind, only, root)
    # dev and held-out places alternate, so a run cut short still reports both halves
    dev = [p for p in chosen if p.half == "dev"]
    held = [p for p in chosen if p.half != "dev"]
    chosen = [p for pair in itertools.zip_longest(dev, held) for p in pair if p is not None]
    runs: list[RunResult] = []
    t0 = time.perf_counter()
    tasks = [(place, s, seed) for place in chosen for s in strategies for seed in seeds]
    _PLANS.update(plans)
    if args.load:  # the report again from a saved run (no exploring)
        with open(args.load, "rb") as fh:
            saved = pickle.load(fh)
        runs, _META["total_s"] = saved["runs"], saved["total_s"]
        _META["when"], _META["commit"] = saved["when"], saved["commit"]
        _META["jobs"] = saved["jobs"]
        runs = [
            r
            for r in runs
            if (r.place.name, r.strategy, r.seed) in {(t[0].name, t[1], t[2]) for t in tasks}
        ]
    elif args.jobs > 1:
        ctx = multiprocessing.get_context("fork")  # the workers share the loaded plans
        with ProcessPoolExecutor(args.jobs, mp_context=ctx) as executor:
            futures = [executor.submit(_run_task, t, args.max_steps) for t in tasks]
            for fut in as_completed(futures):
                runs.append(_done(fut.result()))
                write_report(args, runs, plans, chosen, per_kind, every, seeds, t0, False)
    else:
        for t in tasks:
            runs.append(_done(_run_task(t, args.max_steps)))
            # the report so far, so a long run leaves its numbers even when cut short
            write_report(args, runs, plans, chosen, per_kind, every, seeds, t0, False)
    order = {(t[0].name, t[1], t[2]): i for i, t in enumerate(tasks)}
    runs.sort(key=lambda r: order[(r.place.name, r.strategy, r.seed)])
    if args.save:
        # the place map as mapped is the bulk of a run: keep the cleaned map only
        for r in runs:
            r.result.raw = r.result.grid
        saved = {
            "runs": runs,
            "total_s": time.perf_counter() - t0,
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "commit": _commit(),
            "jobs": args.jobs,
        }
        with open(args.save, "wb") as fh:
            pickle.dump(saved, fh)
    write_report(args, runs, plans, chosen, per_kind, every, seeds, t0, pictures=True)


if __name__ == "__main__":
    main()
