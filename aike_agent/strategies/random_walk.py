"""The paper's baseline (section 5.3): DetermineMoveDirection replaced by a random choice among
the directions the robot can drive; it stops when no reachable frontier is left."""

from __future__ import annotations

from aike_agent.mapping.direction import ORDER, direction_info
from aike_agent.mapping.gateways import PAPER_MAX_WIDTH_M
from aike_agent.mapping.local_grid import LOCAL_SIZE_M
from aike_agent.strategies.base import (
    Action,
    Context,
    Move,
    Strategy,
    frontier_path,
    in_place,
    leave_or_return,
)


class RandomStrategy(Strategy):
    """A random N/E/S/W step among those in range."""

    name = "random"
    gateway_max_m = PAPER_MAX_WIDTH_M  # the paper's baseline, with the paper's doorways
    paper_gateways = True
    local_grid_m = LOCAL_SIZE_M
    wall_within_m = None

    def next_action(self, ctx: Context) -> Action:
        if not in_place(ctx):
            return leave_or_return(ctx)
        options = [
            d for d in ORDER if direction_info(ctx.grid, ctx.x, ctx.y, d, ctx.blocked).in_range
        ]
        if not options or frontier_path(ctx) is None:
            return None
        return Move(options[int(ctx.rng.integers(len(options)))])
