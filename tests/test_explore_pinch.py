"""Issue 9: while exploring, the explorer keeps out of a passage only where the free space
narrows (a doorway), not all along a corridor narrower than a door, nor at a corridor's
cross-section between its two walls; and a passage it starts in is its own place."""

from __future__ import annotations

import numpy as np

from aike_agent.explorer import _holding
from aike_agent.mapping.gateways import find_gateways, narrow_mask, pinches
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

RES = 0.1


def corridor(width_cells: int, length_cells: int = 80) -> OccupancyGrid:
    """An east-west corridor ``width_cells`` wide between two 3-cell walls, unknown beyond."""
    data = np.full((width_cells + 20, length_cells), UNKNOWN, dtype=np.float32)
    data[7:10, :] = OCCUPIED
    data[10 : 10 + width_cells, :] = FREE
    data[10 + width_cells : 13 + width_cells, :] = OCCUPIED
    return OccupancyGrid(data, RES, (0.0, 0.0))


def two_rooms(gap_cells: int) -> OccupancyGrid:
    """Two 4 m rooms split by a 3-cell wall at rows 40-42 with a gap centred on column 30."""
    data = np.full((83, 60), FREE, dtype=np.float32)
    data[0, :] = data[-1, :] = OCCUPIED
    data[:, 0] = data[:, -1] = OCCUPIED
    data[40:43, :] = OCCUPIED
    a = 30 - gap_cells // 2
    data[40:43, a : a + gap_cells] = FREE
    return OccupancyGrid(data, RES, (0.0, 0.0))


def test_a_corridor_narrower_than_a_door_is_not_cut_along_its_length() -> None:
    grid = corridor(9)  # 0.9 m, under the 1.1 m a narrow passage may be
    assert narrow_mask(grid)[10:19, 5:75].all()  # the rule before issue 9: all of it
    assert not narrow_mask(grid, pinch=True).any()


def test_a_doorway_between_rooms_is_a_pinch_both_ways() -> None:
    grid = two_rooms(9)
    mask = narrow_mask(grid, pinch=True)
    assert mask[40:43, 26:35].any()  # the doorway is kept out of
    assert not mask[5:35, :].any() and not mask[48:80, :].any()  # the rooms are not
    door = [g for g in find_gateways(grid) if abs(g.y - 4.15) < 0.3]
    assert door and pinches(grid, door) == door


def test_a_corridors_cross_section_is_no_gateway_while_exploring() -> None:
    grid = corridor(20)  # 2 m: every column is a gap of the shape of a door, wall to wall
    gaps = find_gateways(grid)
    assert gaps  # the gap rule alone finds such a cross-section
    assert pinches(grid, gaps) == []


def test_a_passage_the_robot_starts_in_is_not_blocked() -> None:
    grid = corridor(9)
    mask = narrow_mask(grid)
    start = grid.cell_to_world(14, 40)
    held = _holding(mask, grid, start)
    assert held[14, 40] and held[mask].all()  # the corridor it stands in, all of it
    far = two_rooms(9)
    door = narrow_mask(far, pinch=True)
    assert not _holding(door, far, far.cell_to_world(20, 30)).any()  # 2 m from the door


def test_a_pinch_wider_than_a_single_door_is_not_kept_out_of_while_exploring() -> None:
    # a 1.0 m pinch between rooms: in a sonar map as often a passage between furniture or
    # wall fragments of the room's own walls as a doorway (gateways.PINCH_NARROW_MAX_M)
    wide = two_rooms(10)
    assert not narrow_mask(wide, pinch=True).any()
    assert narrow_mask(wide)[40:43, 25:35].any()  # the paper's rule still keeps out of it
    assert narrow_mask(two_rooms(9), pinch=True)[40:43, 26:35].any()  # a single door: kept
