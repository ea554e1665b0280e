"""Exploration across places (paper Figure 3): the start place mapped (or found in the library),
then unexplored gateways claimed one by one, each crossed and the place beyond mapped, until
none is left. The rules of who maps what are here: the start place by whoever gets its token
(the others wait, then look around the dock), a gateway by whoever reserves it, a failed one
left to the others.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from aike_agent.crossing import (
    RESERVE_WAIT_S,
    Blocked,
    Crossing,
    DoorwayOccupied,
    disc,
    shut_doorway,
)
from aike_agent.mapping.cleanup import crop_known
from aike_agent.place_graph import plan_route
from aike_agent.robot.base import scan_full_turn
from aike_agent.session import Here
from shared.errors import (
    GatewayBusy,
    PikeError,
    PlaceLeased,
)
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.merge import fill_unknown

log = logging.getLogger(__name__)

#: The first robot's sonar maps a robot docked beside it as a wall wider than its body (each
#: reading's echo is drawn on its cone's axis, so the arc runs past the body's edge by up to
#: the cone's half width at the distance between them, 0.2 m at 0.75 m): a docked robot's
#: survey frees the wall the map holds within this much of its body, but where its own full
#: turn echoes a wall (one that near, 0.1 m and more from a sonar, it hears).
MATE_SMEAR_M = 0.2
#: A new place mapped without a single step (the way in was blocked) is mapped again after
#: a pause, this many times.
EMPTY_MAP_RETRIES = 2
EMPTY_MAP_WAIT_S = 1.0
#: A gateway whose way there (through known places) failed this often is reported as one this
#: agent could not reach (the reason on the server) and left to the others: one failure says
#: more about the agent's belief than about the gateway.
ROUTE_ATTEMPTS = 3
#: Exploration steps mapped around the robot before matching it against a place's map: a
#: corridor's end looks like much else until enough of it is seen.
LOCALISE_STEPS = 20
#: An agent gives a gateway up after failing to cross it once, or, where another robot stood
#: within ``CROWDED_M`` of the doorway when it failed, this many times (the server counts each
#: agent's failures). A robot near a doorway hides its opening from the side sonar, reads as
#: a jamb or stands in the way: such a failure shows little about the doorway. The second try
#: waits until the agent has tried every gateway it has not failed at, so it comes later,
#: from wherever that work left the robot, the others most likely elsewhere (issue 10: "tried
#: again later, from another approach").
GATEWAY_TRIES = 2
#: How near the doorway another robot makes a failed crossing inconclusive: the feel run's
#: reach along the wall (about 1.5 m from the doorway's centre) and the side sonar's across
#: it (a metre).
CROWDED_M = 2.5


class Exploring(Crossing):
    """The explore mode."""

    def explore_building(self) -> None:
        """Map the start place (or find it in the library), then follow unexplored gateways
        one by one, going through known places to reach them, until none is left (paper
        Figure 3). A gateway another agent holds is its work; one that cannot be crossed is
        skipped."""
        self.here = self.enter_start_place()
        parked = False  # out of the doorways since the last move (a waiting robot stays put)
        while True:
            self.control.checkpoint()
            plan = self.next_unexplored()
            if plan is None:
                # nothing to do now: wait, or end, out of the doorways the others may cross
                if not parked:
                    self.park_clear_of_doorways()
                    parked = True
                if self._others_still_mapping():
                    self.control.sleep(0.5)  # what they find may leave work for us
                    continue
                log.info("%s: no unexplored gateway left", self.name)
                return
            route, g = plan
            parked = False
            try:
                self.traverse(route)
            except ValueError as exc:
                # the way failed, not the gateway: most often the belief is off in the place
                # the agent is in (a known doorway not where it looked). Correct the pose and
                # try again; only a gateway whose way keeps failing is left to the others
                gid = int(g["id"])
                self.route_failures[gid] = self.route_failures.get(gid, 0) + 1
                log.warning("%s: cannot get to gateway %s (%d of %d): %s", self.name, gid,
                            self.route_failures[gid], ROUTE_ATTEMPTS, exc)
                if self.route_failures[gid] >= ROUTE_ATTEMPTS:
                    # reported, so that the building is not called done with it unexplored
                    # and unexplained: the others still try it, this agent once more later
                    # where another robot stood by (GATEWAY_TRIES)
                    self._report_impassable(g, f"could not get to it: {exc}")
                self.recover()
                continue
            fresh = self.claim(g)
            if fresh is None:
                continue
            try:
                self.cross_into_new_place(fresh)
            except Blocked as exc:
                # the way to the doorway, or its opening, is blocked now (a robot standing
                # there, a belief gone off on the way): nothing shows the doorway cannot be
                # crossed. Tried again later (the pose corrected first); after ROUTE_ATTEMPTS
                # a way that stays blocked, or a doorway that stays occupied, is reported with
                # its reason and left to the others (who have not failed at it)
                gid = int(g["id"])
                n = self.route_failures[gid] = self.route_failures.get(gid, 0) + 1
                log.warning("%s: gateway %d (%d of %d): %s", self.name, gid, n,
                            ROUTE_ATTEMPTS, exc)
                occupied = isinstance(exc, DoorwayOccupied)
                if n >= ROUTE_ATTEMPTS:
                    self._report_impassable(g, str(exc))
                self._release_gateway(gid)
                if not occupied and n < ROUTE_ATTEMPTS:
                    self.recover()
            except ValueError as exc:
                log.warning("%s: gateway %s is not passable: %s", self.name, g["id"], exc)
                self._report_impassable(g, str(exc))
                self._release_gateway(int(g["id"]))

    def _report_impassable(self, g: dict[str, Any], why: str) -> None:
        """Tell PIKE that this agent could not cross the gateway (or get to it), and why,
        while it still holds the doorway where it got that far: the dashboard shows it, and
        this agent leaves it (until the
        operator clears it: the door was opened), or tries it once more later where another
        robot stood by (``GATEWAY_TRIES``). Unreported (the server out of reach), the agent
        leaves it itself (``skipped``)."""
        gid = int(g["id"])
        if self._crowded(g):
            self.second_chance.add(gid)
        else:
            self.second_chance.discard(gid)
        try:
            self.client.report_gateway_failure(gid, why)
        except PikeError as exc:
            log.info("%s: gateway %d's failure not reported: %s", self.name, gid, exc)
            self.skipped.add(gid)

    def next_unexplored(self) -> tuple[list[tuple[dict[str, Any], int]], dict[str, Any]] | None:
        """The nearest unexplored gateway (fewest places to cross) that nobody else holds; one
        this agent failed at (with another robot by) only once those it has not are done
        (``GATEWAY_TRIES``)."""
        assert self.here is not None
        gateways = self.client.gateways()
        best: tuple[int, int, float, list[tuple[dict[str, Any], int]], dict[str, Any]] | None
        best = None
        x, y, _ = self.pose_in_place()
        for g in gateways:
            gid = int(g["id"])
            if g.get("place_b") is not None or gid in self.skipped:
                continue
            failed = self.failed_crossings(g)
            if failed >= (GATEWAY_TRIES if gid in self.second_chance else 1):
                continue  # this agent could not cross it (the operator may clear that)
            held = g.get("reservation")
            if held and held.get("holder") not in (None, self.agent_id):
                continue
            route = plan_route(self.here.place_id, int(g["place_a"]), gateways)
            if route is None:
                continue
            d = math.hypot(float(g["x"]) - x, float(g["y"]) - y) if not route else 0.0
            key = (failed, len(route), d)
            if best is None or key < best[:3]:
                best = (failed, len(route), d, route, g)
        return None if best is None else (best[3], best[4])

    def _crowded(self, g: dict[str, Any]) -> bool:
        """Whether another agent says it stands within ``CROWDED_M`` of gateway ``g`` (this
        agent in the gateway's place)."""
        if self.here is None or self.here.place_id != int(g["place_a"]):
            return False
        gx, gy = float(g["x"]), float(g["y"])
        return any(math.hypot(x - gx, y - gy) < CROWDED_M for x, y in self._others_here())

    def failed_crossings(self, g: dict[str, Any]) -> int:
        """How often this agent failed to cross gateway ``g`` since the operator last cleared
        it: the server's count. Where the server's list leaves this agent out (it shows the
        latest ``FAILURES_SHOWN`` agents only), a gateway that many agents failed at counts as
        failed once; a failure the server never heard of is in ``skipped``."""
        failures = g.get("failures") or []
        for f in failures:
            if f.get("agent_id") == self.agent_id:
                return int(f.get("count") or 1)
        return 1 if int(g.get("failed_agents") or 0) > len(failures) else 0

    def _others_still_mapping(self) -> bool:
        """Whether another agent holds a place's token or a doorway now (what it maps may
        leave work for us). Places and gateways show their holders to every agent."""
        held = [p.get("lease") for p in self.client.places()]
        held += [g.get("reservation") for g in self.client.gateways()]
        return any(h and h.get("holder") not in (None, self.agent_id) for h in held)

    def claim(self, g: dict[str, Any]) -> dict[str, Any] | None:
        """Reserve an unexplored gateway: PIKE's reservation is the claim, whoever holds it
        maps what lies beyond. None when another agent got there first."""
        gid = int(g["id"])
        try:
            self._reserve(gid)
        except GatewayBusy:
            # another agent holds it, or a doorway beside it (PIKE reserves those as one):
            # give that crossing a moment before choosing again
            self.control.sleep(RESERVE_WAIT_S)
            return None
        fresh = next((x for x in self.client.gateways() if int(x["id"]) == gid), None)
        if fresh is None or fresh.get("place_b") is not None:
            self._release_gateway(gid)  # crossed by someone between our look and our claim
            return None
        return fresh

    def enter_start_place(self) -> Here:
        """Whoever gets the start place's lease maps it; the others wait for its map and
        localise in it by matching what they see (or, given ``start_pose``, know where they
        are in it)."""
        place_id = self._place_id_by_name("start") or self._create_place("start")
        home = self._odom_xy()
        if self.start_pose is not None:
            home = (home[0] - self.start_pose[0], home[1] - self.start_pose[1])
        try:
            self._lease(place_id)
            mapped = bool(self.client.maps(place_id))
            if mapped:
                self._release_lease(place_id)
        except PlaceLeased:
            mapped = True  # another agent maps it now
        if mapped:
            if self.start_pose is None:
                return self._localise_in(place_id)
            self.here = Here(place_id, home)
            self._survey_dock(place_id)
            return self.here
        here = Here(place_id, home)
        self.here = here
        result = self._map_place(here)
        self._upload(here, result, keep_lease=False)
        return here

    def _await_turn(self, place_id: int) -> None:
        """Wait for the place's first map, then for its token: robots that start together
        look around one at a time (one moving among the others sees them as walls)."""
        while not self.client.maps(place_id):
            self.control.checkpoint()
            self.control.sleep(0.2)
        while True:
            self.control.checkpoint()
            try:
                self._lease(place_id)
                return
            except PlaceLeased:
                self.control.sleep(0.3)

    def _survey_dock(self, place_id: int) -> None:
        """A docked robot's look around before it leaves. The start place was mapped with the
        other robots standing behind its mapper: they hid the floor they stand on and what
        lies behind them. One full-turn scan from the known dock pose fills in what the map
        does not know (it changes no known cell; what lies near another robot is left out,
        a robot is not a wall), uploaded as this agent's version of the place."""
        self._await_turn(place_id)
        try:
            stored = self.client.map(place_id).grid
            seen = self._scan_on(stored, scan_full_turn(self.robot))
            x, y, _ = self.pose_in_place()
            seen.data[self._others_mask(seen, self.robot.radius_m + seen.resolution_m)] = UNKNOWN
            seen.data[disc(seen, x, y, self.robot.radius_m)] = FREE  # where it stands
            survey = fill_unknown(stored, seen)
            gained = int((survey.data != UNKNOWN).sum() - (stored.data != UNKNOWN).sum())
            freed = self._free_own_footprint(survey, seen, (x, y))
            if gained > 0 or freed > 0:
                self.client.post_map(place_id, crop_known(survey), self._fencing[place_id])
            self.events.append({"surveyed": place_id, "cells": gained, "freed": freed})
        finally:
            self._release_lease(place_id)

    def _free_own_footprint(
        self, survey: OccupancyGrid, seen: OccupancyGrid, at: tuple[float, float]
    ) -> int:
        """Free the wall ``survey`` holds within ``MATE_SMEAR_M`` of the body of the robot
        standing at ``at`` (the first robot mapped this one there), but where its own scan
        ``seen`` echoes a wall too. Returns how many cells it freed."""
        x, y = at
        rows, cols = np.indices(survey.data.shape)
        cx, cy = survey.cell_to_world(rows, cols)  # type: ignore[arg-type]
        near = np.hypot(cx - x, cy - y) <= self.robot.radius_m + MATE_SMEAR_M
        freed = 0
        for r, c in zip(*np.nonzero(near & (survey.data == OCCUPIED)), strict=True):
            sr, sc = seen.world_to_cell(*survey.cell_to_world(int(r), int(c)))
            if not (seen.in_bounds(sr, sc) and seen.data[sr, sc] == OCCUPIED):
                survey.data[r, c] = FREE
                freed += 1
        return freed

    def _localise_in(self, place_id: int) -> Here:
        """Wait for the place's first map, then map around and match against it."""
        self._await_turn(place_id)
        stored = self.client.map(place_id)
        try:
            # a fleet is set down together: whoever waits for the start place's first map
            # stands near where its mapper began, the place frame's origin
            m, probe = self._match_here(stored.grid, steps=LOCALISE_STEPS, near=(0.0, 0.0))
        finally:
            self._release_lease(place_id)
        home = (probe[0] - m.dx, probe[1] - m.dy)
        log.info("%s: localised in place %d (score %.2f)", self.name, place_id, m.score)
        self.events.append({"localised": place_id, "score": m.score})
        return Here(place_id, home)

    def cross_into_new_place(self, g: dict[str, Any]) -> None:
        """Drive through a reserved gateway, map the place beyond, link the two places."""
        assert self.here is not None
        gid = int(g["id"])
        stored = self.client.map(self.here.place_id)
        door = (float(g["x"]), float(g["y"]))
        ux, uy = self._cross(stored.grid, door, gid, width=float(g.get("width") or 1.0))
        # the new place's frame starts where the robot stands; the doorway lies where it was
        # relative to the robot in the old frame (the frames share their axes)
        x_old, y_old, _ = self.pose_in_place()
        new_id = self._create_place(f"{self.name}-{gid}")
        here = Here(new_id, self._odom_xy())
        gx, gy = door[0] - x_old, door[1] - y_old
        self.client.link_gateway(gid, new_id, gx, gy)
        self._release_gateway(gid)
        self.here = here
        self._lease(new_id)
        # the doorway behind leads to a mapped place: shut it while mapping this one
        behind = shut_doorway((gx, gy), (ux, uy), float(g.get("width") or 1.0), here.home_odom)
        result = self._map_place(here, closed=[behind])
        for _ in range(EMPTY_MAP_RETRIES):
            if result.result.steps > 0:
                break
            # not one step from the doorway: something stood in the way (a robot in the
            # doorway or just beyond it); give it a moment and map again
            log.info("%s: no way into place %d yet; mapping it again", self.name, new_id)
            self.control.sleep(EMPTY_MAP_WAIT_S)
            result = self._map_place(here, closed=[behind])
        self._name_place(new_id, result.result.grid)
        self._upload(here, result, keep_lease=False, entry=(gx, gy))

