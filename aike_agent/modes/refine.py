"""Refinement (paper 2.3): take a place's token, localise in it, map it again, upload a new
version under the fencing number.
"""

from __future__ import annotations

import logging

from aike_agent.crossing import crossing_axis, shut_doorway
from aike_agent.place_graph import describe, is_place, sides
from aike_agent.pose import Localising
from aike_agent.session import Here
from shared.errors import PikeError, PlaceLeased

log = logging.getLogger(__name__)


class Refining(Localising):
    """The refine mode."""

    def refine(self, goal: int | str | None) -> None:
        """Take a place's token, re-map it, upload a new version with the fencing number,
        release; when refused, wait for the token (a given place) or try another."""
        places = self.client.places()
        if goal is not None:
            candidates = [p for p in places if is_place(p, goal)]
            if not candidates:
                raise ValueError(f"no place {describe(goal)}")
        else:
            candidates = places
        for p in candidates:
            pid = int(p["id"])
            while True:
                self.control.checkpoint()
                try:
                    self._lease(pid)
                    break
                except PlaceLeased:
                    if goal is None:
                        pid = -1
                        break
                    self.control.sleep(0.5)
            if pid < 0:
                continue
            here = self.here if self.here and self.here.place_id == pid else None
            if here is None:
                here = self._localise_in_held(pid)
            self.here = here
            result = self._map_place(here, closed=self._doorways_shut(here))
            self._upload(here, result, keep_lease=False)
            return
        raise ValueError("every place is being refined by another agent")

    def _doorways_shut(self, here: Here) -> list[tuple[float, float, float, float]]:
        """Every known doorway of the place, shut while it is mapped again: the robot stays
        in its place and out of doorways that others may be crossing (they hold those
        reservations, not it)."""
        try:
            grid = self.client.map(here.place_id).grid
        except PikeError:
            return []  # no map yet: nothing known to shut
        shut = []
        for g in self.client.gateways(here.place_id):
            door, _, _ = sides(g, here.place_id)
            axis = crossing_axis(grid, *door)
            shut.append(shut_doorway(door, axis, float(g.get("width") or 1.0), here.home_odom))
        return shut

    def _localise_in_held(self, place_id: int) -> Here:
        m, probe = self._match_here(self.client.map(place_id).grid, steps=4)
        return Here(place_id, (probe[0] - m.dx, probe[1] - m.dy))

