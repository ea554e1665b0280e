"""Doorways beside each other: the rule PIKE's reservations and an agent's crossing share.

A robot whose belief is off along a wall by about a door's spacing crosses the doorway beside
the one it means (seen: a false gateway 1.7 m from a corridor's door, another 1.9 m from a
room's entry, each crossed at the real door). Two doorways count as beside each other when they
lie in one wall, within ``SAME_WALL_M`` of each other across it (a wall's thickness and a
doorway's mapped error; the walls pin a belief down across them, so a doorway across a corridor
is not one beside), and within ``BESIDE_M`` along it. Without a direction across them: within
``BESIDE_M`` at all.
"""

from __future__ import annotations

import math

BESIDE_M = 2.0
SAME_WALL_M = 0.5


def beside(dx: float, dy: float, direction: float | None) -> bool:
    """Whether a doorway (dx, dy) from another (one place's frame) lies beside it; ``direction``
    is the heading across either of them (radians), None when neither says."""
    if direction is None:
        return math.hypot(dx, dy) < BESIDE_M
    ux, uy = math.cos(direction), math.sin(direction)
    return abs(dx * ux + dy * uy) < SAME_WALL_M and abs(dx * uy - dy * ux) < BESIDE_M
