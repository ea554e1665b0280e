"""Exploring one place (paper Figure 6): scan, map, decide, move, until the place is done.

The explorer owns the place map, drives a ``Robot`` through a ``Strategy`` and records a trace.
It is free of I/O: the CLI, the benchmarks and the fleet agent all run it the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from aike_agent.mapping.cleanup import clean_map, crop_known
from aike_agent.mapping.critical_points import building_gateways
from aike_agent.mapping.direction import STEP_M, Direction
from aike_agent.mapping.gateways import (
    PASSAGE_M,
    UNSEEN_CONFIDENCE,
    Gateway,
    find_gateways,
    gateway_mask,
    narrow_mask,
    pinches,
    place_gateways,
    separating,
)
from aike_agent.mapping.local_grid import apply_scan
from aike_agent.mapping.planning import free_space, home_region, waypoints
from aike_agent.mapping.wall_odometry import shift_walls, slip_between, wall_coordinates
from aike_agent.robot.base import (
    Pose,
    Robot,
    ScanRay,
    normalize_angle,
    scan_full_turn,
    turn_rays,
)
from aike_agent.robot.corrected import CorrectedRobot
from aike_agent.strategies.base import Context, Move, Path, Rescan, Strategy
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

PLACE_MAP_M = 40.0
RESOLUTION_M = 0.1
VIEW_MARGIN_CELLS = 12
BACK_OFF_M = 0.1


@dataclass
class StepRecord:
    """The state after one step (a move and a full-turn scan)."""

    step: int
    x: float
    y: float
    theta: float
    true_x: float | None
    true_y: float | None
    accuracy: float | None
    coverage: float | None
    sim_time_s: float
    action: str
    distance_m: float = 0.0  # driven since the start of the place


@dataclass
class ExplorationResult:
    """A finished exploration of one place."""

    grid: OccupancyGrid  # cleaned, cropped, robot frame (origin = start pose)
    raw: OccupancyGrid  # the place map as mapped, uncropped
    path: np.ndarray  # (N, 2) believed positions at each scan
    steps: int
    distance_m: float
    sim_time_s: float
    gateways: list[Gateway]
    trace: list[StepRecord] = field(default_factory=list)
    stop_reason: str = "done"
    home: tuple[float, float] = (0.0, 0.0)  # odometry where the mapping began


class Snapshots:
    """The place map after each step, kept compact (the known box, one byte a cell: long runs
    on large places would otherwise hold hundreds of full maps); read back as full maps."""

    def __init__(self) -> None:
        self._items: list[tuple[tuple[int, int], tuple[int, int], np.ndarray]] = []

    def append(self, data: np.ndarray) -> None:
        """Keep a copy of ``data`` (cells 0, 0.5, 1)."""
        pts = np.argwhere(data != UNKNOWN)
        if len(pts) == 0:
            r0 = c0 = 0
            box = np.zeros((0, 0), dtype=np.uint8)
        else:
            (r0, c0), (r1, c1) = pts.min(axis=0), pts.max(axis=0) + 1
            box = np.rint(data[r0:r1, c0:c1] * 2).astype(np.uint8)
        self._items.append((data.shape, (int(r0), int(c0)), box))

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: int) -> np.ndarray:
        shape, (r0, c0), box = self._items[i]
        out = np.full(shape, UNKNOWN, dtype=np.float32)
        out[r0 : r0 + box.shape[0], c0 : c0 + box.shape[1]] = box.astype(np.float32) / 2
        return out

    def __iter__(self) -> Iterator[np.ndarray]:
        return (self[i] for i in range(len(self)))


#: Scores a place map's cells (on the explorer's lattice): returns (accuracy, coverage).
ScoreFn = Callable[[np.ndarray], tuple[float, float]]


#: The automatic step budget (``max_steps=None``): a base, plus steps per m² of free space
#: mapped, up to a cap; it only stops a run that would not end. At 2 steps a m² it stopped
#: halls and L shapes of the development set with much of them unknown: lab_f_scan#39
#: (114 m²) needed 589 steps to end, lab_f_scan#37 (34 m²) 210 (bench_realmaps.py
#: --max-steps 600, 2026-12-16).
AUTO_BASE_STEPS = 100
AUTO_STEPS_PER_M2 = 5.0
AUTO_MAX_STEPS = 1500

#: A gateway or narrow passage this near the start holds the robot's own place (it started
#: in a corridor narrower than a door, or in a doorway): it does not bound the place.
HOME_CLEAR_M = 0.3

#: Issue 9: before a place is done, each gateway with nothing seen behind it (a doorway the
#: sonar passed at an angle, or a stretch of wall whose echoes it missed: the sliding local
#: grid maps a wall only from scans near it) is looked at with one more scan from LOOK_M in
#: front of it, inside the place: near enough that the 2 m local grid reaches past the line
#: to where its far side is read (0.4 m); at most MAX_LOOKS looks, none within LOOKED_M of
#: another.
LOOK_M = 0.45
MAX_LOOKS = 12
LOOKED_M = 0.5

#: How much of a heading error one move shows is corrected at once (one move's estimate is
#: noisy; the error it tracks builds up slowly).
HEADING_GAIN = 0.5


def _place_cells(view: OccupancyGrid, blocked: np.ndarray, home: tuple[float, float]) -> int:
    """Free cells connected to ``home`` without crossing ``blocked``: the place's mapped area
    (space seen through a doorway does not grow the budget)."""
    return int(home_region((view.data == FREE) & ~blocked, view, home).sum())


def _holding(mask: np.ndarray, view: OccupancyGrid, home: tuple[float, float]) -> np.ndarray:
    """The 8-connected components of ``mask`` within HOME_CLEAR_M of ``home``."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return np.zeros_like(mask)
    r, c = view.world_to_cell(*home)
    k = int(math.ceil(HOME_CLEAR_M / view.resolution_m))
    near = labels[max(r - k, 0) : r + k + 1, max(c - k, 0) : c + k + 1]
    ids = np.unique(near[near > 0])
    return np.isin(labels, ids)


class Explorer:
    """Runs a strategy on a robot until the place is mapped or the step budget is spent."""

    def __init__(
        self,
        robot: Robot,
        strategy: Strategy,
        max_steps: int | None = 150,
        seed: int = 0,
        score: ScoreFn | None = None,
        truth_pose: Callable[[], Pose] | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        wall_odometry: bool = True,
        closed: list[tuple[float, float, float, float]] | None = None,
    ) -> None:
        # wall odometry corrects the belief as the robot goes: it needs a correctable robot
        if wall_odometry and not isinstance(robot, CorrectedRobot):
            robot = CorrectedRobot(robot)
        self.robot = robot
        self.wall_odometry = wall_odometry
        #: Segments (x0, y0, x1, y1; odometry frame) the robot treats as walls: the doorway
        #: it came in by, which leads to a place already mapped.
        self.closed = list(closed or [])
        self._walls: tuple[list[float | None], tuple[float, float]] | None = None
        self.strategy = strategy
        self.max_steps = max_steps
        self.rng = np.random.default_rng(seed)
        self.score = score
        self.truth_pose = truth_pose
        self.on_step = on_step
        self.should_stop = should_stop
        n = int(round(PLACE_MAP_M / RESOLUTION_M))
        # the place map is centred where the robot stands (on the odometry frame's lattice)
        here = robot.odometry()
        cx = round(here.x / RESOLUTION_M) * RESOLUTION_M
        cy = round(here.y / RESOLUTION_M) * RESOLUTION_M
        origin = (cx - PLACE_MAP_M / 2, cy - PLACE_MAP_M / 2)
        self.grid = OccupancyGrid.unknown(n, n, RESOLUTION_M, origin)
        self.snapshots = Snapshots()
        self._distance = 0.0

    def budget(self, place_cells: int | None = None) -> int:
        """The step budget: ``max_steps`` when given, else a safety net that grows with the
        place's free area mapped so far (``place_cells`` cells; a 10 x 10 m room: about
        600 steps)."""
        if self.max_steps is not None:
            return self.max_steps
        if place_cells is None:
            place_cells = int((self.grid.data == FREE).sum())
        free_m2 = place_cells * self.grid.resolution_m**2
        return int(min(AUTO_MAX_STEPS, AUTO_BASE_STEPS + AUTO_STEPS_PER_M2 * free_m2))

    @staticmethod
    def lattice() -> tuple[float, tuple[float, float], tuple[int, int]]:
        """(resolution, origin, shape) of every explorer's place map, for scoring."""
        n = int(round(PLACE_MAP_M / RESOLUTION_M))
        return RESOLUTION_M, (-PLACE_MAP_M / 2, -PLACE_MAP_M / 2), (n, n)

    # --- the loop ------------------------------------------------------------------------
    def run(self) -> ExplorationResult:
        """Explore until the strategy says done, the budget is spent or ``should_stop``."""
        self.strategy.reset()
        trace: list[StepRecord] = []
        path: list[tuple[float, float]] = []
        visited: list[tuple[float, float]] = []
        unreached: list[tuple[float, float]] = []
        previous: Direction | None = None
        steps = 0
        reason = "done"
        self._map_here()
        pose = self.robot.odometry()
        home = (pose.x, pose.y)
        visited.append((pose.x, pose.y))
        path.append((pose.x, pose.y))
        trace.append(self._record(0, "start"))
        while True:
            if self.should_stop is not None and self.should_stop():
                reason = "stopped"
                break
            pose = self.robot.odometry()
            # decide on the known part of the place map (plus a margin): the work per step
            # then grows with the place, not with the map's allocation
            view = crop_known(self.grid, margin=VIEW_MARGIN_CELLS)
            blocked, gates = self.keep_out(view, home)
            if steps >= self.budget(_place_cells(view, blocked, home)):
                reason = "max_steps"
                break
            ctx = Context(
                view,
                pose.x,
                pose.y,
                previous,
                blocked,
                visited=visited,
                home=home,
                trail=path,
                rng=self.rng,
                gates=gates,
                unreached=unreached,
            )
            action = self.strategy.next_action(ctx)
            if action is None:
                break
            if isinstance(action, Rescan):
                self._map_here()
                continue
            if isinstance(action, Move):
                d = action.direction
                dr, dc = d.value
                self._drive_to(pose.x + dc * STEP_M, pose.y + dr * STEP_M)
                previous = d
                label = d.name.lower()
            elif isinstance(action, Path):
                for wx, wy in action.waypoints:
                    if not self._drive_to(wx, wy):
                        unreached.append(action.waypoints[-1])
                        break
                # the goal counts as tried even when a stall stopped the robot short of it
                visited.append(action.waypoints[-1])
                previous = None
                label = "frontier"
            steps += 1
            self._map_here()
            pose = self.robot.odometry()
            visited.append((pose.x, pose.y))
            path.append((pose.x, pose.y))
            trace.append(self._record(steps, label))
        final = None
        if reason == "done" and not self.strategy.paper_gateways:
            steps, final = self._look_at_doubtful(home, steps, path, trace)
        if final is None:
            cleaned = crop_known(clean_map(self.grid))
            # the paper's rule reads a gap's sides at its probe alone, as it was measured
            passage = 0.0 if self.strategy.paper_gateways else PASSAGE_M
            gateways = place_gateways(
                cleaned, self._final_gateways(cleaned), home, passage_m=passage
            )
        else:
            cleaned, gateways = final
        return ExplorationResult(
            grid=cleaned,
            raw=self.grid,
            path=np.array(path),
            steps=steps,
            distance_m=self._distance,
            sim_time_s=self.robot.clock_s,
            gateways=gateways,
            trace=trace,
            stop_reason=reason,
            home=home,
        )

    # --- pieces --------------------------------------------------------------------------
    def _look_at_doubtful(
        self,
        home: tuple[float, float],
        steps: int,
        path: list[tuple[float, float]],
        trace: list[StepRecord],
    ) -> tuple[int, tuple[OccupancyGrid, list[Gateway]] | None]:
        """Look at each doubtful gateway of the finished place (nothing seen behind it) with
        one more scan from ``LOOK_M`` in front of it: a wall whose echoes were missed is
        mapped and the gap closes; a doorway is seen through. Returns the steps taken in all
        (each look is one, within the budget) and, when it ended with none doubtful left,
        the cleaned map and gateways that showed it (the place's final ones)."""
        looked: list[tuple[float, float]] = []
        for _ in range(MAX_LOOKS):
            if self.should_stop is not None and self.should_stop():
                break
            if steps >= self.budget():
                break
            cleaned = crop_known(clean_map(self.grid))
            gateways = place_gateways(cleaned, self._final_gateways(cleaned), home)
            doubtful = [
                g
                for g in gateways
                if g.confidence <= UNSEEN_CONFIDENCE
                and all(math.hypot(g.x - x, g.y - y) > LOOKED_M for x, y in looked)
            ]
            if not doubtful:
                return steps, (cleaned, gateways)
            pose = self.robot.odometry()
            g = min(doubtful, key=lambda g: math.hypot(g.x - pose.x, g.y - pose.y))
            looked.append((g.x, g.y))
            spot = (g.x - LOOK_M * math.cos(g.direction), g.y - LOOK_M * math.sin(g.direction))
            way = waypoints(
                cleaned,
                free_space(cleaned, gateway_mask(cleaned, gateways)),
                (pose.x, pose.y),
                spot,
            )
            if way is None:
                continue
            for wx, wy in way:
                if not self._drive_to(wx, wy):
                    break
            steps += 1
            self._map_here()
            pose = self.robot.odometry()
            path.append((pose.x, pose.y))
            trace.append(self._record(steps, "look"))
        return steps, None

    def _map_here(self) -> None:
        """A full turn in place (alternating direction, so the turn error cancels) and one
        MapPlace mapping pass with it."""
        rays = scan_full_turn(self.robot)
        if self.wall_odometry:
            rays = self._track(rays)
        pose = self.robot.odometry()
        apply_scan(
            self.grid, pose.x, pose.y, rays, self.strategy.local_grid_m, self.strategy.wall_within_m
        )

    def _track(self, rays: list[ScanRay]) -> list[ScanRay]:
        """Wall odometry: correct the belief by the slip the walls show since the last scan,
        and return the scan under the corrected belief."""
        assert isinstance(self.robot, CorrectedRobot)
        walls = wall_coordinates(rays)
        pose = self.robot.odometry()
        if self._walls is not None:
            before, (bx, by) = self._walls
            slip = slip_between(before, walls, (pose.x - bx, pose.y - by))
            if slip is not None:
                dth = -HEADING_GAIN * slip.dtheta if slip.dtheta is not None else 0.0
                self.robot.correct(-slip.dx, -slip.dy, dth)
                rays = turn_rays(rays, 0.0, 0.0, 0.0, -slip.dx, -slip.dy)
                walls = shift_walls(walls, slip.dx, slip.dy)
                pose = self.robot.odometry()
        self._walls = (walls, (pose.x, pose.y))
        return rays

    def _gateways(self, cleaned: OccupancyGrid) -> list[Gateway]:
        """The gateways of a cleaned map under the strategy's rule."""
        if self.strategy.paper_gateways:  # section 4.3: gaps of free cells, each one a gateway
            return find_gateways(
                cleaned,
                max_width_m=self.strategy.gateway_max_m,
                max_unknown_share=0.0,
                stepped=self.strategy.stepped_jambs,
            )
        found = find_gateways(cleaned, max_width_m=self.strategy.gateway_max_m)
        # only where the free space narrows: a corridor's cross-section bounds no place
        return pinches(cleaned, separating(cleaned, found))

    def _final_gateways(self, cleaned: OccupancyGrid) -> list[Gateway]:
        """The openings of the finished place map: the paper's gaps under its rule; else
        (issue 9) every opening where the free space narrows, found on its skeleton."""
        if self.strategy.paper_gateways:
            return self._gateways(cleaned)
        return building_gateways(cleaned, self.strategy.gateway_max_m)

    def keep_out(
        self, view: OccupancyGrid, home: tuple[float, float]
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The gateways and narrow passages found so far, and the doorways closed from the
        start: the robot stays inside its place. Also the gateway cells it may look through
        (None under the paper's rule). A passage the robot started in is its place, not a way
        out of it: it is not blocked."""
        cleaned = clean_map(view)
        pinch = not self.strategy.paper_gateways
        gates = gateway_mask(view, self._gateways(cleaned)) | narrow_mask(cleaned, pinch=pinch)
        gates &= ~_holding(gates, view, home)
        mask = gates.copy()
        res = view.resolution_m
        for x0, y0, x1, y1 in self.closed:
            n = int(math.ceil(math.hypot(x1 - x0, y1 - y0) / (res / 2))) + 1
            for t in np.linspace(0.0, 1.0, n):
                r, c = view.world_to_cell(x0 + (x1 - x0) * t, y0 + (y1 - y0) * t)
                mask[max(r - 1, 0) : r + 1, max(c - 1, 0) : c + 1] = True
        return mask, None if self.strategy.paper_gateways else gates

    def _drive_to(self, tx: float, ty: float) -> bool:
        """Turn toward (tx, ty) and drive there by odometry. On a stall the obstacle the body
        ran into is marked in the map, the robot backs off a little, and this returns False."""
        pose = self.robot.odometry()
        dist = math.hypot(tx - pose.x, ty - pose.y)
        if dist < 1e-3:
            return True
        turn = normalize_angle(math.atan2(ty - pose.y, tx - pose.x) - pose.theta)
        if abs(turn) > 1e-4:
            self.robot.rotate(turn)
        res = self.robot.move(dist)
        self._distance += abs(res.distance_m)
        if not res.stalled:
            return True
        pose = self.robot.odometry()
        ahead = self.robot.radius_m + self.grid.resolution_m / 2
        r, c = self.grid.world_to_cell(
            pose.x + math.cos(pose.theta) * ahead, pose.y + math.sin(pose.theta) * ahead
        )
        if self.grid.in_bounds(r, c):
            self.grid.data[r, c] = OCCUPIED
        back = self.robot.move(-BACK_OFF_M)
        self._distance += abs(back.distance_m)
        return False

    def _record(self, step: int, action: str) -> StepRecord:
        pose = self.robot.odometry()
        acc = cov = None
        if self.score is not None:
            acc, cov = self.score(self.grid.data)
        tx = ty = None
        if self.truth_pose is not None:
            t = self.truth_pose()
            tx, ty = t.x, t.y
        self.snapshots.append(self.grid.data)
        rec = StepRecord(
            step,
            pose.x,
            pose.y,
            pose.theta,
            tx,
            ty,
            acc,
            cov,
            self.robot.clock_s,
            action,
            round(self._distance, 3),
        )
        if self.on_step is not None:
            self.on_step(rec)
        return rec
