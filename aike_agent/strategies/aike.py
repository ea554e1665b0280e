"""The paper's strategy: MapPlace / DetermineMoveDirection (Figures 6, 7) with the frontier
spiral search when stuck (section 4.1)."""

from __future__ import annotations

import math

from aike_agent.mapping.direction import STEP_M, Direction, determine_move_direction
from aike_agent.mapping.gateways import PAPER_MAX_WIDTH_M
from aike_agent.mapping.local_grid import LOCAL_SIZE_M
from aike_agent.strategies.base import (
    Action,
    Context,
    Move,
    Rescan,
    Strategy,
    frontier_path,
    in_place,
    leave_or_return,
    own_side,
)

#: A move to a location scanned this many times already counts as no move.
MAX_REVISITS = 2
REVISIT_M = 0.2


class AikeStrategy(Strategy):
    """Move toward the farthest unknown; after two consecutive no-moves, find a frontier."""

    name = "aike"

    def __init__(self) -> None:
        self.flag = False

    def reset(self) -> None:
        self.flag = False

    def next_action(self, ctx: Context) -> Action:
        if not in_place(ctx):
            return leave_or_return(ctx)  # strayed through a doorway: back into the place
        move = determine_move_direction(ctx.grid, ctx.x, ctx.y, ctx.previous, ctx.blocked)
        if move is not None and self._revisits(ctx, move) >= MAX_REVISITS:
            # Figure 7 only forbids going straight back; a loop of moves over mapped cells
            # teaches nothing, so it counts as no move (and leads to the frontier search)
            move = None
        if move is not None and not self.paper_gateways and not self._stays(ctx, move):
            move = None  # it would cross a gateway's line: the place beyond is left for later
        if move is not None:
            self.flag = False
            return Move(move)
        if not self.flag:
            self.flag = True  # Figure 6: map the same location once more
            return Rescan()
        self.flag = False
        return frontier_path(ctx)

    @staticmethod
    def _stays(ctx: Context, move: Direction) -> bool:
        """Whether ``move`` ends on the place's side of its gateways."""
        dr, dc = move.value
        r, c = ctx.grid.world_to_cell(ctx.x + dc * STEP_M, ctx.y + dr * STEP_M)
        if not ctx.grid.in_bounds(r, c):
            return False
        own = own_side(ctx)
        return bool(own[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].any())

    @staticmethod
    def _revisits(ctx: Context, move: Direction) -> int:
        """How many scans were already taken where ``move`` would end."""
        dr, dc = move.value
        tx, ty = ctx.x + dc * STEP_M, ctx.y + dr * STEP_M
        return sum(1 for vx, vy in ctx.visited if math.hypot(vx - tx, vy - ty) < REVISIT_M)


class PaperStrategy(AikeStrategy):
    """The paper's rule as published (Section 4): the same moves, with its doorways of at most
    1.1 m; wider openings are no gateways, so the robot may pass them. ``aike bench paper``
    reproduces Section 5 with it."""

    name = "paper"
    gateway_max_m = PAPER_MAX_WIDTH_M
    paper_gateways = True
    local_grid_m = LOCAL_SIZE_M
    wall_within_m = None


class FleetStrategy(PaperStrategy):
    """The fleet's rule (``aike_agent.place_map``): the paper's, and the doors of walls drawn
    a cell apart either side of them (the belief drifted a cell between the scans that drew
    the two pieces: a door of the office's corridor, fleet seed 40, was never a gateway)."""

    name = "fleet"
    stepped_jambs = True
