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


def links(gateways: list[dict[str, Any]]) -> list[tuple[dict[str, Any], int, int]]:
    """The linked gateways (both sides known): (gateway, place a, place b)."""
    return [
        (g, int(g["place_a"]), int(g["place_b"]))
        for g in gateways
        if g.get("place_a") is not None and g.get("place_b") is not None
        and g.get("x_b") is not None
    ]


def sides(
    g: dict[str, Any], place_id: int
) -> tuple[tuple[float, float], tuple[float, float] | None, int | None]:
    """A gateway seen from ``place_id``: where it lies in that place's frame, where it lies
    in the frame of the place beyond and which place that is (None, None: not linked)."""
    a_side = (float(g["x"]), float(g["y"]))
    b_side = None if g.get("x_b") is None else (float(g["x_b"]), float(g["y_b"]))
    b = None if g.get("place_b") is None else int(g["place_b"])
    if int(g["place_a"]) == place_id:
        return a_side, (b_side if b is not None else None), b
    assert b_side is not None, "a gateway seen from its far side is linked"
    return b_side, a_side, int(g["place_a"])


def neighbours(places: set[int], gateways: list[dict[str, Any]]) -> set[int]:
    """The places one linked gateway away from any of ``places``."""
    return {b for _, a, b in links(gateways) if a in places} | {
        a for _, a, b in links(gateways) if b in places
    }


def first_step(
    start: int, goal: int, gateways: list[dict[str, Any]]
) -> list[tuple[dict[str, Any], int]] | None:
    """The first gateway of the route from ``start`` to ``goal`` (any linked gateway of
    ``start`` when it is the goal), as a one-step route; None when ``start`` has none."""
    route = plan_route(start, goal, gateways)
    if route:
        return route[:1]
    for g, a, b in links(gateways):
        if start in (a, b):
            return [(g, b if a == start else a)]
    return None


def plan_route(
    start: int, goal: int, gateways: list[dict[str, Any]]
) -> list[tuple[dict[str, Any], int]] | None:
    """Breadth-first route over the place graph: (gateway, place entered) pairs."""
    if start == goal:
        return []
    edges: dict[int, list[tuple[dict[str, Any], int]]] = {}
    for g, a, b in links(gateways):
        edges.setdefault(a, []).append((g, b))
        edges.setdefault(b, []).append((g, a))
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


