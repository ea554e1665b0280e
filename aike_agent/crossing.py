"""Crossing doorways: a reserved gateway approached from the side the robot can reach, the
opening felt along its wall (``aike_agent.doorway``), driven through with a careful driver's
sideways tries at a jamb, and backed out of before the reservation is given back; routes of
linked gateways crossed one by one; driving planned paths through a known place around the
other robots.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from aike_agent.doorway import (
    FEEL_MAX_SLIP_M,
    FEEL_REACH_M,
    feel_openings,
    feel_run,
    side_sonar,
)
from aike_agent.mapping.planning import (
    CLEARANCE_M,
    anchor_cell,
    free_space,
    reachable,
    waypoints,
)
from aike_agent.place_graph import sides
from aike_agent.pose import OTHER_ROBOT_M, RELOCALISE_WINDOW_M, Localising
from aike_agent.robot.base import normalize_angle
from aike_agent.session import Here
from shared.doorways import beside
from shared.errors import (
    GatewayBusy,
    PikeError,
)
from shared.grid import FREE, OCCUPIED, OccupancyGrid

log = logging.getLogger(__name__)

#: A doorway shut while a place is mapped is shut this far past its jambs.
CLOSED_DOOR_MARGIN_M = 0.3
#: How far before and beyond a doorway's centre the crossing starts and ends.
APPROACH_M = 0.6
BEYOND_M = 0.7
#: Before a leg longer than this the pose is corrected first.
RELOCALISE_EVERY_M = 1.5
#: Sideways offsets tried, in turn, when a doorway's jamb is in the way.
CROSSING_OFFSETS_M = (0.0, 0.12, -0.12, 0.24, -0.24, 0.36, -0.36)
DRIVE_ATTEMPTS = 20
#: How long an agent refused a doorway's reservation (another agent holds it, or a doorway
#: beside it) waits before it asks again, or chooses again.
RESERVE_WAIT_S = 0.3
#: Stalls on one leg before planning around the other robots, and how often to do that.
STALLS_BEFORE_DETOUR = 4
DETOURS = 2
#: A planned path keeps the robot's centre this far off the wall line of every doorway of
#: the place but the one it crosses holding its reservation, and this far past each jamb: a
#: robot that stands in a doorway it does not hold may meet one crossing it (a detour round
#: another robot drew paths through a doorway's recess). The doorway's half wall (0.1 m), a
#: robot's radius (0.25 m) and the belief's error across a wall after a relocalisation.
DOORWAY_KEEP_OFF_M = 0.45
DOORWAY_KEEP_ALONG_M = 0.15
#: Standing in a doorway, the robot's side sonars read its jambs: a new gateway whose two
#: sides, read from its wall line, lie farther apart than ``JAMB_RATIO`` times its width and
#: ``JAMB_SLACK_M`` is no doorway but a gap in the sonar map in open floor (between a wall
#: and another robot mapped as an obstacle, say), and is not crossed. The slack: the
#: reading's 1 % + 1 cm noise and the mapped width's error of a cell or two either side; the
#: ratio: a sonar map narrows a gap by its cone's spread at each jamb, more for a wide opening
#: seen from afar. Open floor reads metres apart (the room beyond the false gap).
JAMB_SLACK_M = 0.5
JAMB_RATIO = 1.5
#: Where, along the crossing and around the wall line, the side sonars are read (three
#: readings a side: a sonar misses an echo now and then).
JAMB_READS_M = (-0.08, 0.0, 0.08)

#: Feeling for a new doorway that has a surer one beside it in its wall (``shared.doorways``;
#: surer: crossed already, or its detector more confident), the run along the wall also reads
#: where that one must be if the opening felt is this one, past its jambs by ``BESIDE_READ_M``
#: (the sonar cone's half width on the wall and a reading or two). No opening within
#: ``BESIDE_FELT_M`` of it (the two gateways' mapped error), and the opening felt is as likely
#: the surer one's, reached with the belief off by their spacing (the look-alike doorway): the
#: new doorway is not crossed.
BESIDE_READ_M = 0.35
BESIDE_FELT_M = 0.5


#: Before it drives into a doorway whose opening it has just felt along the wall, square
#: before it, the robot looks ahead with its front sonars (those within ``AHEAD_RAD`` of
#: straight ahead): an echo nearer than the doorway's wall line and ``CLEAR_PAST_M`` past it
#: is then something standing in the opening (another robot: one lost by a door's spacing
#: along a corridor crosses the look-alike door while believing it at its own). The robot
#: waits for it to clear (``CLEAR_LOOKS`` looks, ``CLEAR_WAIT_S`` apart), whatever its belief
#: says. Without a felt opening, and with no other agent reporting itself by the doorway, an
#: echo ahead is most often the wall of a gap the sonar map only showed (false gateways in
#: room walls), or a jamb (the belief off across the doorway): one look, and the robot tries
#: a little aside instead of driving into it; after every offset, "blocked" (a robot lost
#: along the corridor stands in doorways it believes elsewhere, and reports itself there). The
#: distance: a robot whose centre stands in the doorway's wall band (0.25 m either side)
#: shows its near side within 0.25 m past the line; the margin is the reading's noise.
AHEAD_RAD = math.radians(12.0)
CLEAR_PAST_M = 0.35
#: The sonars aside of straight ahead the look reads too (the Pioneer's at 15 and 30
#: degrees), and how far in from a jamb an echo point must lie to be in the opening: the
#: jamb's own echo, on a sonar's axis, lies up to 0.08 m in (its cone sees the corner off
#: axis); the rest is the belief's error across the doorway.
ASIDE_RAD = math.radians(35.0)
JAMB_MARGIN_M = 0.15
#: A doorway's width where none is known (a gateway crossed before, as stored).
DOOR_WIDTH_M = 0.8
#: A doorway for the look ahead: its centre, the direction across it, its half width.
Opening = tuple[tuple[float, float], tuple[float, float], float]
CLEAR_LOOKS = 40
CLEAR_WAIT_S = 0.5


class Blocked(ValueError):
    """The way stays blocked (another robot, most likely)."""


class WayBlocked(Blocked):
    """The way to a doorway's approach stayed blocked (another robot, a belief gone off on
    the way): nothing shows the doorway cannot be crossed."""


class RunStalled(Blocked):
    """The run along a new doorway's wall stalled before the opening showed: something stands
    in the way there (another robot, or a wall where the belief has none)."""


class DoorwayOccupied(Blocked):
    """Something stays in the doorway the robot is about to drive into: not the doorway's
    fault (reported, with this reason, only when it stays so ``ROUTE_ATTEMPTS`` times, so that
    the fleet does not end with the doorway unexplained); the robot stayed out."""


class Crossing(Localising):
    """Getting from place to place through their doorways."""

    def traverse(
        self,
        route: list[tuple[dict[str, Any], int]],
        places: dict[int, dict[str, Any]] | None = None,
    ) -> None:
        """Cross linked gateways one by one: reserve (waiting while another agent holds it),
        cross, re-anchor in the place entered, release. A flagged place's handler runs before
        the agent leaves it."""
        for g, into in route:
            self.control.checkpoint()
            assert self.here is not None
            flags = (places or {}).get(self.here.place_id, {}).get("flags") or []
            for flag in flags:
                if flag in self.handlers:
                    self.handlers[flag](self, self.here.place_id)
            (gx, gy), beyond, _ = sides(g, self.here.place_id)
            assert beyond is not None, "a route runs through linked gateways"
            ex, ey = beyond
            gid = int(g["id"])
            while True:
                self.control.checkpoint()
                try:
                    self._reserve(gid)
                    break
                except GatewayBusy:
                    self.control.sleep(RESERVE_WAIT_S)
            try:
                stored = self.client.map(self.here.place_id)
                self._cross(stored.grid, (gx, gy), gid, known=True,
                            opening_m=float(g.get("width") or DOOR_WIDTH_M))
                # re-anchor: where the robot stands relative to the doorway carries over
                x_old, y_old, _ = self.pose_in_place()
                px, py = ex + (x_old - gx), ey + (y_old - gy)
                o = self.robot.odometry()
                self.here = Here(into, (o.x - px, o.y - py))
            finally:
                self._release_gateway(gid)
            # the re-anchoring carries the errors of both places' maps: look around and
            # correct the pose against the map of the place entered
            try:
                self.relocalise(self.client.map(into).grid)
            except PikeError as exc:
                log.info("%s: no map to check the pose against: %s", self.name, exc)

    def _cross(
        self,
        grid: OccupancyGrid,
        gateway_xy: tuple[float, float],
        gid: int,
        known: bool = False,
        width: float | None = None,
        opening_m: float | None = None,
    ) -> tuple[float, float]:
        """Drive to the near side of a reserved gateway, then through it. The side is the one
        the robot can reach; the direction is across the doorway, and is returned. A new
        gateway (``width`` given) is crossed only between jambs its side sonars read
        (``JAMB_RATIO``, ``JAMB_SLACK_M``); else ValueError, with the robot back on its side.
        ``opening_m``: a known gateway's width, for the look ahead (``width`` serves a new
        one)."""
        assert self.here is not None
        assert gid in self.held_reservations, "never cross without a reservation"
        x, y, _ = self.pose_in_place()
        gx, gy = gateway_xy
        grid = self._standing_room(grid)
        # the way there keeps out of the place's other doorways; failing that (a doorway
        # misplaced across the only way), through them
        doorways = self._doorways_here()
        keep_out = self._doorways_mask(grid, doorways, but=gid)
        found_way = None
        for space in (free_space(grid) & ~keep_out, free_space(grid)):
            found_way = self._approach(grid, space, (x, y), (gx, gy))
            if found_way is not None:
                break
            log.info("%s: gateway %d: no way there clear of the other doorways", self.name, gid)
        if found_way is None:
            raise ValueError(f"cannot reach gateway {gid}")
        reach, (ax, ay), (bx, by) = found_way
        ux, uy = (bx - ax), (by - ay)
        norm = math.hypot(ux, uy)
        ux, uy = ux / norm, uy / norm
        # feel along the doorway's wall for the opening: it puts the robot square before the
        # doorway whatever dead reckoning says; failing that, match a scan against the map
        near = self._beside(doorways, gid, (gx, gy))
        surer = [(h, hx, hy, w) for h, hx, hy, w, sure in near if sure] if width is not None else []
        stalled = False  # the feel stalled on something: look before driving in
        try:
            found = self._feel_for_door(
                grid, reach, (gx, gy), (ux, uy), known=known, beside=surer,
                neighbours=[(h, hx, hy) for h, hx, hy, _, _ in near],
            )
        except RunStalled as exc:
            log.info("%s: %s", self.name, exc)
            found, stalled = False, True
        if not found:
            try:
                self._go_to(grid, reach, (ax, ay))
            except ValueError as exc:
                raise WayBlocked(f"gateway {gid}: {exc}") from None
        windows = (None,) if found else (RELOCALISE_WINDOW_M,)
        out, back = True, (ax, ay)  # whether the robot stands on the approach side, and where
        for window in (*windows, 2 * RELOCALISE_WINDOW_M):
            self._drive_place(ax, ay, give_up_on_stall=True)
            if window is not None:
                self.relocalise(grid, window)
            # then go through: a bump on a jamb (a stall) backs off and tries a little to the
            # side, as a careful driver does
            for lateral in CROSSING_OFFSETS_M:
                lx, ly = -uy * lateral, ux * lateral
                if not self._drive_place(ax + lx, ay + ly, give_up_on_stall=True):
                    continue
                back = (ax + lx, ay + ly)
                opening = ((gx, gy), (ux, uy), (width or opening_m or DOOR_WIDTH_M) / 2)
                if found or stalled or self._other_by_doorway(grid, gx, gy):
                    self._await_clear_doorway(opening, gid)
                elif not self._clear_ahead(opening):
                    continue  # not driven into: a little aside (see ``AHEAD_RAD``)
                if width is not None:
                    span = self._jamb_span((gx + lx, gy + ly), (ux, uy))
                    if span is None:  # stalled on a jamb: back out, try a little aside
                        out = self._drive_place(*back, give_up_on_stall=True)
                        continue
                    if span > JAMB_RATIO * width + JAMB_SLACK_M:
                        if not self._drive_place(*back, attempts=DRIVE_ATTEMPTS):
                            log.warning("%s: could not back out of gateway %d", self.name, gid)
                        raise ValueError(
                            f"gateway {gid}: no doorway's jambs either side ({span:.2f} m "
                            f"apart for a {width:.2f} m gateway): open floor, not a doorway"
                        )
                if self._drive_place(bx + lx, by + ly, give_up_on_stall=True):
                    return ux, uy
                out = self._drive_place(*back, give_up_on_stall=True)  # back out
        # out of the doorway before the reservation is given back: another robot may take
        # it the moment it is free
        if not out and not self._drive_place(*back, attempts=DRIVE_ATTEMPTS):
            log.warning("%s: could not back out of gateway %d's doorway", self.name, gid)
        raise ValueError(f"gateway {gid}: blocked at every offset")

    def _other_by_doorway(self, grid: OccupancyGrid, gx: float, gy: float) -> bool:
        """Whether another agent reports that it stands within ``OTHER_ROBOT_M`` of the
        doorway at (gx, gy) of this place."""
        return bool((self._others_mask(grid) & disc(grid, gx, gy, OTHER_ROBOT_M)).any())

    def _await_clear_doorway(self, opening: Opening, gid: int) -> None:
        """Face across the doorway and look ahead until nothing stands in it (see
        ``CLEAR_PAST_M``); DoorwayOccupied when it never clears."""
        for _ in range(CLEAR_LOOKS):
            if self._clear_ahead(opening):
                return
            self.control.sleep(CLEAR_WAIT_S)
        raise DoorwayOccupied(f"gateway {gid}: something stays in the doorway")

    def _clear_ahead(self, opening: Opening) -> bool:
        """One look across the doorway (``opening``: its centre, the direction across it,
        its half width): whether the front sonars show nothing in it. Straight ahead
        (``AHEAD_RAD``): no echo nearer than the doorway's wall line and ``CLEAR_PAST_M`` past
        it. Aside (``ASIDE_RAD``): no echo whose point, on the sonar's axis, lies inside the
        opening (``JAMB_MARGIN_M`` in from its jambs) short of ``CLEAR_PAST_M`` past the
        line: a robot standing beside the doorway's middle, where the robot would drive
        along it from a lateral offset."""
        (gx, gy), (ux, uy), half = opening
        self.control.checkpoint()
        _, _, th = self.pose_in_place()
        turn = normalize_angle(math.atan2(uy, ux) - th)
        if abs(turn) > 1e-3:
            self.robot.rotate(turn)
        x, y, th = self.pose_in_place()
        c, s = math.cos(th), math.sin(th)
        for _ in range(2):  # two readings each: a sonar misses an echo now and then
            for sp, r in zip(self.robot.sonars, self.robot.sense(), strict=True):
                heading = abs(normalize_angle(sp.heading_rad))
                if r.range_m is None or heading > ASIDE_RAD:
                    continue
                if heading <= AHEAD_RAD:
                    if r.range_m + sp.x_m <= APPROACH_M + CLEAR_PAST_M:
                        return False
                    continue
                # the echo's point on the sonar's axis, in the place's frame
                ex = sp.x_m + r.range_m * math.cos(sp.heading_rad)
                ey = sp.y_m + r.range_m * math.sin(sp.heading_rad)
                px, py = x + ex * c - ey * s - gx, y + ex * s + ey * c - gy
                past = px * ux + py * uy  # beyond the wall line, positive
                aside = -px * uy + py * ux
                if past <= CLEAR_PAST_M and abs(aside) < half - JAMB_MARGIN_M:
                    return False
        return True

    def _jamb_span(self, line: tuple[float, float], axis: tuple[float, float]) -> float | None:
        """Drive onto the doorway's wall line at ``line`` (``axis`` across it), reading both
        side sonars as they pass it (``JAMB_READS_M``), and return how far apart the nearest
        echoes either side lie across the robot (inf when one side heard none); None when the
        robot stalled on the way (a jamb: the caller's sideways tries handle it)."""
        ux, uy = axis
        nearest = {True: math.inf, False: math.inf}
        for t in JAMB_READS_M:
            for left in (True, False):
                sonar = self.robot.sonars[side_sonar(self.robot, left)]
                # the sonar, not the robot's centre, at ``t`` past the wall line
                px, py = line[0] + ux * (t - sonar.x_m), line[1] + uy * (t - sonar.x_m)
                if not self._drive_place(px, py, give_up_on_stall=True):
                    return None
                reading = self.robot.sense()[sonar.index].range_m
                if reading is not None:
                    nearest[left] = min(nearest[left], reading + abs(sonar.y_m))
        return nearest[True] + nearest[False]

    @staticmethod
    def _approach(
        grid: OccupancyGrid, space: np.ndarray, at: tuple[float, float], door: tuple[float, float]
    ) -> tuple[np.ndarray, tuple[float, float], tuple[float, float]] | None:
        """Where the robot at ``at`` can reach in ``space``, and the nearer crossing of the
        doorway at ``door`` from there: (reach, approach point, point beyond); None when
        neither side's approach point is reachable."""
        (x, y), (gx, gy) = at, door
        start = anchor_cell(space, grid.world_to_cell(x, y), grid) or grid.world_to_cell(x, y)
        reach = reachable(space, start) if grid.in_bounds(*start) else np.zeros_like(space)
        # the crossing runs across the doorway's wall, from the side the robot can reach
        best: tuple[float, tuple[float, float], tuple[float, float]] | None = None
        ux, uy = crossing_axis(grid, gx, gy)
        for sgn in (-1.0, 1.0):
            ax, ay = gx - sgn * ux * APPROACH_M, gy - sgn * uy * APPROACH_M
            bx, by = gx + sgn * ux * BEYOND_M, gy + sgn * uy * BEYOND_M
            if anchor_cell(reach, grid.world_to_cell(ax, ay), grid) is None:
                continue
            d = math.hypot(ax - x, ay - y)
            if best is None or d < best[0]:
                best = (d, (ax, ay), (bx, by))
        return None if best is None else (reach, best[1], best[2])

    def _doorways_here(self) -> list[dict[str, Any]]:
        """The current place's gateways as the server lists them; none when it cannot be
        asked (a crossing then goes by the map alone)."""
        assert self.here is not None
        try:
            return self.client.gateways(self.here.place_id)
        except PikeError as exc:
            log.info("%s: no gateways of place %d: %s", self.name, self.here.place_id, exc)
            return []

    def _beside(
        self, gateways: list[dict[str, Any]], gid: int, at: tuple[float, float]
    ) -> list[tuple[int, float, float, float, bool]]:
        """Of the current place's ``gateways``, those beside gateway ``gid`` (at ``at``) in
        its wall: (id, x, y, width, whether it is a surer doorway than ``gid``: linked, or
        seen with more confidence)."""
        assert self.here is not None
        here = self.here.place_id
        g = next((h for h in gateways if int(h["id"]) == gid), None)
        if g is None:
            return []
        sure = float(g.get("confidence") or 0.0)
        out = []
        for h in gateways:
            if int(h["id"]) == gid:
                continue
            surer = h.get("place_b") is not None or float(h.get("confidence") or 0.0) > sure
            (hx, hy), _, _ = sides(h, here)
            direction = g.get("direction") if g.get("direction") is not None else h.get("direction")
            if beside(hx - at[0], hy - at[1], direction):
                out.append((int(h["id"]), hx, hy, float(h.get("width") or 1.0), surer))
        return out

    def _doorways_mask(
        self, grid: OccupancyGrid, gateways: list[dict[str, Any]], but: int
    ) -> np.ndarray:
        """The cells a robot's centre keeps out of: every doorway of the current place's
        ``gateways`` (``DOORWAY_KEEP_OFF_M`` either side of its wall, ``DOORWAY_KEEP_ALONG_M``
        past its jambs) except gateway ``but``'s, the one it holds."""
        assert self.here is not None
        mask = np.zeros(grid.data.shape, dtype=bool)
        rows, cols = np.indices(grid.data.shape)
        for g in gateways:
            if int(g["id"]) == but:
                continue
            (gx, gy), _, _ = sides(g, self.here.place_id)
            ux, uy = crossing_axis(grid, gx, gy)
            r0, c0 = grid.world_to_cell(gx, gy)
            # cells to metres off the doorway's centre: rows run along y, columns along x
            dx, dy = (cols - c0) * grid.resolution_m, (rows - r0) * grid.resolution_m
            across = np.abs(dx * ux + dy * uy)
            along = np.abs(-dx * uy + dy * ux)
            half = float(g.get("width") or 1.0) / 2 + DOORWAY_KEEP_ALONG_M
            mask |= (across < DOORWAY_KEEP_OFF_M) & (along < half)
        return mask

    def park_clear_of_doorways(self) -> bool:
        """Before standing still (waiting for the others, done), drive out of any doorway of
        the current place the robot stands in without holding it (``DOORWAY_KEEP_OFF_M``
        about its wall line): one waiting there stands in the way of a robot crossing it (seen
        in the office fleet: a robot that gave up a gateway idled 0.23 m from a door's line
        while another crossed that door). True when it moved."""
        if self.here is None or self.held_reservations:
            return False
        try:
            grid = self._standing_room(self.client.map(self.here.place_id).grid)
        except PikeError as exc:
            log.info("%s: no map to park by: %s", self.name, exc)
            return False
        keep_out = self._doorways_mask(grid, self._doorways_here(), but=-1)
        x, y, _ = self.pose_in_place()
        r, c = grid.world_to_cell(x, y)
        if not grid.in_bounds(r, c) or not keep_out[r, c]:
            return False
        space = free_space(grid)
        start = anchor_cell(space, (r, c), grid) or (r, c)
        clear = reachable(space, start) & ~keep_out
        if not clear.any():
            log.warning("%s: stands in a doorway and sees no way out of it", self.name)
            return False
        rows, cols = np.nonzero(clear)
        k = int(np.argmin((rows - r) ** 2 + (cols - c) ** 2))
        try:
            self._go_to(grid, space, grid.cell_to_world(int(rows[k]), int(cols[k])))
        except ValueError as exc:
            log.warning("%s: could not leave the doorway it stands in: %s", self.name, exc)
            return False
        return True

    def _standing_room(self, grid: OccupancyGrid) -> OccupancyGrid:
        """The map with the robot's own footprint free: where it stands is free, whatever
        the map says (another robot may have mapped it standing there, as an obstacle)."""
        x, y, _ = self.pose_in_place()
        out = grid.copy()
        out.data[disc(out, x, y, self.robot.radius_m + CLEARANCE_M)] = FREE
        return out

    def _go_to(
        self,
        grid: OccupancyGrid,
        reach: np.ndarray,
        target: tuple[float, float],
    ) -> None:
        """Drive a planned path through the known place (``reach``: where the body fits) to
        ``target``; long legs go in pieces, the pose corrected against the map before each."""
        space = reach
        for detour in range(DETOURS + 1):
            x, y, _ = self.pose_in_place()
            way = waypoints(grid, space, (x, y), target, loose_start=True)
            if way is None and space is not reach:
                self.control.sleep(1.0)  # no way round them now: give them time to move on
                space = reach
                way = waypoints(grid, space, (x, y), target, loose_start=True)
            if way is None:
                raise ValueError(f"no path to ({target[0]:.2f}, {target[1]:.2f})")
            try:
                for to in way:
                    self._drive_leg(grid, to, last=detour == DETOURS)
                return
            except Blocked:
                if detour == DETOURS:
                    tx, ty = target
                    raise ValueError(f"could not reach ({tx:.2f}, {ty:.2f})") from None
                # a wall where the belief says there is none (the pose is off), or another
                # robot in the way (robots are not on the map): correct the pose against the
                # map, and plan around where the others say they are
                log.info("%s: blocked on the way; looking around, planning again", self.name)
                self.relocalise(grid)
                space = reach & ~self._others_mask(grid)

    def _drive_leg(self, grid: OccupancyGrid, to: tuple[float, float], last: bool) -> None:
        """One straight leg, in pieces with the pose corrected before each; Blocked when it
        keeps stalling (unless ``last``: then it keeps trying as long as ``_drive_place``)."""
        wx, wy = to
        attempts = DRIVE_ATTEMPTS if last else STALLS_BEFORE_DETOUR
        while True:
            px, py, _ = self.pose_in_place()
            d = math.hypot(wx - px, wy - py)
            if d <= RELOCALISE_EVERY_M:
                break
            f = RELOCALISE_EVERY_M / d
            if not self._drive_place(px + (wx - px) * f, py + (wy - py) * f, attempts=attempts):
                raise Blocked()
            self.relocalise(grid)
        if not self._drive_place(wx, wy, attempts=attempts):
            raise Blocked()

    def _others_mask(self, grid: OccupancyGrid, radius_m: float = OTHER_ROBOT_M) -> np.ndarray:
        """Cells within ``radius_m`` of where the other agents in this place report they
        are."""
        mask = np.zeros(grid.data.shape, dtype=bool)
        for x, y in self._others_here():
            mask |= disc(grid, x, y, radius_m)
        return mask

    def _feel_for_door(
        self,
        grid: OccupancyGrid,
        reach: np.ndarray,
        door: tuple[float, float],
        axis: tuple[float, float],
        known: bool = False,
        beside: list[tuple[int, float, float, float]] | None = None,
        neighbours: list[tuple[int, float, float]] | None = None,
    ) -> bool:
        """Drive along the doorway's wall, ``APPROACH_M`` off it, reading the side sonar
        (``aike_agent.doorway``), and correct the belief along the wall by where the opening
        is. False when there is no room for the run; when no opening showed, ValueError
        (or False for a ``known`` doorway, one crossed before); RunStalled when something
        in the way stalled the run before the opening showed (False for a ``known`` one).
        With ``beside`` (surer doorways beside it in its wall: id, x, y, width) the run
        reads their wall too, and one not felt where it must be makes this opening the
        look-alike: ValueError (``BESIDE_READ_M``). With ``neighbours`` (every doorway
        beside it in its wall: id, x, y), an opening felt nearer one of them than this one
        is most likely that one's (the belief off by less): ValueError, or False for a
        ``known`` doorway."""
        gx, gy = door
        ux, uy = axis
        ax, ay = gx - ux * APPROACH_M, gy - uy * APPROACH_M
        for sgn in (1.0, -1.0):  # the wall on the robot's left, then on its right
            vx, vy = sgn * uy, -sgn * ux

            def fits(t: float, vx: float = vx, vy: float = vy) -> bool:
                r, c = grid.world_to_cell(ax + vx * t, ay + vy * t)
                return grid.in_bounds(r, c) and bool(reach[r, c])

            # the doorways beside: how far along the run from this one, and their half widths
            # with the margin the sonar needs to show their jambs
            others = [(hid, (hx - gx) * vx + (hy - gy) * vy, w / 2 + BESIDE_READ_M)
                      for hid, hx, hy, w in beside or []]
            reach_before = max([FEEL_REACH_M] + [half - o for _, o, half in others if o < 0])
            reach_beyond = max([FEEL_REACH_M] + [o + half for _, o, half in others if o > 0])
            # as long a run as the wall leaves room for (``aike_agent.doorway.feel_run``)
            forward = self.robot.sonars[side_sonar(self.robot, sgn > 0)].x_m
            extents = feel_run(fits, forward, grid.resolution_m, reach_before, reach_beyond)
            if extents is None:
                continue
            before, beyond = extents
            sx, sy = ax - vx * before, ay - vy * before
            try:
                self._go_to(grid, reach, (sx, sy))
            except ValueError:
                return False  # the map and the belief disagree here: leave it to the fallback
            if not self._drive_place(sx, sy, give_up_on_stall=True):
                continue
            _, _, th = self.pose_in_place()
            self.robot.rotate(normalize_angle(math.atan2(vy, vx) - th))
            px, py, _ = self.pose_in_place()
            expected = (gx - px) * vx + (gy - py) * vy
            felt = feel_openings(
                self.robot,
                before + beyond,
                expected,
                left=sgn > 0,
                keep_going=lambda: not self.control.interrupt(),
                read_to_m=max([expected + o + half for _, o, half in others if o > 0],
                              default=None),
            )
            found = felt.nearest(expected)
            self.control.checkpoint()
            if not felt.whole and found is None:
                if felt.stalled and not known:
                    # something stands along the doorway's wall (where a robot waits to cross
                    # or has just come through; or a wall, the belief off): no evidence on the
                    # doorway, but the crossing must look before it drives in
                    raise RunStalled(f"gateway at ({gx:.2f}, {gy:.2f}): the run along its "
                                     "wall stalled: something in the way")
                return False  # cut short: no evidence either way
            if found is None or abs(found - expected) > FEEL_MAX_SLIP_M:
                if known:
                    return False  # crossed before: the belief is off, not the doorway
                if self._other_by_doorway(grid, gx, gy):
                    # another robot says it stands in or by the doorway: it hides the opening
                    raise DoorwayOccupied(f"gateway at ({gx:.2f}, {gy:.2f}): another robot "
                                          "stands by it")
                # the wall runs on where the map has an opening: a gap in the sonar map, not a
                # doorway (a real doorway felt along its whole wall shows)
                raise ValueError(f"no doorway felt at ({gx:.2f}, {gy:.2f})")
            for hid, hx, hy in neighbours or []:
                o = (hx - gx) * vx + (hy - gy) * vy
                if abs(found - (expected + o)) < abs(found - expected):
                    if known:
                        return False  # the belief would be off by more than the map says
                    raise ValueError(
                        f"the opening felt for ({gx:.2f}, {gy:.2f}) lies nearer gateway "
                        f"{hid}, {abs(o):.2f} m along the wall: most likely that one's"
                    )
            for hid, o, half in others:
                at = found + o
                if felt.read(at - half, at + half) and all(
                    abs(c - at) > BESIDE_FELT_M for c in felt.openings
                ):
                    raise ValueError(
                        f"the opening felt at ({gx:.2f}, {gy:.2f}) may be gateway {hid}'s, "
                        f"{abs(o):.2f} m along the wall: no opening where that one must be"
                    )
            slip = expected - found
            self.robot.correct(vx * slip, vy * slip)
            self.events.append({"felt_door": door, "slip": slip})
            return True
        return False

    def _drive_place(
        self,
        tx: float,
        ty: float,
        give_up_on_stall: bool = False,
        attempts: int | None = None,
    ) -> bool:
        """Drive to (tx, ty) in the current place's frame, holding on pause. A stall (a wall,
        or another robot in the way) waits and retries, or with ``give_up_on_stall`` returns
        False at once. After ``attempts`` stalls it returns False (without: raises)."""
        for _ in range(attempts or DRIVE_ATTEMPTS):
            self.control.checkpoint()
            x, y, th = self.pose_in_place()
            dist = math.hypot(tx - x, ty - y)
            if dist < 0.05:
                return True
            turn = normalize_angle(math.atan2(ty - y, tx - x) - th)
            if abs(turn) > 1e-3:
                self.robot.rotate(turn)
                if self.control.interrupt():
                    continue
            res = self.robot.move(dist)
            if res.stalled:
                self.robot.move(-0.1)
                if give_up_on_stall:
                    return False
                self.control.sleep(0.2)  # someone in the way: wait and try again
        if give_up_on_stall or attempts is not None:
            return False
        raise ValueError(f"could not reach ({tx:.2f}, {ty:.2f})")


def shut_doorway(
    door: tuple[float, float],
    axis: tuple[float, float],
    width_m: float,
    home_odom: tuple[float, float],
) -> tuple[float, float, float, float]:
    """The stretch of a doorway's wall (its place-frame centre ``door``, ``axis`` across it)
    that the explorer treats as wall while the place is mapped: the doorway and
    ``CLOSED_DOOR_MARGIN_M`` past each jamb, in the odometry frame (``home_odom``: where the
    place's frame lies in it)."""
    ux, uy = axis
    half = width_m / 2 + CLOSED_DOOR_MARGIN_M
    dx, dy = door[0] + home_odom[0], door[1] + home_odom[1]
    return (dx + uy * half, dy - ux * half, dx - uy * half, dy + ux * half)


def disc(grid: OccupancyGrid, x: float, y: float, radius_m: float) -> np.ndarray:
    """The cells of ``grid`` whose centres lie within ``radius_m`` of (x, y)."""
    rows, cols = np.indices(grid.data.shape)
    r, c = grid.world_to_cell(x, y)
    return np.asarray(np.hypot(rows - r, cols - c) * grid.resolution_m <= radius_m)


#: A point this far past a doorway's wall, within this of the doorway along the wall, lies
#: in the place beyond it.
PAST_WALL_M = 0.25
PAST_ALONG_M = 2.0


def passed_doorway(
    grid: OccupancyGrid, x: float, y: float, doors: list[tuple[int, float, float]]
) -> int | None:
    """Which of a place's doorways ((gateway id, x, y) in its frame) the point (x, y) lies
    past: across the doorway's wall from the place's own origin (where it was entered),
    the nearest such doorway along its wall; None when the point lies inside the place."""
    best: tuple[float, int] | None = None
    for gid, gx, gy in doors:
        ux, uy = crossing_axis(grid, gx, gy)
        inward = -(gx * ux + gy * uy)  # the origin's side of the wall
        across = (x - gx) * ux + (y - gy) * uy
        along = abs((x - gx) * -uy + (y - gy) * ux)
        if across * inward < 0 and abs(across) >= PAST_WALL_M and along <= PAST_ALONG_M:
            if best is None or along < best[0]:
                best = (along, gid)
    return None if best is None else best[1]


def crossing_axis(grid: OccupancyGrid, gx: float, gy: float) -> tuple[float, float]:
    """The unit direction across the doorway at (gx, gy): perpendicular to the wall that
    holds it, i.e. to the line through the doorway where the map has more wall."""
    res = grid.resolution_m
    ts = np.arange(0.45, 1.2, res)
    best, axis = -1, (0.0, 1.0)
    for ux, uy in ((0.0, 1.0), (1.0, 0.0)):
        px, py = -uy, ux  # along the wall
        walls = 0
        for t in np.concatenate([ts, -ts]):
            r, c = grid.world_to_cell(gx + px * t, gy + py * t)
            if grid.in_bounds(r, c) and grid.data[r, c] == OCCUPIED:
                walls += 1
        if walls > best:
            best, axis = walls, (ux, uy)
    return axis

