"""Yamauchi's (1998) frontier-based exploration: drive to the nearest reachable frontier."""

from __future__ import annotations

from aike_agent.strategies.base import Action, Context, Strategy, frontier_path


class FrontierStrategy(Strategy):
    """Nearest frontier by path length, until none is left."""

    name = "frontier"

    def next_action(self, ctx: Context) -> Action:
        return frontier_path(ctx, nearest_by_path=True)
