"""Knowing where the robot is (localisation): the pose kept against the place's map (a scan
matched near the belief, walls square to the axes), a belief gone wrong recovered by Monte
Carlo localisation (``aike_agent.localise``), a piece of a place matched against a map, and a
robot woken somewhere unknown found in the library.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from aike_agent.localise import Localiser
from aike_agent.mapping.local_grid import LOCAL_SIZE_M
from aike_agent.mapping.wall_odometry import (
    map_walls,
    shift_walls,
    slip_between,
    wall_coordinates,
)
from aike_agent.place_map import PlaceMapping, scan_cells, scan_map
from aike_agent.robot.base import (
    Robot,
    ScanRay,
    normalize_angle,
    scan_full_turn,
    turn_rays,
)
from aike_agent.session import Here
from shared.errors import PikeError
from shared.grid import OccupancyGrid
from shared.matching import Match, match

log = logging.getLogger(__name__)

#: How far a pose correction may reach, and how good a match it needs.
RELOCALISE_WINDOW_M = 0.6
RELOCALISE_MIN_SCORE = 0.5
RELOCALISE_HEADINGS_RAD = tuple(math.radians(d) for d in (-4, -3, -2, -1, 0, 1, 2, 3, 4))
HEADING_PRIOR_PER_RAD = 1.0
RELOCALISE_MIN_GAIN = 0.08
#: A wall seen this near to where the map has it is that wall (the belief is that far off).
MAP_WALL_M = 0.5
#: Robots set down together stand within this of the first one.
START_NEAR_M = 2.0
#: Recovering a belief gone wrong in a known place (Monte Carlo localisation against its map):
#: the prior's spread about the belief, the particles, and the spread an answer may have.
RECOVER_SIGMA_M = 0.8
RECOVER_SIGMA_RAD = math.radians(10.0)
RECOVER_PARTICLES = 1500
RECOVER_MAX_STD_M = 0.15
#: How far around another robot's reported position a path keeps off (the robot's centre:
#: both bodies' radii, a little more), and within which of it an echo is that robot's.
OTHER_ROBOT_M = 0.55
#: A library match within this of the best one, in another place, makes that place a
#: look-alike: the match alone does not say which of them the robot is in.
LOCALISE_MARGIN = 0.08
#: So does one scoring at least this share of the best: a score is a share of agreement, and
#: where the best fits poorly (the robot's map reaching through a doorway, a place mapped
#: poorly) a place a little lower, though further than the margin, is no less likely. The
#: share is the wider rule wherever the best scores over LOCALISE_MARGIN / (1 - share).
#: Chosen on the development set of benchmarks/bench_navigation.py (its one wrong sure
#: answer: 0.247 against 0.334, a share of 0.74; its right sure answers held the next place
#: to at most 0.48 of theirs): between the two.
LOCALISE_SHARE = 0.6


def look_alike_floor(best: float) -> float:
    """The library match score at or above which a place is a look-alike of the best one's
    (``best``): ``LOCALISE_MARGIN`` below it, or ``LOCALISE_SHARE`` of it, whichever is lower."""
    return min(best - LOCALISE_MARGIN, LOCALISE_SHARE * best)


class Localising(PlaceMapping):
    """Where the robot is, in a place's frame."""

    def _others_here(self) -> list[tuple[float, float]]:
        """Where the other agents in the current place report they stand (its frame); none
        when that cannot be learnt (said in the log: not knowing is not "nobody there")."""
        assert self.here is not None
        try:
            others = self.client.positions(self.here.place_id)
        except PikeError as exc:
            log.warning("%s: where the other robots stand is not known: %s", self.name, exc)
            return []
        return [(float(a["x"]), float(a["y"])) for a in others if a["agent_id"] != self.agent_id]

    def _scan_of_walls(self) -> list[ScanRay]:
        """A full-turn scan with the echoes off other robots taken out (within
        ``OTHER_ROBOT_M`` of where they report they stand): a robot is not a wall, and one
        standing by a corridor's wall reads as a door's jamb to the wall odometry and the
        matcher, which then shift the belief along the corridor."""
        assert self.here is not None
        rays = scan_full_turn(self.robot)
        hx, hy = self.here.home_odom
        others = [(x + hx, y + hy) for x, y in self._others_here()]  # odometry frame
        if not others:
            return rays

        def off_a_robot(r: ScanRay) -> bool:
            if r.range_m is None:
                return False
            ex = r.x + r.range_m * math.cos(r.bearing)
            ey = r.y + r.range_m * math.sin(r.bearing)
            return any(math.hypot(ex - ox, ey - oy) < OTHER_ROBOT_M for ox, oy in others)

        return [r for r in rays if not off_a_robot(r)]

    def relocalise(self, grid: OccupancyGrid, window_m: float = RELOCALISE_WINDOW_M) -> float:
        """A full-turn scan here (less the echoes off other robots), matched against the
        place map near the believed pose and over small heading errors; a good match corrects
        the robot's dead reckoning (position and heading). Returns the match score."""
        assert self.here is not None
        rays = self._scan_of_walls()
        # the walls square to the axes first: where the scan sees them against where the map
        # has them (no ambiguity along a room; along a corridor only near its ends)
        x, y, _ = self.pose_in_place()
        hx, hy = self.here.home_odom
        seen = shift_walls(wall_coordinates(rays), hx, hy)
        slip = slip_between(map_walls(grid, x, y), seen, (0.0, 0.0), same_wall_m=MAP_WALL_M)
        if slip is not None:
            self.robot.correct(-slip.dx, -slip.dy)
            rays = turn_rays(rays, 0.0, 0.0, 0.0, -slip.dx, -slip.dy)
        fix = scan_correction(self.robot, rays, grid, self.here.home_odom, window_m)
        if fix.accepted:
            self.robot.correct(fix.dx, fix.dy, fix.dtheta)
        return fix.score

    def recover(self) -> bool:
        """The belief in the current place has gone wrong (a way through known places failed):
        Monte Carlo localisation (``aike_agent.localise``) against the place's map, from a wide
        prior about the belief, with a full-turn scan. Acts only on a confident, compact
        answer; True when the pose was corrected."""
        assert self.here is not None
        pid = self.here.place_id
        try:
            grid = self.client.map(pid).grid
        except PikeError as exc:
            log.info("%s: no map of place %d to recover in: %s", self.name, pid, exc)
            return False
        loc = Localiser({pid: grid}, seed=self.seed, n_track=RECOVER_PARTICLES)
        x, y, th = self.pose_in_place()
        loc.start_at(pid, x, y, th, RECOVER_SIGMA_M, RECOVER_SIGMA_RAD, odom=self.robot.odometry())
        est = loc.update(self._scan_of_walls(), self.robot.odometry())
        if est.ambiguous or est.std_xy_m > RECOVER_MAX_STD_M:
            log.info("%s: recovery in place %d not sure (confidence %.2f, spread %.2f m)",
                     self.name, pid, est.confidence, est.std_xy_m)
            return False
        x, y, th = self.pose_in_place()
        dx, dy, dth = est.x - x, est.y - y, normalize_angle(est.theta - th)
        self.robot.correct(dx, dy, dth)
        log.info("%s: pose recovered in place %d: moved %.2f m, turned %.1f deg", self.name,
                 pid, math.hypot(dx, dy), math.degrees(dth))
        self.events.append({"recovered": pid, "shift_m": math.hypot(dx, dy)})
        return True

    def _match_here(
        self, place: OccupancyGrid, steps: int, near: tuple[float, float] | None = None
    ) -> tuple[Match, tuple[float, float]]:
        """Map a little around the robot and match it against ``place``. Returns the match
        and the odometry point that is the partial map's origin (place point = partial
        point + (dx, dy), so that point lies at (dx, dy) in the place's frame). With ``near``:
        the robot is known to have started within ``START_NEAR_M`` of that place point."""
        probe = Here(-1, self._odom_xy())
        partial = self._map_place(probe, max_steps=steps)
        # the robot stands in the place's free space (not in a wall, nor where nobody saw)
        o = self.robot.odometry()
        here = (o.x - probe.home_odom[0], o.y - probe.home_odom[1])
        prior: dict[str, Any] = (
            {} if near is None else {"near": near, "window_m": START_NEAR_M, "prior_per_m": 0.02}
        )
        return match(partial.raw_place_frame, place, free_at=here, **prior), probe.home_odom

    def localise(
        self, places: dict[int, dict[str, Any]], among: set[int] | None = None
    ) -> Whereabouts:
        """Map the place around and match it against every place in the library (or only
        those ``among``). Places that fit about as well as the best (within
        ``look_alike_floor``) are look-alikes: all are kept as candidates, and the answer is
        sure only when there is one."""
        probe = Here(-1, self._odom_xy())
        # the whole place: a corner of a room, or a stretch of a corridor, is too alike to
        # others to tell where one is
        partial = self._map_place(probe).raw_place_frame
        # where the robot started mapping (the partial map's origin) lies in the place's
        # free space; where it ends may lie past a doorway, in another place
        stands = (0.0, 0.0)
        fits: list[tuple[float, int, float, float]] = []
        for pid in places:
            if among is not None and pid not in among:
                continue
            try:
                stored = self.client.map(pid)
            except PikeError:
                continue
            m = match(partial, stored.grid, rotations=False, free_at=stands)
            if math.isfinite(m.score):
                fits.append((m.score, pid, m.dx, m.dy))
        if not fits:
            raise ValueError("the library holds no maps to localise in")
        fits.sort(reverse=True)
        score, pid = fits[0][:2]
        hx, hy = probe.home_odom
        candidates = tuple(
            Here(p, (hx - mx, hy - my)) for s, p, mx, my in fits if s >= look_alike_floor(score)
        )
        log.info("%s: library match %s", self.name,
                 ", ".join(f"{p}:{s:.3f}" for s, p, _, _ in fits))
        self.events.append(
            {"localised": pid, "score": score, "candidates": [c.place_id for c in candidates]}
        )
        return Whereabouts(candidates)


@dataclass(frozen=True)
class Whereabouts:
    """A library match: the best fit's place and frame, then every other place that fits
    about as well (with where its frame would lie)."""

    candidates: tuple[Here, ...]

    @property
    def here(self) -> Here:
        return self.candidates[0]

    @property
    def sure(self) -> bool:
        return len(self.candidates) == 1


@dataclass(frozen=True)
class Correction:
    """How far a scan says the belief is off, and whether that is worth acting on."""

    score: float
    dx: float
    dy: float
    dtheta: float
    accepted: bool


def scan_correction(
    robot: Robot,
    rays: list[ScanRay],
    grid: OccupancyGrid,
    frame_origin: tuple[float, float],
    window_m: float,
) -> Correction:
    """Match one full-turn scan (odometry frame) against ``grid`` (whose frame lies at
    ``frame_origin`` in odometry) over small heading errors and translations within
    ``window_m``. Accepted only for a clearly better fit than staying put: in a corridor or
    near a doorway that shows the next place, a shifted fit can look as good as the true one."""
    o = robot.odometry()
    res = grid.resolution_m
    half = scan_cells(res) * res / 2
    cx, cy = round(o.x / res) * res, round(o.y / res) * res
    hx, hy = frame_origin
    # the part of the map that can overlap: keeps each correlation small
    reach = LOCAL_SIZE_M / 2 + window_m + 0.5
    r0, c0 = grid.world_to_cell(o.x - hx - reach, o.y - hy - reach)
    r1, c1 = grid.world_to_cell(o.x - hx + reach, o.y - hy + reach)
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1 + 1, grid.rows), min(c1 + 1, grid.cols)
    if r1 <= r0 or c1 <= c0:
        return Correction(-math.inf, 0.0, 0.0, 0.0, False)
    area = OccupancyGrid(
        grid.data[r0:r1, c0:c1], res, (grid.origin[0] + c0 * res, grid.origin[1] + r0 * res)
    )
    best = Correction(-math.inf, 0.0, 0.0, 0.0, False)
    stay_score = -math.inf
    for dth in RELOCALISE_HEADINGS_RAD:
        turned = turn_rays(rays, o.x, o.y, dth)
        partial = scan_map(turned, (o.x, o.y), (cx - half, cy - half), res, frame_origin)
        m = match(partial, area, rotations=False, near=(0.0, 0.0), window_m=window_m)
        score = m.score - HEADING_PRIOR_PER_RAD * abs(dth)
        if score > best.score:
            best = Correction(score, m.dx, m.dy, dth, False)
        if dth == 0.0:
            stay = match(partial, area, rotations=False, near=(0.0, 0.0), window_m=res / 2)
            stay_score = stay.score
    accepted = best.score >= RELOCALISE_MIN_SCORE and best.score - stay_score >= RELOCALISE_MIN_GAIN
    return Correction(best.score, best.dx, best.dy, best.dtheta, accepted)

