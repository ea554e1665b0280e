"""Map merging (shared/merge.py): frames laid out through linked gateways, each place speaking
for its own part, glimpses through doorways filling in the rest."""

from __future__ import annotations

import numpy as np
import pytest

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.matching import match
from shared.merge import building_map, fuse, own_part, place_offsets, refine_by_matching

RES = 0.1


def box_map(x0: float, y0: float, x1: float, y1: float, door_x: float | None = None,
            lattice: tuple[float, float, float, float] = (-4.0, -4.0, 4.0, 6.0)) -> OccupancyGrid:
    """A walled rectangle (free inside) on a lattice; a doorway in its north wall at
    ``door_x`` (0.8 m wide) shows free space 1 m beyond it (a glimpse of the next place)."""
    lx0, ly0, lx1, ly1 = lattice
    cols, rows = int(round((lx1 - lx0) / RES)), int(round((ly1 - ly0) / RES))
    g = OccupancyGrid.unknown(rows, cols, RES, (lx0, ly0))
    xs = lx0 + (np.arange(cols) + 0.5) * RES
    ys = ly0 + (np.arange(rows) + 0.5) * RES
    gx, gy = np.meshgrid(xs, ys)
    inside = (gx > x0) & (gx < x1) & (gy > y0) & (gy < y1)
    ring = (gx > x0 - RES) & (gx < x1 + RES) & (gy > y0 - RES) & (gy < y1 + RES) & ~inside
    g.data[inside] = FREE
    g.data[ring] = OCCUPIED
    if door_x is not None:
        gap = ring & (np.abs(gx - door_x) < 0.4) & (gy > y1 - RES)
        g.data[gap] = FREE
        beyond = (np.abs(gx - door_x) < 1.5) & (gy > y1 + RES) & (gy < y1 + 1.0)
        g.data[beyond] = FREE
    return g


def test_place_offsets_follow_linked_gateways_only() -> None:
    gateways = [
        {"place_a": 1, "place_b": 2, "x": 1.0, "y": 2.0, "x_b": 0.0, "y_b": -0.7},
        {"place_a": 2, "place_b": None, "x": 3.0, "y": 3.0, "x_b": None, "y_b": None},
    ]
    offsets = place_offsets([1, 2, 3], gateways, root=1)
    # a point of place 2's frame goes into place 1's by the doorway's two poses
    assert offsets == {1: (0.0, 0.0), 2: pytest.approx((1.0, 2.7))}


def test_own_part_drops_what_was_seen_through_a_doorway() -> None:
    room = box_map(-1.5, -1.5, 1.5, 1.5, door_x=0.0)
    own = own_part(room)
    assert own.data.shape == room.data.shape and own.origin == room.origin
    r, c = own.world_to_cell(0.0, 2.0)  # beyond the doorway
    assert room.data[r, c] == FREE and own.data[r, c] == UNKNOWN
    r, c = own.world_to_cell(0.0, 0.0)
    assert own.data[r, c] == FREE
    r, c = own.world_to_cell(1.55, 0.0)  # the room's east wall is its own
    assert own.data[r, c] == OCCUPIED


def test_a_map_with_no_room_near_its_origin_is_kept_whole() -> None:
    narrow = box_map(-0.3, -2.0, 0.3, 2.0)  # 0.6 m wide: no cell half a metre from a wall
    assert np.array_equal(own_part(narrow).data, narrow.data)


def test_each_place_speaks_for_its_own_part_and_glimpses_fill_the_rest() -> None:
    # place 1: a hall whose mapper saw a wrong wall through the doorway into place 2
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    r, c = hall.world_to_cell(0.0, 1.5)
    hall.data[r, c] = OCCUPIED  # a ghost: in place 2, which its own map says is free
    r2, c2 = hall.world_to_cell(1.2, 1.5)
    assert hall.data[r2, c2] == FREE  # glimpsed by the hall only
    # place 2: the room beyond, its frame 2.5 m north of the hall's, seen from its middle;
    # its own map knows nothing east of x = 1
    room = box_map(-1.0, -1.4, 1.0, 1.5, lattice=(-4.0, -4.0, 1.0, 4.0))
    gateways = [{"place_a": 1, "place_b": 2, "x": 0.0, "y": 1.0, "x_b": 0.0, "y_b": -1.5}]
    merged, offsets = building_map({1: hall, 2: room}, gateways, root=1)
    assert offsets[2] == pytest.approx((0.0, 2.5))
    r, c = merged.world_to_cell(0.0, 1.5)
    assert merged.data[r, c] == FREE  # the room's own map wins inside the room
    r, c = merged.world_to_cell(0.0, 0.0)
    assert merged.data[r, c] == FREE
    r, c = merged.world_to_cell(1.2, 1.5)
    assert merged.data[r, c] == FREE  # only the hall saw it: the glimpse fills in
    # and plain fusion (what the parts are joined with) keeps walls over free space
    both = fuse([(hall, (0.0, 0.0)), (room, (0.0, 2.5))])
    r, c = both.world_to_cell(0.0, 1.5)
    assert both.data[r, c] == OCCUPIED


def test_refinement_keeps_a_good_link_that_matching_would_pull_onto_the_wall() -> None:
    # the hall's north face (y 1.0-1.1) and the room's south face (y 1.1-1.2) are the two
    # faces of one wall; the gateways place the room right, 2.5 m north
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    room = box_map(-1.0, -1.3, 1.0, 1.5)
    part, base = own_part(room), fuse([(own_part(hall), (0.0, 0.0))])
    # matching alone prefers the faces laid on each other, a cell too far south
    assert match(part, base, rotations=False, near=(0.0, 2.5), window_m=0.4).dy == (
        pytest.approx(2.4)
    )
    assert refine_by_matching()(part, base, (0.0, 2.5)) == (0.0, 2.5)


def test_refinement_corrects_a_link_that_is_clearly_off() -> None:
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    # a second map of the same hall, its frame believed 0.3 m east and 0.2 m north of the
    # truth: the grids agree far better where it belongs
    dx, dy = refine_by_matching()(own_part(hall), hall, (0.3, 0.2))
    assert (dx, dy) == (pytest.approx(0.0, abs=1e-6), pytest.approx(0.0, abs=1e-6))
