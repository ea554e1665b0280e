"""Building exploration by 1 to 3 agents: the built-in office and real floor plans (issue 10), a
PIKE server on SQLite in a thread, simulated agents sharing one world at full speed, as
``pike demo --world NAME|FILE --agents N --speed max`` runs them.

Usage: python benchmarks/bench_building.py [--dev-seeds 0,1,2,3] [--held-out-seeds 10,20,30,40]
                                           [--plans Freiburg101_scan,office_c,lab_b_scan,office_d]
                                           [--plan-seeds 0] [--dock NAME=X,Y ...]
                                           [--agents 1,2,3] [--fixed-agents 3]
                                           [--wall-limit-s 720] [--jobs 1]
                                           [--out docs/BUILDING_BENCH.md]
(``--jobs N`` runs up to N explorations at once, each in its own process with its own server:
then each run's wall time includes sharing the CPU with the others. An empty list skips that
part: ``--dev-seeds '' --held-out-seeds ''`` runs no office, ``--plans ''`` no real plan.)

**The office** (seven places): tuning apart from judging (issue 16). ``DEV_SEEDS`` are the
development set, the runs the agent's constants were chosen on (the doorway feel in
``aike_agent/doorway.py``, the exploration and crossing constants in
``aike_agent/modes/explore.py``, ``aike_agent/crossing.py`` and ``aike_agent/pose.py``);
``HELD_OUT_SEEDS`` were never looked at while tuning. A run's seed is the first robot's (robot k
has seed + k). ``tests/test_building.py`` runs three agents on development seeds 0 and 1
and held-out seed 10. Reported: places and linked gateways, and the merged map's accuracy
over the whole building (the paper's metric, every place connected to the start).

**Real plans**: the IPA room-segmentation maps (``../shared/maps/ipa`` or ``$AIKE_IPA_DIR``), read
with their ground truth by ``benchmarks/bench_realmaps.py`` (a room: a region white in both the
map and the ground truth, at least 1 m²). Which plan is development and which held out is
``bench_realmaps.DEV_BUILDINGS`` / ``HELD_OUT_BUILDINGS``; each row names its half. Each plan
runs from the dock ``pike demo`` picks without ``--start`` (``pike_server.demo.demo_starts``: the
world's start, else ``World.open_spot``, the most central clear spot of the largest open region),
the other robots behind it; ``--dock NAME=X,Y`` adds runs of that plan from a given dock,
``--dock NAME=hub`` from the clearest point of the true room with the most doorways. Each
place's exploration has ``pike demo``'s step budget (``DemoFleet.max_steps``: None, the
explorer's automatic one, growing with the place's free space); the ``--fixed-agents`` counts
also run with the fixed ``FIXED_STEPS`` a place that the fleet had before, to show what a fixed
budget costs. Scored on the merged building map (``GET /map``, in the
first robot's start frame) at its best translation within 2 cells (``shared.accuracy.Scorer``):

- **rooms reached**: true rooms at least ``REACHED_FRACTION`` of whose free cells the map shows
  free;
- **accuracy, all rooms**: the paper's metric with every true room (and the ring of wall cells
  around them) as the baseline: a room never mapped counts fully against it;
- **accuracy, rooms reached**: the same over the reached rooms only (its own best translation).

Every run is bounded: the fleet gets ``--wall-limit-s`` seconds of wall time, then it is halted
and scored as it stands; the row says how each agent's exploration ended. Runs with several
agents differ with the threads' timing even on one seed.

**Pose and placement errors** (issue 10: pose error p95 under 0.15 m, no place more than
0.15 m off), every run: each place's frame origin in the world is recorded by wrapping the
agent's ``_create_place`` in this process (``_watch_creation``, observation only): the start
place's is the dock (``DemoFleet.frame_origin``), a place made on crossing has its origin where
its creator stands (its true pose). A sampler thread reads every running agent's belief
(``pose_in_place``) every ``SAMPLE_PERIOD_S`` of wall time against the truth in its place's
frame (``pose_error``): median, p95, max over the run's samples. Each place's offset in the
merged map (``GET /map``'s ``places``) is compared with its true one (``placement_errors``).
"""

from __future__ import annotations

import argparse
import collections
import datetime as dt
import json
import logging
import math
import multiprocessing
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_realmaps import DEV_BUILDINGS, HELD_OUT_BUILDINGS, Plan, data_dir, load_plan  # noqa: E402

from aike_agent.client import PikeClient  # noqa: E402
from pike_server.app import create_app  # noqa: E402
from pike_server.demo import DemoFleet, ServerThread  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared.accuracy import Scorer, accuracy  # noqa: E402
from shared.errors import NotFound  # noqa: E402
from shared.grid import FREE, UNKNOWN, OccupancyGrid  # noqa: E402
from shared.machine import describe as machine  # noqa: E402
from shared.rosmap import load_world  # noqa: E402

OP = "op-key-for-the-building-benchmark-000001"
FLEET = "fleet-key-for-the-building-benchmark-001"

#: The development set: the constants were tuned on these seeds.
DEV_SEEDS = (0, 1, 2, 3)
#: Held out: never used for tuning (no robot seed shared with the development set's runs).
HELD_OUT_SEEDS = (10, 20, 30, 40)
#: Real plans run by default: two development buildings and two held out (Freiburg101_scan, the
#: development half's smallest, 10 rooms; office_c, 34; lab_b_scan and office_d, the held-out
#: half's two smallest unfurnished, 24 and 25).
PLANS = ("Freiburg101_scan", "office_c", "lab_b_scan", "office_d")
#: The step budget of each place's exploration in ``pike demo`` (``DemoFleet.max_steps``;
#: None: the explorer's automatic budget).
DEMO_STEPS = DemoFleet.max_steps
#: The fixed budget a place the fleet had until 2026-12-17, run beside it for comparison.
FIXED_STEPS = 150
#: A true room is reached when the merged map shows at least this share of its cells free.
REACHED_FRACTION = 0.5
#: A picked dock in a true room smaller than this is called out (the robots crowd it).
SMALL_ROOM_M2 = 10.0
#: What the agents log as warnings is counted per message; the row lists the most frequent.
TOP_WARNINGS = 3


class _Counter(logging.Handler):
    """Counts warnings by their message template (what went wrong, not where)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.counts: collections.Counter[str] = collections.Counter()

    def emit(self, record: logging.LogRecord) -> None:
        # numbers (agents, gateways, coordinates) stripped: the same trouble counts as one
        self.counts[re.sub(r"(?<![A-Za-z])-?\d+(\.\d+)?", "#", record.getMessage())] += 1


#: How each place's exploration ended in this process's run: (explorer's stop reason, steps).
_PLACE_ENDS: list[tuple[str, int]] = []


def _watch_places() -> None:
    """Record how each exploration of a place ends (the explorer's stop reason): the agent's
    ``PlaceMapping._map_place`` wrapped, its result passed on unchanged (observation only)."""
    from aike_agent.place_map import PlaceMapping

    inner = PlaceMapping._map_place  # noqa: SLF001
    if getattr(inner, "bench_watch", False):
        return

    def watched(self: Any, *args: Any, **kwargs: Any) -> Any:
        out = inner(self, *args, **kwargs)
        _PLACE_ENDS.append((out.result.stop_reason, out.result.steps))
        return out

    watched.bench_watch = True  # type: ignore[attr-defined]
    PlaceMapping._map_place = watched  # type: ignore[method-assign]  # noqa: SLF001


#: Each place's frame origin in the world in this process's run: place id -> (the name it was
#: created under, the creating robot's true position when it created it). The start place's
#: frame is the dock's (``DemoFleet.frame_origin``), whoever created it.
_ORIGINS: dict[int, tuple[str, tuple[float, float]]] = {}
#: The agents (by name) inside ``_create_place`` just now: not sampled.
_CREATING: set[str] = set()
#: Wall seconds between two samples of every agent's pose error.
SAMPLE_PERIOD_S = 0.1
#: Issue 10's targets: pose error p95 and every place's placement in the merged map, metres.
POSE_P95_TARGET_M = 0.15
PLACEMENT_TARGET_M = 0.15


def _watch_creation() -> None:
    """Record where each place's frame lies in the world: the agent's ``_create_place``
    wrapped (observation only, its answer passed on unchanged). A place made on crossing has
    its frame's origin where the robot stands (``cross_into_new_place``: ``Here(new_id,
    self._odom_xy())``, read while it stands still), so the creating robot's true position
    is that origin; an id answered for a name taken before (another agent's place) keeps the
    origin recorded first."""
    from aike_agent.agent import FleetAgent

    inner = FleetAgent._create_place  # noqa: SLF001
    if getattr(inner, "bench_watch", False):
        return

    def watched(self: Any, name: str) -> int:
        _CREATING.add(self.name)
        try:
            p = self.robot.true_pose
            place_id = inner(self, name)
            _ORIGINS.setdefault(int(place_id), (name, (float(p.x), float(p.y))))
            return place_id
        finally:
            _CREATING.discard(self.name)

    watched.bench_watch = True  # type: ignore[attr-defined]
    FleetAgent._create_place = watched  # type: ignore[method-assign]  # noqa: SLF001


def dropped_gateways(gateways: list[dict[str, Any]], skipped: set[int]) -> int:
    """How many gateways (``GET /gateways``) the fleet gave up on: unlinked, and reported
    impassable (PIKE keeps why) or skipped by an agent that could not tell PIKE."""
    return sum(1 for g in gateways if g["place_b"] is None
               and (bool(g.get("impassable")) or int(g["id"]) in skipped))


def frame_origins(created: dict[int, tuple[str, tuple[float, float]]],
                  dock: tuple[float, float]) -> dict[int, tuple[float, float]]:
    """Each place's frame origin in the world from ``_ORIGINS``' records: the dock for the
    place named ``start``, else where its creator stood."""
    return {pid: dock if name == "start" else xy for pid, (name, xy) in created.items()}


def pose_error(believed: tuple[float, float], true_xy: tuple[float, float],
               origin: tuple[float, float]) -> float:
    """How far an agent's belief (x, y in its place's frame) lies from the truth: the robot's
    true world position less the place frame's true origin (the frames share the world's
    axes: odometry starts facing as the robot does)."""
    return math.hypot(believed[0] - (true_xy[0] - origin[0]),
                      believed[1] - (true_xy[1] - origin[1]))


def placement_errors(origins: dict[int, tuple[float, float]], offsets: list[dict[str, Any]],
                     root: int) -> dict[int, float]:
    """How far each place lies off in the merged building map: its offset there (``GET
    /map``'s ``places``, in the root place's frame) against the true one, its frame origin
    less the root's. Places whose true origin is unknown are left out (all, when the root's
    is)."""
    if root not in origins:
        return {}
    rx, ry = origins[root]
    out: dict[int, float] = {}
    for p in offsets:
        pid = int(p["place_id"])
        if pid in origins:
            ox, oy = origins[pid]
            out[pid] = math.hypot(float(p["x"]) - (ox - rx), float(p["y"]) - (oy - ry))
    return out


def error_summary(samples: list[float]) -> dict[str, Any]:
    """Median, 95th percentile (linear interpolation) and max of error samples, and their
    number (None figures when there are none)."""
    if not samples:
        return {"median": None, "p95": None, "max": None, "samples": 0}
    a = np.asarray(samples, dtype=float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "samples": len(samples)}


class _PoseSampler:
    """Every ``SAMPLE_PERIOD_S`` of wall time, each running agent's pose error: its belief
    (``pose_in_place``: odometry less its place's home) against the simulator's truth in that
    place's frame. An agent in no place, inside ``_create_place``, in a place whose origin
    is not recorded, or whose exploration has ended, is not sampled; a sample whose place
    changed while it was read is dropped. The robot's truth and odometry are read one after
    the other while it may move (by 1 cm increments): a sample may be that much off."""

    def __init__(self, fleet: DemoFleet) -> None:
        self.fleet = fleet
        self.samples: dict[str, list[float]] = collections.defaultdict(list)
        self.by_place: dict[int, list[float]] = collections.defaultdict(list)
        #: the samples less an agent's repeats while it stands still (same place, belief and
        #: truth as its sample before): a robot stuck for minutes counts once per stop
        self.distinct: dict[str, list[float]] = collections.defaultdict(list)
        self._last: dict[str, tuple[float, ...]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="bench-pose")

    def start(self) -> _PoseSampler:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _loop(self) -> None:
        while not self._stop.wait(SAMPLE_PERIOD_S):
            self.sample()

    def sample(self) -> None:
        fleet = self.fleet
        if "aike-1" not in fleet.starts:
            return
        origins = frame_origins(dict(_ORIGINS), fleet.frame_origin)
        for a in list(fleet.agents):
            if a.name in fleet.outcomes or a.name in _CREATING:
                continue
            here = a.here
            if here is None or here.place_id not in origins:
                continue
            x, y, _ = a.pose_in_place()
            p = a.robot.true_pose
            if a.here is not here:
                continue
            e = pose_error((x, y), (p.x, p.y), origins[here.place_id])
            self.samples[a.name].append(e)
            self.by_place[here.place_id].append(e)
            state = (float(here.place_id), x, y, p.x, p.y)
            if self._last.get(a.name) != state:
                self.distinct[a.name].append(e)
            self._last[a.name] = state


def _labels_on(plan: Plan, res: float, origin: tuple[float, float],
               shape: tuple[int, int]) -> np.ndarray:
    """The true room label (0 none) at the centre of each cell of a lattice."""
    gt = plan.truth
    ys = origin[1] + (np.arange(shape[0]) + 0.5) * res
    xs = origin[0] + (np.arange(shape[1]) + 0.5) * res
    r = np.floor((ys - gt.origin[1]) / gt.resolution_m).astype(int)
    c = np.floor((xs - gt.origin[0]) / gt.resolution_m).astype(int)
    rows, cols = gt.rooms.shape
    out = np.zeros(shape, dtype=gt.rooms.dtype)
    ok_r, ok_c = (r >= 0) & (r < rows), (c >= 0) & (c < cols)
    sub = gt.rooms[np.clip(r, 0, rows - 1)][:, np.clip(c, 0, cols - 1)]
    out[np.ix_(ok_r, ok_c)] = sub[np.ix_(ok_r, ok_c)]
    return out


def plan_scores(grid: OccupancyGrid, plan: Plan, start_world: tuple[float, float],
                search: int = 2) -> dict[str, Any]:
    """Rooms reached, and the paper's accuracy over all true rooms and over those reached, of a
    building map ``grid`` (origin at the first robot's start, ``start_world``)."""
    res = grid.resolution_m
    margin = int(np.ceil(max(plan.world.width_m, plan.world.height_m) / res))
    origin = (grid.origin[0] - margin * res, grid.origin[1] - margin * res)
    shape = (grid.rows + 2 * margin, grid.cols + 2 * margin)
    data = np.full(shape, 0.5, dtype=np.float32)
    data[margin:margin + grid.rows, margin:margin + grid.cols] = grid.data
    seen: dict[str, Any] = {}

    def rooms_interior(keep: np.ndarray | None) -> Any:
        def interior(occ: np.ndarray, world_origin: tuple[float, float], big: tuple[int, int],
                     start_rc: tuple[int, int]) -> np.ndarray:
            del start_rc
            if "labels" not in seen:
                seen["labels"] = _labels_on(plan, res, world_origin, big)
                seen["occ"] = occ
            labels = seen["labels"]
            rooms = labels > 0 if keep is None else np.isin(labels, keep)
            return rooms & ~occ
        return interior

    everything = Scorer(plan.world, res, origin, shape, start_world, search,
                        interior=rooms_interior(None))
    shift = everything.best_shift(data)
    acc_all, cov_all = everything.score(data, shift)
    # the map on the scorer's padded lattice at that shift: lattice cell (R, C) shows map cell
    # (R - search - dr, C - search - dc)
    labels, occ = seen["labels"], seen["occ"]
    shown = np.full(labels.shape, 0.5, dtype=np.float32)
    r0, c0 = search + shift[0], search + shift[1]
    shown[r0:r0 + shape[0], c0:c0 + shape[1]] = data[: labels.shape[0] - r0,
                                                     : labels.shape[1] - c0]
    inside = (labels > 0) & ~occ
    total = np.bincount(labels[inside], minlength=int(labels.max()) + 1)
    free = np.bincount(labels[inside & (shown == FREE)], minlength=len(total))
    reached = [k for k in plan.truth.room_ids
               if total[k] and free[k] / total[k] >= REACHED_FRACTION]
    if reached:
        part = Scorer(plan.world, res, origin, shape, start_world, search,
                      interior=rooms_interior(np.asarray(reached)))
        acc_reached, _ = part.score(data, part.best_shift(data))
    else:
        acc_reached = math.nan
    return {"rooms": len(plan.truth.room_ids), "reached": len(reached),
            "accuracy_all": acc_all, "coverage_all": cov_all, "accuracy_reached": acc_reached}


def room_at(plan: Plan, xy: tuple[float, float]) -> dict[str, Any] | None:
    """The true room a point lies in: its area and how many doorways it has (None: in no
    room, e.g. on a doorway's line)."""
    gt = plan.truth
    r = int(np.floor((xy[1] - gt.origin[1]) / gt.resolution_m))
    c = int(np.floor((xy[0] - gt.origin[0]) / gt.resolution_m))
    if not (0 <= r < gt.rooms.shape[0] and 0 <= c < gt.rooms.shape[1]) or not gt.rooms[r, c]:
        return None
    k = int(gt.rooms[r, c])
    return {"room": k, "area_m2": float((gt.rooms == k).sum()) * gt.resolution_m ** 2,
            "doorways": sum(1 for d in gt.doorways if k in d.rooms)}


def one_run(world_name: str, agents: int, seed: int,
            dock: tuple[float, float] | str | None = None,
            wall_limit_s: float = 720.0, max_steps: int | None = DEMO_STEPS) -> dict[str, Any]:
    """One exploration of ``world_name`` (the office, or a real plan by name) by ``agents``
    agents, halted after ``wall_limit_s`` seconds of wall time; ``max_steps`` is each place's
    step budget (None: the explorer's automatic one, growing with the free space)."""
    root = logging.getLogger()
    root.setLevel(logging.WARNING)
    counter = _Counter()
    root.addHandler(counter)
    _watch_places()
    _PLACE_ENDS.clear()
    _watch_creation()
    _ORIGINS.clear()
    plan = None if world_name == "office" else load_plan(world_name)
    given = dock
    if isinstance(dock, str):  # "hub"
        assert plan is not None, "a hub dock needs a real plan's ground truth"
        dock = hub_dock(plan)
    where = "office" if plan is None else str(data_dir() / f"{world_name}.yaml")
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(data_dir=Path(d), operator_key=OP, fleet_key=FLEET, dev=True)
        srv = ServerThread(create_app(settings)).start()
        fleet = DemoFleet(srv.url, FLEET, where, agents, seed=seed, dock=dock,
                          max_steps=max_steps)
        t0 = time.perf_counter()
        sampler = _PoseSampler(fleet)
        fleet.start()
        sampler.start()
        finished = fleet.join(wall_limit_s)
        sampler.stop()
        wall = time.perf_counter() - t0
        ended = {a.name: fleet.outcomes.get(a.name, "still exploring at the wall limit")
                 for a in fleet.agents}
        skipped = set().union(*(getattr(a, "skipped", set()) for a in fleet.agents))
        op = PikeClient(srv.url, OP)
        try:
            # halt first when the limit ran out, so the map is read as it stands
            if not finished:
                for a in fleet.agents:
                    a.control.set("halted")
                fleet.join(60.0)
            places = op.places()
            gateways = op.gateways()
            linked = sum(1 for g in gateways if g["place_b"] is not None)
            dropped = dropped_gateways(gateways, skipped)
            start = fleet.frame_origin
            try:
                building = op._json("GET", "/map")  # noqa: SLF001
            except NotFound:  # halted before any place was uploaded: an empty map
                building = None
            grid = (OccupancyGrid(np.full((1, 1), UNKNOWN, dtype=np.float32), 0.1, (0.0, 0.0))
                    if building is None else OccupancyGrid.from_wire(building))
            origins = frame_origins(dict(_ORIGINS), start)
            off = ({} if building is None else
                   placement_errors(origins, building["places"], int(building["root_place"])))
            if plan is None:
                world = load_world("office")
                acc, cov = accuracy(grid, world, start, building=True)
                place_acc, _ = accuracy(grid, world, start)
                scores: dict[str, Any] = {"accuracy": acc, "coverage": cov,
                                          "place_accuracy": place_acc}
            else:
                scores = plan_scores(grid, plan, start)
        finally:
            op.close()
            sim = max(r.clock_s for r in fleet.shared.robots.values())
            fleet.stop()
            srv.stop()
    root.removeHandler(counter)
    dock_room = None if plan is None else room_at(plan, start)
    return {"world": world_name, "agents": agents, "seed": seed, "dock": start,
            "dock_room": dock_room, "max_steps": max_steps,
            "dock_given": given, "finished": finished, "ended": ended,
            "sim_min": sim / 60, "wall_s": wall, "places": len(places),
            "gateways": len(gateways), "linked": linked, "dropped": dropped,
            "warnings": counter.counts.most_common(TOP_WARNINGS),
            "place_ends": collections.Counter(r for r, _ in _PLACE_ENDS).most_common(),
            "pose_error": error_summary([e for v in sampler.samples.values() for e in v]),
            "pose_error_distinct": error_summary(
                [e for v in sampler.distinct.values() for e in v]),
            "pose_error_by_agent": {k: error_summary(v) for k, v in sorted(
                sampler.samples.items())},
            "pose_error_by_place": {str(k): error_summary(v) for k, v in sorted(
                sampler.by_place.items())},
            "placement": _placement(off, origins, building), **scores}


def _placement(off: dict[int, float], origins: dict[int, tuple[float, float]],
               building: dict[str, Any] | None) -> dict[str, Any]:
    """The merged map's placement errors of a run: the worst, which place, each place's, and
    how many places of the map have no recorded true origin."""
    placed = [] if building is None else [int(p["place_id"]) for p in building["places"]]
    worst = max(off, key=lambda k: off[k]) if off else None
    return {"max": None if worst is None else off[worst], "worst_place": worst,
            "root": None if building is None else int(building["root_place"]),
            "by_place": {str(k): v for k, v in sorted(off.items())},
            "origins": {str(k): list(v) for k, v in sorted(origins.items())},
            "placed": len(placed), "no_truth": sum(1 for k in placed if k not in off)}


#: What a run's progress line leaves out (long; in the JSON).
_QUIET = ("world", "warnings", "pose_error_distinct", "pose_error_by_agent",
          "pose_error_by_place", "placement")


def _run(job: tuple[Any, ...]) -> dict[str, Any]:
    r = one_run(*job)
    print(f"{r['world']} agents {r['agents']} seed {r['seed']}: "
          + ", ".join(f"{k} {v}" for k, v in r.items() if k not in _QUIET)
          + f", worst placement {r['placement']['max']} (place {r['placement']['worst_place']})",
          flush=True)
    return r


def _seeds(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _dock(text: str) -> tuple[str, tuple[float, float] | str]:
    name, _, xy = text.partition("=")
    if xy.strip() == "hub":
        return name.strip(), "hub"
    x, _, y = xy.partition(",")
    try:
        return name.strip(), (float(x), float(y))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--dock wants NAME=X,Y or NAME=hub, got {text!r}") from None


def hub_dock(plan: Plan) -> tuple[float, float]:
    """The clearest point (farthest from the room's edge) of the true room with the most
    doorways: a building's corridor or hall, where a fleet would be set down."""
    from scipy import ndimage

    gt = plan.truth
    doors = collections.Counter(k for d in gt.doorways for k in d.rooms)
    hub = doors.most_common(1)[0][0]
    clear = ndimage.distance_transform_edt(gt.rooms == hub)
    r, c = np.unravel_index(int(np.argmax(clear)), clear.shape)
    return (round(float(gt.origin[0] + (c + 0.5) * gt.resolution_m), 2),
            round(float(gt.origin[1] + (r + 0.5) * gt.resolution_m), 2))


def _commit() -> str:
    """HEAD (short), with "+changes" when the tracked tree differs from it; outside a git
    checkout (a ``git archive`` snapshot, run so that others' uncommitted edits stay out),
    ``$AIKE_BENCH_COMMIT``, the commit the snapshot was made from."""
    if os.environ.get("AIKE_BENCH_COMMIT"):
        return os.environ["AIKE_BENCH_COMMIT"] + " (a git archive snapshot of it)"
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                "aike_agent", "pike_server", "shared", "benchmarks"],
                               cwd=REPO, capture_output=True, text=True).stdout.strip()
    except OSError:
        return "unknown"
    return (head or "unknown") + (" +changes" if dirty else "")


def _half(name: str) -> str:
    if name in DEV_BUILDINGS:
        return "dev"
    if name in HELD_OUT_BUILDINGS:
        return "held-out"
    return "unlisted"


def _ended(r: dict[str, Any]) -> str:
    """How the run ended: each distinct outcome and how many agents had it."""
    counts = collections.Counter(r["ended"].values())
    text = "; ".join(f"{n}x {what}" for what, n in counts.most_common())
    return text if r["finished"] else f"halted at the wall limit ({text})"


def _place_ends(r: dict[str, Any]) -> str:
    """How the explorations of places ended: ``2 max_steps, 1 done``."""
    return ", ".join(f"{n} {why}" for why, n in r["place_ends"]) or "none"


def _cell(text: str) -> str:
    return text.replace("|", "/").replace("\n", " ")


def plan_settings(args: argparse.Namespace) -> list[tuple[int, int | None]]:
    """(agents, step budget) of the plan runs: every agent count with the demo's budget, then
    the ``--fixed-agents`` counts with ``FIXED_STEPS``; the most agents first."""
    out: list[tuple[int, int | None]] = [(n, DEMO_STEPS) for n in sorted(args.agents,
                                                                            reverse=True)]
    out += [(n, FIXED_STEPS) for n in sorted(args.fixed_agents, reverse=True)]
    return out


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dev-seeds", type=_seeds, default=DEV_SEEDS)
    ap.add_argument("--held-out-seeds", type=_seeds, default=HELD_OUT_SEEDS)
    ap.add_argument("--plans", type=_names, default=PLANS, help="real plans (IPA names)")
    ap.add_argument("--plan-seeds", type=_seeds, default=(0,))
    ap.add_argument("--dock", type=_dock, action="append", default=[],
                    help="NAME=X,Y or NAME=hub: also run that plan from this dock (besides "
                    "the one picked as pike demo does)")
    ap.add_argument("--fixed-agents", type=_seeds, default=(3,),
                    help=f"agent counts that also run the plans with a fixed budget of "
                    f"{FIXED_STEPS} steps a place (instead of the demo's automatic one)")
    ap.add_argument("--agents", type=_seeds, default=(1, 2, 3))
    ap.add_argument("--wall-limit-s", type=float, default=720.0,
                    help="each fleet is halted after this much wall time")
    ap.add_argument("--jobs", type=int, default=1, help="explorations run at once (processes)")
    ap.add_argument("--out", default="docs/BUILDING_BENCH.md")
    ap.add_argument("--raw", help="where the runs' raw results go as JSON (default: --out with "
                    ".json)")
    ap.add_argument("--from-json", help="write the report from a saved JSON, running nothing")
    return ap


def main() -> None:
    args = _parser().parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text())
        Path(args.out).write_text(report(saved))
        print(f"wrote {args.out} from {args.from_json}")
        return
    docks = dict(args.dock)
    load0 = os.getloadavg()
    started = dt.datetime.now(dt.UTC)
    commit = _commit()
    office = [("office", n, s, None, args.wall_limit_s, DEMO_STEPS)
              for seeds in (args.dev_seeds, args.held_out_seeds) for n in args.agents
              for s in seeds]
    # the real plans first: the longest runs start first
    plan_jobs = [(p, n, s, dock, args.wall_limit_s, steps)
                 for n, steps in plan_settings(args)
                 for p in args.plans for dock in [None, *([docks[p]] if p in docks else [])]
                 for s in args.plan_seeds]
    jobs = plan_jobs + office
    t0 = time.perf_counter()
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(_run, jobs, chunksize=1)
    else:
        results = [_run(job) for job in jobs]
    total_wall = time.perf_counter() - t0
    load1 = os.getloadavg()

    def listed(items: tuple[Any, ...]) -> str:
        return ",".join(str(s) for s in items)

    command = (f"python benchmarks/bench_building.py --dev-seeds '{listed(args.dev_seeds)}' "
               f"--held-out-seeds '{listed(args.held_out_seeds)}' --plans "
               f"'{listed(args.plans)}' --plan-seeds {listed(args.plan_seeds)} "
               + "".join(f"--dock {k}={v if isinstance(v, str) else f'{v[0]:g},{v[1]:g}'} "
                         for k, v in args.dock)
               + f"--agents {listed(args.agents)} --fixed-agents '{listed(args.fixed_agents)}' "
               f"--wall-limit-s {args.wall_limit_s:g} "
               f"--jobs {args.jobs}")
    saved = {
        "command": command, "commit": commit, "started": f"{started:%Y-%m-%d %H:%M}",
        "machine": machine(), "load": [load0[0], load1[0]], "total_wall_s": total_wall,
        "wall_limit_s": args.wall_limit_s, "jobs": args.jobs,
        "dev_seeds": list(args.dev_seeds), "held_out_seeds": list(args.held_out_seeds),
        "agents": list(args.agents), "demo_steps": DEMO_STEPS,
        "runs": [dict(r, job=list(j)) for j, r in zip(jobs, results, strict=True)],
    }
    raw = Path(args.raw) if args.raw else Path(args.out).with_suffix(".json")
    raw.write_text(json.dumps(saved, indent=1, default=_jsonable) + "\n")
    Path(args.out).write_text(report(json.loads(raw.read_text())))
    print(f"wrote {args.out} and {raw}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) \
        else format(value, spec)


def _dock_text(r: dict[str, Any]) -> str:
    kind = ("picked" if r["dock_given"] is None
            else "hub" if r["dock_given"] == "hub" else "given")
    room = r.get("dock_room")
    where = "" if not room else (f"; in a true room of {room['area_m2']:.0f} m² with "
                                 f"{room['doorways']} doorways")
    return f"{r['dock'][0]:g},{r['dock'][1]:g} ({kind}{where})"


def report(saved: dict[str, Any]) -> str:
    """The markdown report of saved runs (``main``'s JSON)."""
    runs = saved["runs"]
    plan_runs = [r for r in runs if r["world"] != "office"]
    office_runs = [r for r in runs if r["world"] == "office"]
    load0, load1 = saved["load"]
    lines = [
        "# Building exploration: the office and real floor plans",
        "",
        f"Measured by `{saved['command']}` at commit {saved['commit']}, {saved['started']} UTC, "
        f"on: {saved['machine']} (a shared 2-core sandbox; load average {load0:.1f} at the "
        f"start, {load1:.1f} at the end; {saved['total_wall_s'] / 60:.0f} min in all). Written "
        "by `benchmarks/bench_building.py` (its docstring says how each figure is made), with "
        "the raw results beside this file (`BUILDING_BENCH.json`).",
        "",
        "Agents sharing one simulated world at full speed against a PIKE server on SQLite, "
        "as `pike demo --world NAME --agents N --speed max` runs them (realistic noise, the "
        "demo's defaults). Simulated time is the longest agent clock (real Pioneer time). "
        f"Each fleet is halted after {saved['wall_limit_s']:g} s of wall time if it has not "
        f"ended by itself; {saved['jobs']} run(s) at once, so wall times include sharing the "
        "CPU.",
        "",
    ]
    if plan_runs:
        lines += _plan_section(saved, plan_runs)
    if office_runs:
        lines += _office_section(saved, office_runs)
    measured = [r for r in runs if "pose_error" in r]
    if measured:
        lines += _pose_section(measured)
    if not measured:
        lines += [
            "## Not measured here",
            "",
            "- The pose error against the simulator's truth over a building run, and how far "
            "each place lies off in the merged map (issue 10 asks for both).",
            "",
        ]
    return "\n".join(lines)


def _pose_section(runs: list[dict[str, Any]]) -> list[str]:
    """Pose error and placement error per run, against issue 10's targets."""
    lines = [
        "## Pose error and placement in the merged map",
        "",
        f"Issue 10's targets: pose error p95 under {POSE_P95_TARGET_M:g} m over a building run, "
        f"no place placed more than {PLACEMENT_TARGET_M:g} m off. **Pose error**: every "
        f"{SAMPLE_PERIOD_S:g} s of wall time while the fleet runs, each agent's belief (its "
        "x, y in its current place's frame, `pose_in_place`) against the simulator's truth "
        "in that frame (the robot's true position less the frame's true origin); an agent in "
        "no place, creating one, or whose exploration has ended is not sampled; the figures "
        "pool every agent's samples. Sampled on wall time, a robot standing still (waiting, "
        "stuck) weighs with the wall time it stands there: the `standing still once` columns "
        "count an agent's run of identical samples (same place, belief and true position) "
        "once. A place's frame origin in the world is recorded by "
        "wrapping the agent's `_create_place` in the benchmark (observation only): the start "
        "place's is the dock (the first robot's start), a place made on crossing has its "
        "origin where its creator stood (its true position). **Placement**: each place's "
        "offset in the merged map (`GET /map`'s `places`, in its root place's frame) against "
        "its true one (its origin less the root's); the root is 0 by definition. Wall-clock "
        "sampling: runs differ with the threads' timing and the machine's load.",
        "",
        "| world | agents | seed | pose error median (m) | p95 (m) | max (m) | samples "
        "| standing still once: median / p95 (m), samples "
        "| places in the map (no truth) | worst placement error (m), place | targets met |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        pe, pl = r["pose_error"], r["placement"]
        met = [("p95" if pe["p95"] is not None and pe["p95"] < POSE_P95_TARGET_M else None),
               ("placement" if pl["max"] is not None and pl["max"] <= PLACEMENT_TARGET_M
                and not pl["no_truth"] else None)]
        said = " and ".join(m for m in met if m) or "neither"
        worst = "-" if pl["max"] is None else f"{pl['max']:.3f}, place {pl['worst_place']}"
        dd = r.get("pose_error_distinct")
        once = "-" if dd is None else (f"{_fmt(dd['median'])} / {_fmt(dd['p95'])}, "
                                       f"{dd['samples']}")
        lines.append(
            f"| {r['world']} | {r['agents']} | {r['seed']} | {_fmt(pe['median'])} | "
            f"{_fmt(pe['p95'])} | {_fmt(pe['max'])} | {pe['samples']} | {once} | "
            f"{pl['placed']} ({pl['no_truth']}) | {worst} | {said} |")
    lines += ["", "Each place's placement error (m), and the pose error p95 (m) of the samples "
              "taken in it (their number), by run:", ""]
    for r in runs:
        by = r["placement"]["by_place"]
        text = ", ".join(f"{k}: {v:.3f}" for k, v in by.items()) or "no map"
        poses = r.get("pose_error_by_place") or {}
        said = ", ".join(f"{k}: {_fmt(v['p95'])} ({v['samples']})" for k, v in poses.items())
        lines.append(f"- {r['world']}, {r['agents']} agent(s), seed {r['seed']}: placement "
                     f"(root place {r['placement']['root']}) {text}"
                     + (f"; pose error p95 by place {said}" if said else ""))
    lines.append("")
    return lines


def _plan_section(saved: dict[str, Any], plan_runs: list[dict[str, Any]]) -> list[str]:
    steps_of = {None: "auto"}
    lines = [
        "## Real floor plans (IPA room-segmentation maps)",
        "",
        "Ground truth as `benchmarks/bench_realmaps.py` reads it; the half (dev / held-out) "
        "is `bench_realmaps.DEV_BUILDINGS` / `HELD_OUT_BUILDINGS`. A room is reached when "
        f"the merged map shows at least {REACHED_FRACTION:.0%} of its cells free. Accuracy: "
        "the paper's metric over every true room (with the ring of wall cells around it), "
        "and over the reached rooms only (`-`: none reached). Gateways: registered on the "
        "server / linked (crossed, the place beyond known) / dropped: left unlinked, shown "
        "impassable in `GET /gateways` (an agent reported why it could not cross it or get to "
        "it; the others may still try it).",
        "",
        f"Step budget: `{steps_of.get(saved['demo_steps'], saved['demo_steps'])}` is `pike "
        "demo`'s (`DemoFleet.max_steps`; `auto`: the explorer's own, `max_steps=None`, a "
        "safety net growing with the place's free space); a number is a fixed budget a place "
        "(each place's exploration stops after that many steps), run to see what it costs. "
        "Dock: `picked` as `pike demo` picks it without `--start`; `given` by `--dock "
        "NAME=X,Y`; `hub` by `--dock NAME=hub`, the clearest point of the true room with the "
        "most doorways (the corridor or hall a fleet would be set down in; from the ground "
        "truth, no tuning); the true room the dock lies in, its area and doorways. Place "
        "explorations ended by: the explorer's stop reason for each place an agent mapped "
        "(`done`: nothing left to explore in it; `max_steps`: the step budget ran out; "
        "`stopped`: told to stop), recorded by wrapping the agent's `PlaceMapping._map_place` "
        "in the benchmark (observation only); an exploration still going when the wall "
        "limit's halt comes is not counted (nor uploaded: such a run may end with no map).",
        "",
        "| building (half) | agents | step budget | seed | dock | rooms reached (of true) "
        "| accuracy, all rooms | accuracy, rooms reached | coverage, all rooms | places "
        "| gateways registered / linked / dropped | place explorations ended by "
        "| how the run ended | simulated time (min) | wall time (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in plan_runs:
        steps = steps_of.get(r["max_steps"], str(r["max_steps"]))
        lines.append(
            f"| {r['world']} ({_half(r['world'])}) | {r['agents']} | {steps} | {r['seed']} | "
            f"{_dock_text(r)} | {r['reached']} of {r['rooms']} | {_fmt(r['accuracy_all'])} | "
            f"{_fmt(r['accuracy_reached'])} | {_fmt(r['coverage_all'])} | {r['places']} | "
            f"{r['gateways']} / {r['linked']} / {r['dropped']} | {_place_ends(r)} | "
            f"{_cell(_ended(r))} | {r['sim_min']:.1f} | {r['wall_s']:.0f} |")
    lines += ["", "The agents' most frequent warnings per run (count, message with its numbers "
              "as #):", ""]
    for r in plan_runs:
        steps = steps_of.get(r["max_steps"], str(r["max_steps"]))
        said = "; ".join(f"{c}x \"{_cell(m)}\"" for m, c in r["warnings"]) or "none"
        lines.append(f"- {r['world']}, {r['agents']} agent(s), step budget {steps}, "
                     f"{_dock_text(r).split(' (')[1].split(';')[0].rstrip(')')} dock, "
                     f"seed {r['seed']}: {said}")
    lines += ["", *_failures(plan_runs), ""]
    return lines


def _failures(plan_runs: list[dict[str, Any]]) -> list[str]:
    """Where it fails, counted from the runs."""
    n = len(plan_runs)
    share = [r["reached"] / r["rooms"] for r in plan_runs]
    best = max(range(n), key=lambda k: share[k])
    by_itself = [r for r in plan_runs if r["finished"]]
    one_place = [r for r in by_itself if r["places"] <= 1]
    no_gateway = [r for r in plan_runs if r["gateways"] == 0]
    cut: collections.Counter[str] = collections.Counter()
    total: collections.Counter[str] = collections.Counter()
    for r in plan_runs:
        key = "auto" if r["max_steps"] is None else str(r["max_steps"])
        for why, k in r["place_ends"]:
            total[key] += k
            if why == "max_steps":
                cut[key] += k
    registered = sum(r["gateways"] for r in plan_runs)
    linked = sum(r["linked"] for r in plan_runs)
    dropped = sum(r["dropped"] for r in plan_runs)
    three = [r for r in plan_runs if r["agents"] == 3]
    met = [r for r in three if r["reached"] >= 0.95 * r["rooms"]
           and r["accuracy_all"] >= 0.90]
    lines = [
        "## Where it fails",
        "",
        f"- **{'No real building is explored' if not met and share[best] < 0.5 else 'Rooms'}"
        f".** Issue 10's target for 3 agents (95 % of the "
        f"rooms, building accuracy 0.90) is met in {len(met)} of {len(three)} three-agent "
        f"runs. The most any run reached: {plan_runs[best]['reached']} of "
        f"{plan_runs[best]['rooms']} rooms ({plan_runs[best]['world']}, "
        f"{plan_runs[best]['agents']} agent(s)); the median share of rooms reached over the "
        f"{n} runs is {statistics.median(share):.0%}.",
        f"- **How runs ended.** {len(by_itself)} of {n} runs ended by themselves before the "
        f"wall limit (each agent's outcome in the table), {len(one_place)} of them with at most "
        f"one place mapped; {len(no_gateway)} runs registered no gateway at all. An agent ends "
        "`done` when no unexplored gateway is left that nobody holds and it has not failed at "
        "(`aike_agent/modes/explore.py`): a place whose exploration saw no doorway, and "
        "gateways every agent gave up on, leave it nothing to do.",
        "- **The step budget cuts places short.** Place explorations that ended at the step "
        "budget: " + "; ".join(f"{cut[k]} of {total[k]} with budget {k}" for k in sorted(total))
        + ". In a long corridor or hall the explorer then stops with the far side unseen, "
        "and the doorways there are never found.",
        f"- **Doorways are dropped.** Over all runs {registered} gateways were registered, "
        f"{linked} linked and {dropped} dropped (see the warnings above for why).",
    ]
    small = sorted({(r["world"], round(r["dock_room"]["area_m2"])) for r in plan_runs
                    if r["dock_given"] is None and r["dock_room"]
                    and r["dock_room"]["area_m2"] < SMALL_ROOM_M2})
    if small:
        lines.append(
            "- **The picked dock.** `pike demo` without `--start` takes the most central clear "
            "spot of the whole building (`World.open_spot`), which here lies in a room under "
            f"{SMALL_ROOM_M2:g} m² in " + ", ".join(f"{w} ({a} m²)" for w, a in small)
            + ": all the robots are set down in it.")
    return lines
    return lines


def _office_section(saved: dict[str, Any], office_runs: list[dict[str, Any]]) -> list[str]:
    lines = [
        "## The built-in office (a corridor and six rooms, seven places)",
        "",
        "Means over the runs, the range (lowest to highest) in brackets. `dev`: the seeds "
        "the agent's constants were tuned on; `held-out`: seeds never used for tuning "
        "(both named in `benchmarks/bench_building.py`; a run's seed is the first robot's, "
        "robot k has seed + k). The agents are set down together at one end of the "
        "corridor and know the dock's layout.",
        "",
        "| set (seeds) | agents | simulated time (min) | wall time (s) | places mapped "
        "(of 7) | gateways linked (of 6) | building accuracy | building coverage | "
        "accuracy over the mapped places | how it ended |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, seeds in (("dev", saved["dev_seeds"]), ("held-out", saved["held_out_seeds"])):
        for n in saved["agents"]:
            runs = [r for r in office_runs if r["agents"] == n and r["seed"] in seeds]
            if not runs:
                continue
            keys = ("sim_min", "wall_s", "places", "linked", "accuracy", "coverage",
                    "place_accuracy")
            m = {k: statistics.mean(r[k] for r in runs) for k in keys}
            sp = {k: (min(r[k] for r in runs), max(r[k] for r in runs)) for k in keys}
            ends = "; ".join(f"seed {r['seed']}: {_cell(_ended(r))}" for r in runs)
            lines.append(
                f"| {label} ({','.join(str(s) for s in seeds)}) | {n} | {m['sim_min']:.1f} | "
                f"{m['wall_s']:.1f} | "
                f"{m['places']:.1f} ({sp['places'][0]:.0f}-{sp['places'][1]:.0f}) | "
                f"{m['linked']:.1f} | "
                f"{m['accuracy']:.3f} ({sp['accuracy'][0]:.3f}-{sp['accuracy'][1]:.3f}) | "
                f"{m['coverage']:.3f} | {m['place_accuracy']:.3f} "
                f"({sp['place_accuracy'][0]:.3f}-{sp['place_accuracy'][1]:.3f}) | {ends} |"
            )
    lines.append("")
    return lines


if __name__ == "__main__":
    main()
