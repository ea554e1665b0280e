"""The paper's strategy: MapPlace / DetermineMoveDirection (Figures 6, 7) with the frontier
spiral search when stuck (section 4.1)."""

from __future__ import annotations

from aike_agent.mapping.direction import determine_move_direction
from aike_agent.strategies.base import (
    Action,
    Context,
    Move,
    Rescan,
    Strategy,
    frontier_path,
    in_place,
)


class AikeStrategy(Strategy):
    """Move toward the farthest unknown; after two consecutive no-moves, find a frontier."""

    name = "aike"

    def __init__(self) -> None:
        self.flag = False

    def reset(self) -> None:
        self.flag = False

    def next_action(self, ctx: Context) -> Action:
        if not in_place(ctx):
            return frontier_path(ctx)  # strayed through a doorway: back into the place
        move = determine_move_direction(ctx.grid, ctx.x, ctx.y, ctx.previous, ctx.blocked)
        if move is not None:
            self.flag = False
            return Move(move)
        if not self.flag:
            self.flag = True  # Figure 6: map the same location once more
            return Rescan()
        self.flag = False
        return frontier_path(ctx)
