"""Gateways where the free space narrows (issue 9): the critical points of the skeleton of a
cleaned place map (``aike_agent.mapping.critical_points``), on small hand-made maps at the
explorer's 0.1 m lattice.

Walls are one cell thick, as a sonar maps a wall's face. Each map is built so that one answer is
right: a door in a wall, a double door, the open end of a corridor into a hall are gateways
(centre, width, the direction across and a confidence); a gap between wall fragments with only
the sonar's thin fringe behind it, or the gap between a desk and a wall, is none.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aike_agent.mapping.critical_points import building_gateways, critical_gateways
from aike_agent.mapping.gateways import place_gateways
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

RES = 0.1


def _grid(rows: int, cols: int) -> np.ndarray:
    return np.full((rows, cols), UNKNOWN, dtype=np.float32)


def _room(d: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> None:
    """Free cells r0..r1, c0..c1 inclusive, with a one-cell wall ring around them."""
    d[r0 - 1 : r1 + 2, c0 - 1 : c1 + 2] = np.where(
        d[r0 - 1 : r1 + 2, c0 - 1 : c1 + 2] == FREE, FREE, OCCUPIED
    )
    d[r0 : r1 + 1, c0 : c1 + 1] = FREE


def _at(grid: OccupancyGrid, r: float, c: float) -> tuple[float, float]:
    x, y = grid.cell_to_world(r, c)
    return float(x), float(y)


def two_rooms(door_cells: int, door_c0: int = 20) -> OccupancyGrid:
    """A 5 x 5 m room south (rows 2-51) and one north (rows 53-92) of a wall at row 52, with a
    door of ``door_cells`` cells in the wall from column ``door_c0``."""
    d = _grid(96, 56)
    _room(d, 2, 2, 51, 53)
    _room(d, 53, 2, 92, 53)
    d[52, door_c0 : door_c0 + door_cells] = FREE
    return OccupancyGrid(d, RES, (0.0, 0.0))


@pytest.mark.parametrize("cells", [9, 12, 16, 25])
def test_a_door_in_a_wall_is_one_gateway_at_its_centre_with_its_width(cells: int) -> None:
    grid = two_rooms(cells)
    assert len(critical_gateways(grid)) == 1  # a critical point of the skeleton
    found = building_gateways(grid)
    assert len(found) == 1, found
    g = found[0]
    cx, cy = _at(grid, 52, 20 + (cells - 1) / 2)
    assert math.hypot(g.x - cx, g.y - cy) <= 0.15, (g, cx, cy)
    assert abs(g.width - cells * RES) <= 0.15, g
    # across the gap: north or south
    assert abs(abs(math.sin(g.direction)) - 1.0) < 0.05, g.direction
    assert g.confidence == pytest.approx(1.0)


def test_the_direction_across_leads_out_of_the_place() -> None:
    grid = two_rooms(10)
    home = _at(grid, 20, 20)  # in the south room
    (g,) = place_gateways(grid, building_gateways(grid), home)
    assert math.sin(g.direction) > 0.99  # northwards: out of the south room
    home_north = _at(grid, 80, 20)
    (g,) = place_gateways(grid, building_gateways(grid), home_north)
    assert math.sin(g.direction) < -0.99


@pytest.mark.parametrize("thick", [3, 6, 9])
def test_a_door_in_a_thick_wall_leads_out_of_the_place(thick: int) -> None:
    """Real walls are up to 0.9 m thick or more: the doorway is a narrow passage that long,
    and what lies on each side of it is read where the passage ends. Read at 0.4 m from the
    door's line, inside the passage of a 0.9 m wall, both sides were another place and the
    door was dropped (the real plans lost doors so)."""
    d = _grid(110, 56)
    _room(d, 2, 2, 51, 53)
    _room(d, 52 + thick, 2, 100, 53)
    d[51 : 52 + thick + 1, 2:54] = np.where(d[51 : 52 + thick + 1, 2:54] == FREE, FREE, OCCUPIED)
    d[2:51, 2:54] = FREE
    d[52 + thick : 101, 2:54] = FREE
    d[51 : 52 + thick, 20:29] = FREE  # a 0.9 m door through the wall
    grid = OccupancyGrid(d, RES, (0.0, 0.0))
    home = _at(grid, 20, 20)  # in the south room
    found = place_gateways(grid, building_gateways(grid), home)
    assert len(found) == 1, found
    (g,) = found
    assert 20 * RES <= g.x <= 29 * RES, g
    assert 51 * RES <= g.y <= (52 + thick) * RES, g
    assert math.sin(g.direction) > 0.99  # northwards: out of the south room


def test_the_open_end_of_a_corridor_into_a_hall_is_a_gateway() -> None:
    """A corridor 1.6 m wide (rows 40-55) and 5 m long running west into a 6 x 6 m hall."""
    d = _grid(100, 120)
    _room(d, 20, 60, 79, 115)  # the hall, columns 60-115
    _room(d, 40, 5, 55, 59)  # the corridor, columns 5-59
    d[40:56, 59] = FREE  # the hall's west wall is open where the corridor meets it
    grid = OccupancyGrid(d, RES, (0.0, 0.0))
    assert len(critical_gateways(grid)) == 1  # the gap detector along rows would not see it
    found = building_gateways(grid)
    assert len(found) == 1, found
    g = found[0]
    cx, cy = _at(grid, 47.5, 59)
    assert math.hypot(g.x - cx, g.y - cy) <= 0.5, (g, cx, cy)
    assert abs(g.width - 1.6) <= 0.2, g
    assert abs(math.cos(g.direction)) > 0.95  # crossed east-west


def test_a_gap_between_wall_fragments_with_nothing_seen_behind_is_none() -> None:
    """One room; its north wall has a 1 m gap, and beyond it only the one-cell fringe a sonar
    leaves past a wall is free."""
    d = _grid(60, 60)
    _room(d, 2, 2, 51, 53)
    d[52, 20:30] = FREE
    d[53, 18:32] = FREE  # the fringe
    grid = OccupancyGrid(d, RES, (0.0, 0.0))
    assert building_gateways(grid) == []


def test_the_gap_between_a_desk_and_a_wall_is_none() -> None:
    """A 1.6 x 0.8 m desk stands 0.8 m from the west wall of a 5 x 5 m room."""
    d = _grid(56, 56)
    _room(d, 2, 2, 51, 53)
    d[20:36, 10:18] = OCCUPIED
    grid = OccupancyGrid(d, RES, (0.0, 0.0))
    assert critical_gateways(grid) == []
    assert building_gateways(grid) == []


def test_a_room_with_no_opening_has_no_gateway() -> None:
    d = _grid(56, 56)
    _room(d, 2, 2, 51, 53)
    assert building_gateways(OccupancyGrid(d, RES, (0.0, 0.0))) == []


def test_a_corridors_cross_section_is_no_gateway_but_its_door_is() -> None:
    """A corridor 2.8 m wide and 12 m long between thick walls (three cells, as sonar maps a
    real wall seen from both sides), a room south of it through a 0.9 m door: wall to wall,
    every cross-section of the corridor is a gap of a door's shape along the grid, with walls
    running on in line at both ends, but only the door bounds a place (the free space narrows
    there, not along the corridor)."""
    d = _grid(70, 126)
    d[27:61, 1:124] = OCCUPIED  # the corridor's walls, three cells thick
    d[30:58, 2:122] = FREE  # the corridor, rows 30-57 (2.8 m), closed at both ends
    _room(d, 5, 40, 26, 70)  # the room south of it (its north wall is the corridor's)
    d[27:30, 50:59] = FREE  # the door, columns 50-58 (0.9 m), through the thick wall
    grid = OccupancyGrid(d, RES, (0.0, 0.0))
    found = building_gateways(grid)
    assert len(found) == 1, found
    (g,) = found
    cx, cy = _at(grid, 28, 54)
    assert math.hypot(g.x - cx, g.y - cy) <= 0.3, (g, cx, cy)
    assert abs(g.width - 0.9) <= 0.15, g
