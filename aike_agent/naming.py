"""Readable names for the places an agent maps: ``corridor-N`` or ``room-N`` (N the place's
id in the library), so an operator reads "room-4", not "aike-1-4". The operator can rename
any place (``pike rename``)."""

from __future__ import annotations

import numpy as np

from shared.grid import FREE, OccupancyGrid

#: A place whose free floor is this many times longer than wide is a corridor.
CORRIDOR_ELONGATION = 3.0
#: ... and so is a narrow one (no wider than this, in metres) at least twice as long as wide.
CORRIDOR_WIDTH_M = 2.2


def place_kind(grid: OccupancyGrid) -> str:
    """``corridor`` or ``room``, from the shape of the mapped free floor: its extent along
    its principal axes (a corridor is long and narrow, whatever its direction)."""
    rows, cols = np.nonzero(grid.data == FREE)
    if len(rows) < 10:
        return "room"
    pts = np.column_stack([cols, rows]).astype(float) * grid.resolution_m
    pts -= pts.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov(pts.T))
    along = pts @ vecs  # coordinates along the minor and the major axis
    # 5th to 95th percentile: a glimpse through a doorway does not make a room long
    lo, hi = np.percentile(along, [5, 95], axis=0)
    minor, major = sorted(float(v) for v in hi - lo)
    if major >= CORRIDOR_ELONGATION * minor or (minor <= CORRIDOR_WIDTH_M
                                                 and major >= 2.0 * minor):
        return "corridor"
    return "room"


def place_name(grid: OccupancyGrid, place_id: int) -> str:
    """``room-4``, ``corridor-2``: the kind of place and its id."""
    return f"{place_kind(grid)}-{place_id}"
