"""Navigation (paper 2.4): localise, plan over the place graph, traverse gateway by gateway,
check the place reached; in a building not yet mapped, explore it first.
"""

from __future__ import annotations

import logging
from typing import Any

from aike_agent.crossing import passed_doorway
from aike_agent.modes.explore import Exploring
from aike_agent.place_graph import (
    describe,
    first_step,
    is_place,
    neighbours,
    plan_route,
    sides,
)
from aike_agent.session import Here

log = logging.getLogger(__name__)

#: A place whose map fits what the robot sees at least this well is the place it believes.
PLACE_CHECK_SCORE = 0.55
NAVIGATION_ATTEMPTS = 3
#: Look-alike places taken in turn for where the robot is, to cross one of its doorways.
TELL_APART_TRIES = 3


class Navigating(Exploring):
    """The navigate mode."""

    def navigate(self, goal: int | str) -> None:
        """Localise, plan over the place graph, traverse gateway by gateway (reserving each),
        and check the place after each gateway. In an unknown building (no place mapped
        yet) the agent explores it first, then looks for the goal among what it mapped."""
        places = {int(p["id"]): p for p in self.client.places()}
        if not any(self.client.maps(pid) for pid in places):
            log.info("%s: nothing mapped yet: exploring first", self.name)
            self.explore_building()
            places = {int(p["id"]): p for p in self.client.places()}
        goal_ids = [pid for pid, p in places.items() if is_place(p, goal)]
        if not goal_ids:
            raise ValueError(f"no place {describe(goal)}")
        gateways = self.client.gateways()
        for _attempt in range(NAVIGATION_ATTEMPTS):
            if self.here is None:
                self.here = self._where_am_i(places, gateways, goal_ids[0])
                if self.here is None:
                    continue
            if self.here.place_id == goal_ids[0] and self._arrived(gateways):
                return
            route = plan_route(self.here.place_id, goal_ids[0], gateways)
            if route is None:
                raise ValueError(f"no known route to {goal!r}")
            try:
                self.traverse(route, places)
            except ValueError as exc:
                # a doorway not where the map has it: most likely not in the place believed
                log.info("%s: %s; localising again", self.name, exc)
                self.here = None
                continue
            if self._arrived(gateways):
                return
            # the place beyond the last gateway is not the one the map says: lost; look again
            log.info("%s: lost after the route; localising again", self.name)
            self.here = None
        raise ValueError(f"could not make sure of reaching {goal!r}")

    def _where_am_i(
        self, places: dict[int, dict[str, Any]], gateways: list[dict[str, Any]], goal: int
    ) -> Here | None:
        """The place the robot is in, by the library match; when look-alike places fit as
        well, the robot moves to tell them apart: taking each look-alike in turn (the best fit
        first) for where it is, it crosses that place's doorway (towards the goal); a doorway
        not there rules that place out. Once through, it matches the place entered against
        those the look-alikes left lead to by the place graph. None when it still cannot
        tell (it never acts on a guess)."""
        found = self.localise(places)
        if found.sure:
            return self._inside(found.here, gateways)
        log.info("%s: look-alike places %s; crossing a doorway to tell them apart", self.name,
                 [c.place_id for c in found.candidates])
        left = list(found.candidates)
        for _try in range(TELL_APART_TRIES):
            if not left:
                break
            belief = left[0]
            step = first_step(belief.place_id, goal, gateways)
            if step is None:
                left.pop(0)
                continue
            self.here = belief
            try:
                self.traverse(step, places)
            except ValueError as exc:
                log.info("%s: not in place %d: %s", self.name, belief.place_id, exc)
                left.pop(0)
                continue
            self.here = None
            beyond = neighbours({c.place_id for c in left}, gateways)
            again = self.localise(places, among=beyond)
            if again.sure:
                return self._inside(again.here, gateways)
            log.info("%s: still look-alikes %s", self.name,
                     [c.place_id for c in again.candidates])
            return None
        self.here = None
        return None

    def _doorway_passed(self, here: Here, gateways: list[dict[str, Any]]) -> int | None:
        """The gateway of ``here``'s place the robot stands past (mapping around it may
        take it through a doorway), or None when it stands inside the place."""
        doors = [
            (int(g["id"]), *sides(g, here.place_id)[0])
            for g in gateways
            if int(g["place_a"]) == here.place_id
            or (g.get("place_b") == here.place_id and g.get("x_b") is not None)
        ]
        o = self.robot.odometry()
        grid = self.client.map(here.place_id).grid
        return passed_doorway(grid, o.x - here.home_odom[0], o.y - here.home_odom[1], doors)

    def _inside(self, here: Here, gateways: list[dict[str, Any]]) -> Here | None:
        """The place the robot is in, given that it stands in ``here``'s frame: that place,
        or, past one of its doorways, the place the place graph has beyond it (its frame by
        the doorway's two ends); None past a doorway that leads nowhere known."""
        gid = self._doorway_passed(here, gateways)
        if gid is None:
            return here
        g = next(g for g in gateways if int(g["id"]) == gid)
        (gx, gy), beyond, into = sides(g, here.place_id)
        if beyond is None or into is None:
            log.info("%s: past gateway %d, into a place not mapped", self.name, gid)
            return None
        ex, ey = beyond
        log.info("%s: past gateway %d: in place %d", self.name, gid, into)
        hx, hy = here.home_odom
        return Here(into, (hx + gx - ex, hy + gy - ey))

    def _arrived(self, gateways: list[dict[str, Any]]) -> bool:
        """Whether the robot is in the place it believes: what it sees fits that place's map
        and it stands inside the place, not past one of its doorways."""
        assert self.here is not None
        return self._place_checks() and self._doorway_passed(self.here, gateways) is None

    def _place_checks(self) -> bool:
        """Whether what the robot sees here fits the map of the place it believes it is in."""
        assert self.here is not None
        stored = self.client.map(self.here.place_id)
        return self.relocalise(stored.grid) >= PLACE_CHECK_SCORE

