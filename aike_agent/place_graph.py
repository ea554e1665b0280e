"""The place graph as the server lists it: goals named by id or name, routes of linked
gateways.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any

log = logging.getLogger(__name__)


def place_ref(goal: int | str) -> int | str:
    """A goal as given: an int or ``#3`` is a place id; any other text is a name."""
    if isinstance(goal, str) and goal.startswith("#") and goal[1:].isdigit():
        return int(goal[1:])
    return goal


def is_place(place: dict[str, Any], goal: int | str) -> bool:
    """Whether ``place`` (as the server lists it) is the one ``goal`` means."""
    ref = place_ref(goal)
    return bool(place["id"] == ref) if isinstance(ref, int) else bool(place["name"] == ref)


def describe(goal: int | str) -> str:
    ref = place_ref(goal)
    return f"with id {ref}" if isinstance(ref, int) else f"named {ref!r}"


def plan_route(
    start: int, goal: int, gateways: list[dict[str, Any]]
) -> list[tuple[dict[str, Any], int]] | None:
    """Breadth-first route over the place graph: (gateway, place entered) pairs."""
    if start == goal:
        return []
    edges: dict[int, list[tuple[dict[str, Any], int]]] = {}
    for g in gateways:
        a, b = g.get("place_a"), g.get("place_b")
        if a is None or b is None or g.get("x_b") is None:
            continue
        edges.setdefault(int(a), []).append((g, int(b)))
        edges.setdefault(int(b), []).append((g, int(a)))
    prev: dict[int, tuple[int, dict[str, Any]]] = {}
    q = deque([start])
    seen = {start}
    while q:
        p = q.popleft()
        if p == goal:
            route = []
            while p != start:
                src, g = prev[p]
                route.append((g, p))
                p = src
            return route[::-1]
        for g, nxt in edges.get(p, []):
            if nxt not in seen:
                seen.add(nxt)
                prev[nxt] = (p, g)
                q.append(nxt)
    return None


