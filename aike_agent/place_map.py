"""Mapping the place around the robot under the right to move (``aike_agent.explorer`` with the
fleet's rule, stopped when the mode must end), and the result in a place's frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from aike_agent.explorer import ExplorationResult, Explorer
from aike_agent.guard import Stop
from aike_agent.mapping.cleanup import crop_known
from aike_agent.mapping.gateways import Gateway
from aike_agent.mapping.local_grid import LOCAL_SIZE_M, apply_scan
from aike_agent.robot.base import ScanRay
from aike_agent.session import AgentBase, Here
from aike_agent.strategies import make_strategy
from shared.grid import OccupancyGrid

log = logging.getLogger(__name__)

#: The fleet explores each place by the paper's rule: the wider gateways and the place
#: bounds of issue 9's ``aike`` rule are not yet as good on buildings (held-out building
#: runs found no gateway to follow; docs/REALMAPS.md, issue 16's note), and the fleet's
#: doorway crossing was built for doorways of the paper's width. The ``fleet`` rule is the
#: paper's, and it also finds the door of a wall drawn a cell apart either side of it.
FLEET_STRATEGY = "fleet"


def scan_cells(resolution_m: float) -> int:
    """Cells along a side of the grid one scan is mapped on: the local grid and a margin."""
    return int(round(LOCAL_SIZE_M / resolution_m)) + 4


def scan_map(
    rays: list[ScanRay],
    at: tuple[float, float],
    corner: tuple[float, float],
    resolution_m: float,
    frame_origin: tuple[float, float],
) -> OccupancyGrid:
    """One scan (odometry frame, taken at ``at``) mapped on its own grid, whose corner lies at
    ``corner`` in odometry; returned in the frame whose origin lies at ``frame_origin``."""
    n = scan_cells(resolution_m)
    local = OccupancyGrid.unknown(n, n, resolution_m, corner)
    apply_scan(local, at[0], at[1], rays)
    return OccupancyGrid(
        local.data, resolution_m, (corner[0] - frame_origin[0], corner[1] - frame_origin[1])
    )


class PlaceMapping(AgentBase):
    """Exploring the place the robot stands in."""

    def _map_place(
        self,
        here: Here,
        max_steps: int | None = None,
        closed: list[tuple[float, float, float, float]] | None = None,
    ) -> PlaceResult:
        """Explore the place around the robot (stopping at its gateways, and at the
        ``closed`` doorways)."""
        explorer = Explorer(
            self.robot,
            make_strategy(FLEET_STRATEGY),
            max_steps=max_steps or self.max_steps,
            seed=self.seed,
            should_stop=self._should_stop,
            closed=closed,
        )
        result = explorer.run()
        self.control.checkpoint()  # a halt (or an order, a lost lease) ends the mode here
        return PlaceResult(result, here)

    def _should_stop(self) -> bool:
        """The explorer's check between steps: holds while the robot may not move, and
        stops the run when the mode must end (the robot's guard stops it within a step)."""
        try:
            self.control.checkpoint()
        except Stop:
            return True
        return False

    def _scan_on(self, grid: OccupancyGrid, rays: list[ScanRay]) -> OccupancyGrid:
        """A scan (odometry frame) mapped on its own, around the robot, on ``grid``'s lattice
        and in its frame (the current place's)."""
        assert self.here is not None
        o = self.robot.odometry()
        res = grid.resolution_m
        half = scan_cells(res) * res / 2
        hx, hy = self.here.home_odom
        c0 = round((o.x - hx - half - grid.origin[0]) / res)
        r0 = round((o.y - hy - half - grid.origin[1]) / res)
        corner = (grid.origin[0] + c0 * res + hx, grid.origin[1] + r0 * res + hy)
        return scan_map(rays, (o.x, o.y), corner, res, (hx, hy))


@dataclass
class PlaceResult:
    """An exploration result expressed in a place's frame."""

    result: ExplorationResult
    here: Here

    @property
    def grid_place_frame(self) -> OccupancyGrid:
        g = self.result.grid
        hx, hy = self.here.home_odom
        return OccupancyGrid(g.data, g.resolution_m, (g.origin[0] - hx, g.origin[1] - hy))

    @property
    def raw_place_frame(self) -> OccupancyGrid:
        g = crop_known(self.result.raw)
        hx, hy = self.here.home_odom
        return OccupancyGrid(g.data, g.resolution_m, (g.origin[0] - hx, g.origin[1] - hy))

    @property
    def gateways_place_frame(self) -> list[Gateway]:
        hx, hy = self.here.home_odom
        return [Gateway(g.x - hx, g.y - hy, g.width, g.axis) for g in self.result.gateways]

