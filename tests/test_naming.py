"""Place names from the mapped shape: a long narrow floor is a corridor, whatever its
direction; a square or roughly square floor is a room."""

from __future__ import annotations

import numpy as np
import pytest

from aike_agent.naming import place_kind, place_name
from shared.grid import FREE, OCCUPIED, OccupancyGrid


def _floor(width_m: float, length_m: float, angle_deg: float = 0.0) -> OccupancyGrid:
    """A walled floor of ``width_m`` x ``length_m``, turned by ``angle_deg``."""
    grid = OccupancyGrid.unknown(300, 300)
    res = grid.resolution_m
    rr, cc = np.mgrid[0:300, 0:300]
    x, y = (cc - 150) * res, (rr - 150) * res
    a = np.radians(angle_deg)
    u, v = x * np.cos(a) + y * np.sin(a), -x * np.sin(a) + y * np.cos(a)
    inside = (np.abs(u) <= length_m / 2) & (np.abs(v) <= width_m / 2)
    wall = (np.abs(u) <= length_m / 2 + 0.1) & (np.abs(v) <= width_m / 2 + 0.1) & ~inside
    grid.data[inside] = FREE
    grid.data[wall] = OCCUPIED
    return grid


@pytest.mark.parametrize("width, length, angle", [(1.6, 12.0, 0), (2.0, 9.0, 90),
                                                  (1.5, 15.0, 35), (3.0, 20.0, 0)])
def test_long_narrow_floors_are_corridors(width: float, length: float, angle: float) -> None:
    assert place_kind(_floor(width, length, angle)) == "corridor"


@pytest.mark.parametrize("width, length, angle", [(4.0, 5.0, 0), (6.0, 6.0, 20),
                                                  (2.0, 2.5, 0), (5.0, 9.0, 60)])
def test_square_ish_floors_are_rooms(width: float, length: float, angle: float) -> None:
    assert place_kind(_floor(width, length, angle)) == "room"


def test_the_name_is_the_kind_and_the_place_id() -> None:
    assert place_name(_floor(1.6, 12.0), 7) == "corridor-7"
    assert place_name(OccupancyGrid.unknown(20, 20), 3) == "room-3"  # nothing mapped yet
