"""Navigation (paper 2.4): localise, plan over the place graph, traverse gateway by gateway,
check the place reached; in a building not yet mapped, explore it first.
"""

from __future__ import annotations

import logging

from aike_agent.modes.explore import Exploring
from aike_agent.place_graph import describe, is_place, plan_route

log = logging.getLogger(__name__)

#: A place whose map fits what the robot sees at least this well is the place it believes.
PLACE_CHECK_SCORE = 0.55
NAVIGATION_ATTEMPTS = 3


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
            self.here = self.here or self.localise(places)
            if self.here.place_id == goal_ids[0] and self._place_checks():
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
            if self._place_checks():
                return
            # the place beyond the last gateway is not the one the map says: lost; look again
            log.info("%s: lost after the route; localising again", self.name)
            self.here = None
        raise ValueError(f"could not make sure of reaching {goal!r}")

    def _place_checks(self) -> bool:
        """Whether what the robot sees here fits the map of the place it believes it is in."""
        assert self.here is not None
        stored = self.client.map(self.here.place_id)
        return self.relocalise(stored.grid) >= PLACE_CHECK_SCORE

