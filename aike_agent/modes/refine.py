"""Refinement (paper 2.3): take a place's token, localise in it, map it again, upload a new
version under the fencing number.
"""

from __future__ import annotations

import logging

from aike_agent.place_graph import describe, is_place
from aike_agent.pose import Localising
from aike_agent.session import Here
from shared.errors import PlaceLeased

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
            result = self._map_place(here)
            self._upload(here, result, keep_lease=False)
            return
        raise ValueError("every place is being refined by another agent")

    def _localise_in_held(self, place_id: int) -> Here:
        m, probe = self._match_here(self.client.map(place_id).grid, steps=4)
        return Here(place_id, (probe[0] - m.dx, probe[1] - m.dy))

