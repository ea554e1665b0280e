"""Map merging (shared/merge.py): frames laid out through linked gateways, each place speaking
for its own part, glimpses through doorways filling in the rest."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.merge import (
    building_map,
    cells_of,
    fuse,
    merge_building,
    own_part,
    place_offsets,
    refine_by_matching,
    resample,
)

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
    gateways: list[dict[str, Any]] = [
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


@pytest.mark.parametrize("room_x", [-1.0, 0.0, 0.7])
@pytest.mark.parametrize("wall_cells", [1, 2])
def test_refinement_keeps_a_good_link_against_a_shared_wall(room_x: float,
                                                            wall_cells: int) -> None:
    # the hall's north face and the room's south face are the two faces of one wall
    # (``wall_cells`` thick each); the gateways place the room right, 2.5 m north, so the
    # right answer is the gateways' own (0, 2.5), wherever along the wall the room lies
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    if wall_cells == 2:  # the hall's face thickened to y 1.0-1.2
        r, _ = hall.world_to_cell(0.0, 1.15)
        hall.data[r, hall.data[r - 1] == OCCUPIED] = OCCUPIED
    # the room's south face lies just north of the hall's (y 1.1-1.2, or 1.2-1.3)
    room = box_map(-1.0, -1.3 + (wall_cells - 1) * RES, 1.0, 1.5)
    est = (room_x, 2.5)
    part, base = own_part(room), fuse([(own_part(hall), (0.0, 0.0))])
    assert refine_by_matching()(part, base, est) == pytest.approx(est)


def test_refinement_corrects_a_link_that_is_clearly_off() -> None:
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    # a second map of the same hall, its frame believed 0.3 m east and 0.2 m north of the
    # truth: the grids agree far better where it belongs
    dx, dy = refine_by_matching()(own_part(hall), hall, (0.3, 0.2))
    assert (dx, dy) == (pytest.approx(0.0, abs=1e-6), pytest.approx(0.0, abs=1e-6))


def test_resampling_keeps_walls_and_floor_at_either_resolution() -> None:
    fine = box_map(-1.0, -1.0, 1.0, 1.0, lattice=(-2.0, -2.0, 2.0, 2.0))  # 0.1 m
    coarse = resample(fine, 0.2)
    # pooled: a 0.2 m cell is a wall where any of its four 0.1 m cells is one
    assert coarse.resolution_m == 0.2 and coarse.data.shape == (20, 20)
    assert coarse.origin == fine.origin
    for x, y, want in ((0.0, 0.0, FREE), (1.05, 0.0, OCCUPIED), (1.8, 1.8, UNKNOWN)):
        r, c = coarse.world_to_cell(x, y)
        assert coarse.data[r, c] == want, (x, y)
    # split: every 0.05 m cell takes the 0.1 m cell it lies in
    split = resample(fine, 0.05)
    assert split.data.shape == (80, 80)
    assert np.array_equal(split.data[::2, ::2], fine.data)
    assert np.array_equal(split.data[1::2, 1::2], fine.data)


def test_maps_at_different_resolutions_merge() -> None:
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    room = resample(box_map(-1.0, -1.4, 1.0, 1.5, lattice=(-4.0, -4.0, 1.0, 4.0)), 0.05)
    gateways = [{"place_a": 1, "place_b": 2, "x": 0.0, "y": 1.0, "x_b": 0.0, "y_b": -1.5}]
    merged = merge_building({1: hall, 2: room}, gateways, root=1, resolution_m=RES)
    assert merged.grid.resolution_m == RES and merged.left_out == {}
    assert merged.offsets[2] == pytest.approx((0.0, 2.5))
    r, c = merged.grid.world_to_cell(0.0, 3.5)  # inside the room, from its 0.05 m map
    assert merged.grid.data[r, c] == FREE


def test_a_loop_whose_links_disagree_places_each_place_once_by_the_shortest_way() -> None:
    # 1 -> 2 -> 3 says place 3 lies 4 m east of 1; the direct link 1 -> 3 says 5 m
    gateways = [
        {"place_a": 1, "place_b": 2, "x": 2.0, "y": 0.0, "x_b": 0.0, "y_b": 0.0},
        {"place_a": 2, "place_b": 3, "x": 2.0, "y": 0.0, "x_b": 0.0, "y_b": 0.0},
        {"place_a": 1, "place_b": 3, "x": 5.0, "y": 0.0, "x_b": 0.0, "y_b": 0.0},
        # and place 4 is reached in two links through either 2 or 3, which disagree:
        # through the lower place id (2) it is
        {"place_a": 3, "place_b": 4, "x": 0.0, "y": 1.0, "x_b": 0.0, "y_b": 0.0},
        {"place_a": 2, "place_b": 4, "x": 0.0, "y": 3.0, "x_b": 0.0, "y_b": 0.0},
    ]
    want = {1: (0.0, 0.0), 2: (2.0, 0.0), 3: (5.0, 0.0), 4: (2.0, 3.0)}
    rng = np.random.default_rng(0)
    for _ in range(6):  # whatever order the gateways are listed in
        order = [gateways[i] for i in rng.permutation(len(gateways))]
        got = place_offsets([1, 2, 3, 4], order, root=1)
        assert got == {k: pytest.approx(v) for k, v in want.items()}


def test_several_authors_maps_of_one_place_are_fused() -> None:
    west = box_map(-3.0, -1.0, 0.0, 1.0)  # each author mapped one half of one hall
    east = box_map(0.0, -1.0, 3.0, 1.0)
    merged = merge_building({1: [west, east]}, [], root=1)
    for x in (-1.5, 1.5):
        r, c = merged.grid.world_to_cell(x, 0.0)
        assert merged.grid.data[r, c] == FREE


def test_fusing_within_a_box_is_the_same_lattice_cut_to_the_box() -> None:
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    room = box_map(-1.0, -1.4, 1.0, 1.5)
    pairs = [(hall, (0.0, 0.0)), (room, (0.3, 2.5))]
    whole = fuse(pairs)
    part = fuse(pairs, within=(-1.0, 0.5, 1.5, 3.0))
    r0 = int(round((part.origin[1] - whole.origin[1]) / RES))
    c0 = int(round((part.origin[0] - whole.origin[0]) / RES))
    assert part.data.size < whole.data.size
    assert np.array_equal(part.data, whole.data[r0 : r0 + part.rows, c0 : c0 + part.cols])


def test_a_place_thrown_far_away_is_left_out_not_the_map_stretched() -> None:
    hall = box_map(-3.0, -1.0, 3.0, 1.0)
    room = box_map(-1.0, -1.4, 1.0, 1.5, lattice=(-2.0, -2.0, 2.0, 2.0))
    gateways = [
        {"place_a": 1, "place_b": 2, "x": 0.0, "y": 1.0, "x_b": 0.0, "y_b": -1.5},
        {"place_a": 1, "place_b": 3, "x": 900.0, "y": 900.0, "x_b": 0.0, "y_b": 0.0},
    ]
    budget = 20_000  # 100 x 200 cells: the hall and the room fit, 900 m away does not
    merged = merge_building({1: hall, 2: room, 3: room}, gateways, root=1, max_cells=budget)
    assert merged.grid.data.size <= budget
    assert set(merged.offsets) == {1, 2} and set(merged.left_out) == {3}
    assert cells_of((0.0, 0.0, 900.0, 900.0), RES) > budget
