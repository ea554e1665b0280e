"""``shared.merge``: the building grid as one painting, and a memo's merges (patched cells,
refinements reused by what they read) equal to merges from scratch at every step."""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np
import pytest

from shared.grid import FREE, OCCUPIED, OccupancyGrid
from shared.merge import (
    Merged,
    MergeMemo,
    fill_unknown,
    fuse,
    merge_building,
    own_part,
    refine_by_matching,
)
from tests.test_merge import RES, box_map

#: rooms in a row, each SIDE m across and linked to the next through a doorway
ROOMS = 5
SIDE = 2.4
HALF = SIDE / 2


def _room(door_x: float | None = 0.0) -> OccupancyGrid:
    """A walled room 2 m across (a doorway north showing free space beyond when
    ``door_x``), on a lattice SIDE m across."""
    return box_map(-1.0, -1.0, 1.0, 0.6, door_x=door_x, lattice=(-HALF, -HALF, HALF, HALF))


def _row_gateways(n: int) -> list[dict[str, Any]]:
    return [{"place_a": i, "place_b": i + 1, "x": HALF, "y": 0.0, "x_b": -HALF, "y_b": 0.0}
            for i in range(1, n)]


def _with_wall(grid: OccupancyGrid, x: float, y: float) -> OccupancyGrid:
    g = OccupancyGrid(grid.data.copy(), grid.resolution_m, grid.origin)
    r, c = g.world_to_cell(x, y)
    g.data[r, c] = OCCUPIED
    return g


def _assert_same(got: Merged, want: Merged) -> None:
    assert got.grid.origin == want.grid.origin
    assert got.grid.resolution_m == want.grid.resolution_m
    assert np.array_equal(got.grid.data, want.grid.data)
    assert got.offsets == want.offsets and got.left_out == want.left_out


def test_the_building_grid_is_each_places_own_part_over_every_map() -> None:
    # the definition: own parts fused, and where they say nothing, every map fused
    maps: dict[int, list[OccupancyGrid]] = {i: [_room()] for i in range(1, ROOMS + 1)}
    maps[3].append(_with_wall(_room(door_x=0.5), 0.3, -0.5))  # a second author
    maps[4] = [_with_wall(maps[4][0], 0.9, 1.1)]  # a glimpse beyond its own part
    merged = merge_building(maps, _row_gateways(ROOMS), 1, refine_by_matching(), RES)
    parts = {pid: [own_part(g) for g in grids] for pid, grids in maps.items()}
    laid = [(p[0] if len(p) == 1 else fuse([(g, (0.0, 0.0)) for g in p]), merged.offsets[pid])
            for pid, p in sorted(parts.items())]
    raw = [(g, merged.offsets[pid]) for pid, grids in sorted(maps.items()) for g in grids]
    want = fill_unknown(fuse(laid), fuse(raw))
    assert merged.grid.origin == want.origin
    assert np.array_equal(merged.grid.data, want.data)
    assert merged.changed is None  # no memo: painted whole


def _reads_cells(part: OccupancyGrid, base: OccupancyGrid,
                 est: tuple[float, float]) -> tuple[float, float]:
    """A refinement whose answer turns on every cell it reads: reusing an answer after
    those cells changed would show in the placements (and it moves places often, so the
    building is mostly painted whole)."""
    h = zlib.crc32(part.data.tobytes() + base.data.tobytes() + repr(base.origin).encode())
    return (est[0] + 0.04 * (h % 4), est[1] - 0.03 * (h // 4 % 3))


@pytest.mark.parametrize("matching", [True, False], ids=["by-matching", "reads-cells"])
def test_a_memo_gives_the_merge_from_scratch_at_every_step(matching: bool) -> None:
    maps = {i: _room() for i in range(1, ROOMS + 1)}
    keys = {i: (i, 0) for i in maps}
    gateways = _row_gateways(ROOMS)
    memo = MergeMemo()
    budget = 20_000  # cells: the row grown east fits, a room 20 m long does not
    refine = refine_by_matching() if matching else _reads_cells

    def merge(memo_: MergeMemo | None) -> Merged:
        return merge_building(maps, gateways, 1, refine, RES, budget, memo=memo_,
                              keys=keys if memo_ is not None else None)

    _assert_same(merge(memo), merge(None))
    # (place, its new map, whether the building's lattice stays: patched when matching,
    # which leaves these good links as they are)
    steps: list[tuple[int, OccupancyGrid, bool]] = [
        # a wall by room 2's east side: in room 3's window
        (2, _with_wall(maps[2], 0.9, 0.0), True),
        # a wall by room 2's west side: out of room 3's window
        (2, _with_wall(maps[2], -0.9, -0.4), True),
        # room 4 smaller: its old cells must go
        (4, OccupancyGrid(maps[4].data[:-5].copy(), RES, maps[4].origin), True),
        # room 5 reaching 3 m further east: the building grows (painted whole)
        (5, OccupancyGrid(np.pad(maps[5].data, ((0, 0), (0, 30)), constant_values=FREE), RES,
                          maps[5].origin), False),
        # room 3 reaching 20 m north: rooms 4 and 5 would stretch the building past the
        # budget, so they are left out
        (3, OccupancyGrid(np.pad(maps[3].data, ((0, 200), (0, 0)), constant_values=FREE), RES,
                          maps[3].origin), False),
        # and back
        (3, _with_wall(_room(), 0.5, 0.5), False),
        # a wall in the root's middle: out of room 2's window (room 2 reads the cells it read)
        (1, _with_wall(maps[1], 0.0, -0.8), True),
    ]
    for k, (pid, grid, stays) in enumerate(steps):
        maps[pid] = grid
        keys[pid] = (pid, k + 1)
        before = (memo.refines, memo.same_cells, memo.patched)
        got, want = merge(memo), merge(None)
        _assert_same(got, want)
        assert set(want.left_out) == ({4, 5} if k == 4 else set())
        if matching:
            assert memo.patched == before[2] + stays
            # not every placement is matched again
            assert memo.refines - before[0] < ROOMS - 1
        assert (got.changed is not None) == (memo.patched > before[2])
        if got.changed is not None:
            assert got.since is not None and got.changed
            # only the changed windows differ from the last answer
            outside = np.ones(got.grid.data.shape, dtype=bool)
            for r0, r1, c0, c1 in got.changed:
                outside[r0:r1, c0:c1] = False
            assert np.array_equal(got.grid.data[outside], got.since[outside])
    # the last step: room 2's refinement answered by the cells it read, not matched again
    assert memo.same_cells == before[1] + 1 and memo.refines == before[0]
    assert memo.reused > 0 and memo.patched > 0
