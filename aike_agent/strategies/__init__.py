"""Exploration strategies behind one interface; add one by adding a module and a line here."""

from __future__ import annotations

from aike_agent.strategies.aike import AikeStrategy, FleetStrategy, PaperStrategy
from aike_agent.strategies.base import Strategy
from aike_agent.strategies.frontier import FrontierStrategy
from aike_agent.strategies.random_walk import RandomStrategy

STRATEGIES: dict[str, type[Strategy]] = {
    s.name: s
    for s in (AikeStrategy, PaperStrategy, FleetStrategy, RandomStrategy, FrontierStrategy)
}


def make_strategy(name: str) -> Strategy:
    """A new strategy by name; KeyError lists the known ones."""
    try:
        return STRATEGIES[name]()
    except KeyError:
        raise KeyError(f"unknown strategy {name!r}; choose from {', '.join(STRATEGIES)}") from None
