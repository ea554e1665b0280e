"""Properties of the mapping core: frontiers, the spiral, smoothing, centroid, gateways,
planning, the sonar model's persistent occupancy, and the accuracy metric's end points."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import ndimage

from aike_agent.mapping.cleanup import (
    SMOOTHING_CELLS,
    centroid,
    clean_map,
    crop_known,
    fill_speckle,
    recentre,
    smooth_walls,
)
from aike_agent.mapping.frontier import frontier_cells, frontier_clusters, spiral, spiral_search
from aike_agent.mapping.gateways import (
    MAX_WIDTH_M,
    PAPER_MAX_WIDTH_M,
    find_gateways,
    narrow_mask,
)
from aike_agent.mapping.local_grid import LOCAL_SIZE_M, apply_scan, local_window
from aike_agent.mapping.planning import astar, free_space, reachable, simplify
from aike_agent.robot.base import ScanRay, scan_full_turn
from aike_agent.robot.sim import SimRobot
from shared.accuracy import accuracy
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.rosmap import load_world
from shared.world import World

CELLS = np.array([FREE, UNKNOWN, OCCUPIED], dtype=np.float32)
PROPS = settings(max_examples=60, deadline=None)


def trinary(max_side: int = 24, min_side: int = 1) -> st.SearchStrategy[np.ndarray]:
    """Random trinary grids (rows, cols) of float32 0 / 0.5 / 1."""
    shapes = hnp.array_shapes(min_dims=2, max_dims=2, min_side=min_side, max_side=max_side)
    return hnp.arrays(np.float32, shapes, elements=st.sampled_from([FREE, UNKNOWN, OCCUPIED]))


def bool_grids(max_side: int = 16) -> st.SearchStrategy[np.ndarray]:
    shapes = hnp.array_shapes(min_dims=2, max_dims=2, min_side=2, max_side=max_side)
    return hnp.arrays(np.bool_, shapes, elements=st.booleans())


def is_trinary(data: np.ndarray) -> bool:
    return bool(np.isin(data, CELLS).all())


def neighbours4(data: np.ndarray, r: int, c: int) -> list[float | None]:
    """The 4-neighbours' values, None for those off the grid."""
    rows, cols = data.shape
    out: list[float | None] = []
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        rr, cc = r + dr, c + dc
        out.append(float(data[rr, cc]) if 0 <= rr < rows and 0 <= cc < cols else None)
    return out


# ------------------------------------------------------------------------------------------
# frontiers and the spiral


@PROPS
@given(trinary())
def test_every_frontier_cell_is_free_and_touches_unknown(data: np.ndarray) -> None:
    mask = frontier_cells(data)
    for r, c in np.argwhere(mask):
        assert data[r, c] == FREE
        # off the map counts as unknown: the map's edge is unexplored
        assert any(v is None or v == UNKNOWN for v in neighbours4(data, r, c))


@PROPS
@given(trinary())
def test_every_free_cell_touching_unknown_is_a_frontier(data: np.ndarray) -> None:
    mask = frontier_cells(data)
    for r, c in np.argwhere(data == FREE):
        if UNKNOWN in neighbours4(data, r, c):
            assert mask[r, c]


@PROPS
@given(trinary(), st.data())
def test_blocked_cells_are_never_frontiers(data: np.ndarray, draw: st.DataObject) -> None:
    blocked = draw.draw(hnp.arrays(np.bool_, data.shape, elements=st.booleans()))
    mask = frontier_cells(data, blocked)
    assert not (mask & blocked).any()
    assert ((mask | blocked) >= frontier_cells(data)).all()  # nothing else is lost


@PROPS
@given(trinary(), st.integers(1, 5))
def test_frontier_clusters_partition_the_big_8_connected_groups(
    data: np.ndarray, min_cells: int
) -> None:
    mask = frontier_cells(data)
    clusters = frontier_clusters(mask, min_cells)
    seen = np.zeros_like(mask)
    for cl in clusters:
        assert len(cl) >= min_cells
        assert mask[cl[:, 0], cl[:, 1]].all()
        assert not seen[cl[:, 0], cl[:, 1]].any()  # disjoint
        seen[cl[:, 0], cl[:, 1]] = True
    # what is left out are whole 8-connected groups smaller than min_cells
    labels, n = ndimage.label(mask & ~seen, structure=np.ones((3, 3), dtype=bool))
    full, _ = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    for k in range(1, n + 1):
        part = labels == k
        whole = full == full[np.argwhere(part)[0][0], np.argwhere(part)[0][1]]
        assert (part == whole).all()
        assert part.sum() < min_cells


@PROPS
@given(st.integers(1, 14), st.integers(1, 14), st.data())
def test_spiral_visits_each_cell_once_ring_by_ring(
    rows: int, cols: int, draw: st.DataObject
) -> None:
    r0 = draw.draw(st.integers(0, rows - 1))
    c0 = draw.draw(st.integers(0, cols - 1))
    cells = list(spiral((r0, c0), (rows, cols)))
    assert cells[0] == (r0, c0)
    assert len(cells) == rows * cols
    assert set(cells) == {(r, c) for r in range(rows) for c in range(cols)}
    rings = [max(abs(r - r0), abs(c - c0)) for r, c in cells]
    assert rings == sorted(rings)


@PROPS
@given(bool_grids(), st.data())
def test_spiral_search_finds_the_first_mask_cell_on_the_spiral(
    mask: np.ndarray, draw: st.DataObject
) -> None:
    rows, cols = mask.shape
    centre = (draw.draw(st.integers(0, rows - 1)), draw.draw(st.integers(0, cols - 1)))
    expected = next((rc for rc in spiral(centre, mask.shape) if mask[rc]), None)
    assert spiral_search(mask, centre) == expected


def test_spiral_search_respects_accept() -> None:
    mask = np.zeros((9, 9), dtype=bool)
    mask[4, 5] = mask[1, 1] = True
    accept = np.ones_like(mask)
    assert spiral_search(mask, (4, 4)) == (4, 5)
    accept[4, 5] = False
    assert spiral_search(mask, (4, 4), accept) == (1, 1)
    assert spiral_search(np.zeros_like(mask), (4, 4)) is None


# ------------------------------------------------------------------------------------------
# cleanup: smoothing, speckle, centroid


def _brute_force_fill(occ: np.ndarray, threshold: int) -> np.ndarray:
    """Non-occupied cells in a row or column run of at most ``threshold`` cells that has an
    occupied cell at each end."""
    fill = np.zeros_like(occ)
    for grid, out in ((occ, fill), (occ.T, fill.T)):
        for r in range(grid.shape[0]):
            c = 0
            while c < grid.shape[1]:
                if grid[r, c]:
                    c += 1
                    continue
                start = c
                while c < grid.shape[1] and not grid[r, c]:
                    c += 1
                if start > 0 and c < grid.shape[1] and c - start <= threshold:
                    out[r, start:c] = True
    return fill


@PROPS
@given(trinary(), st.integers(1, 4))
def test_smoothing_never_loses_an_occupied_cell_and_stays_trinary(
    data: np.ndarray, threshold: int
) -> None:
    grid = OccupancyGrid(data.copy(), 0.1)
    out = smooth_walls(grid, threshold)
    assert is_trinary(out.data)
    assert (out.data[data == OCCUPIED] == OCCUPIED).all()
    changed = out.data != data
    assert (out.data[changed] == OCCUPIED).all()  # it only ever adds wall
    assert (grid.data == data).all()  # the input is left alone


@PROPS
@given(trinary(), st.integers(1, 4))
def test_smoothing_fills_exactly_the_short_gaps_between_walls(
    data: np.ndarray, threshold: int
) -> None:
    occ = data == OCCUPIED
    out = smooth_walls(OccupancyGrid(data, 0.1), threshold).data == OCCUPIED
    assert (out == (occ | _brute_force_fill(occ, threshold))).all()


@pytest.mark.parametrize("threshold", [1, 2, 3, 4])
@pytest.mark.parametrize("shape", [(1, 1), (1, 3), (3, 1), (2, 4), (5, 2)])
def test_smoothing_works_on_grids_narrower_than_a_gap(
    shape: tuple[int, int], threshold: int
) -> None:
    data = np.full(shape, FREE, dtype=np.float32)
    data[0, 0] = OCCUPIED
    data[-1, -1] = OCCUPIED
    out = smooth_walls(OccupancyGrid(data, 0.1), threshold).data
    occ = data == OCCUPIED
    assert ((out == OCCUPIED) == (occ | _brute_force_fill(occ, threshold))).all()


def test_smoothing_closes_a_two_cell_hole_but_not_a_wider_one() -> None:
    data = np.full((5, 20), FREE, dtype=np.float32)
    data[2, :] = OCCUPIED
    data[2, 4 : 4 + SMOOTHING_CELLS] = FREE  # a sensor hole
    data[2, 10 : 10 + SMOOTHING_CELLS + 1] = FREE  # a real opening
    out = smooth_walls(OccupancyGrid(data, 0.1)).data
    assert (out[2, 4 : 4 + SMOOTHING_CELLS] == OCCUPIED).all()
    assert (out[2, 10 : 10 + SMOOTHING_CELLS + 1] == FREE).all()


@PROPS
@given(trinary())
def test_speckle_fill_only_turns_unknown_into_free(data: np.ndarray) -> None:
    out = fill_speckle(OccupancyGrid(data.copy(), 0.1)).data
    assert is_trinary(out)
    changed = out != data
    assert (data[changed] == UNKNOWN).all() and (out[changed] == FREE).all()
    assert is_trinary(clean_map(OccupancyGrid(data.copy(), 0.1)).data)


def test_speckle_inside_free_space_becomes_free_but_an_unknown_region_stays() -> None:
    data = np.full((20, 20), FREE, dtype=np.float32)
    data[5, 5] = UNKNOWN  # one-cell speckle
    data[12:18, 12:18] = UNKNOWN  # an unexplored region, too big to be speckle
    out = fill_speckle(OccupancyGrid(data, 0.1)).data
    assert out[5, 5] == FREE
    assert (out[12:18, 12:18] == UNKNOWN).all()


origins = st.tuples(st.floats(-50, 50), st.floats(-50, 50))


@PROPS
@given(trinary(min_side=1), origins, st.sampled_from([0.05, 0.1, 0.2]))
def test_centroid_of_a_recentred_map_is_the_origin(
    data: np.ndarray, origin: tuple[float, float], res: float
) -> None:
    grid = OccupancyGrid(data, res, origin)
    moved = recentre(grid)
    cx, cy = centroid(moved)
    assert abs(cx) <= res / 2 and abs(cy) <= res / 2
    assert (moved.data == grid.data).all() and moved.resolution_m == res


@PROPS
@given(trinary(min_side=1), origins, st.tuples(st.integers(-20, 20), st.integers(-20, 20)))
def test_centroid_moves_with_the_map(
    data: np.ndarray, origin: tuple[float, float], shift: tuple[int, int]
) -> None:
    res = 0.1
    a = OccupancyGrid(data, res, origin)
    b = OccupancyGrid(data, res, (origin[0] + shift[0] * res, origin[1] + shift[1] * res))
    (ax, ay), (bx, by) = centroid(a), centroid(b)
    assert bx - ax == pytest.approx(shift[0] * res, abs=1e-6)
    assert by - ay == pytest.approx(shift[1] * res, abs=1e-6)


def test_centroid_is_the_centre_of_the_walls_bounding_box() -> None:
    data = np.full((30, 40), UNKNOWN, dtype=np.float32)
    data[5:25, 10:30] = FREE
    data[5, 10:30] = data[24, 10:30] = OCCUPIED
    data[5:25, 10] = data[5:25, 29] = OCCUPIED
    data[2, 2] = FREE  # free cells outside the walls do not move it
    grid = OccupancyGrid(data, 0.1, (-1.0, -2.0))
    # walls span columns 10..29 and rows 5..24: the centre is cell (14.5, 19.5)
    assert centroid(grid) == pytest.approx((-1.0 + 20.0 * 0.1, -2.0 + 15.0 * 0.1))


@PROPS
@given(trinary(min_side=1), st.integers(0, 4))
def test_crop_keeps_every_known_cell_in_place(data: np.ndarray, margin: int) -> None:
    grid = OccupancyGrid(data, 0.1, (1.0, -2.0))
    out = crop_known(grid, margin)
    for r, c in np.argwhere(data != UNKNOWN):
        x, y = grid.cell_to_world(r, c)
        rr, cc = out.world_to_cell(x, y)
        assert out.in_bounds(rr, cc) and out.data[rr, cc] == data[r, c]


# ------------------------------------------------------------------------------------------
# gateways

RES = 0.1
N_CELLS = 60


def room_with_wall(gap_cells: int, vertical: bool = False, thick: int = 1) -> OccupancyGrid:
    """Free space split by a wall at row 30 (or column 30) with a gap centred on cell 30."""
    data = np.full((N_CELLS, N_CELLS), FREE, dtype=np.float32)
    data[30 : 30 + thick, 5:55] = OCCUPIED
    a = 30 - gap_cells // 2
    data[30 : 30 + thick, a : a + gap_cells] = FREE
    return OccupancyGrid(data.T.copy() if vertical else data, RES, (0.0, 0.0))


@pytest.mark.parametrize("vertical", [False, True])
@pytest.mark.parametrize("thick", [1, 2])
def test_a_0_8_m_gap_in_a_wall_is_one_gateway_of_that_width_at_the_gap(
    vertical: bool, thick: int
) -> None:
    grid = room_with_wall(8, vertical, thick)
    gws = find_gateways(grid)
    assert len(gws) == 1
    g = gws[0]
    assert g.width == pytest.approx(0.8, abs=1e-6)
    # the gap spans cells 26..33 along the wall: its centre lies at 3.0 m along the wall
    along, across = (g.y, g.x) if vertical else (g.x, g.y)
    assert along == pytest.approx(3.0, abs=RES / 2)
    assert 3.0 - 1e-6 <= across <= 3.0 + thick * RES + 1e-6  # inside the wall's thickness
    assert g.axis == ("y" if vertical else "x")
    assert g.horizontal is (not vertical)
    # its cells are the gap itself, all free
    assert g.cells and all(grid.data[r, c] == FREE for r, c in g.cells)
    assert len(g.cells) == 8 * thick


@pytest.mark.parametrize("vertical", [False, True])
def test_a_1_5_m_gap_is_a_gateway_but_not_under_the_papers_rule(vertical: bool) -> None:
    # issue 9: double doors and archways up to 3 m are gateways; the paper's are 0.5-1.1 m
    gws = find_gateways(room_with_wall(15, vertical))
    assert len(gws) == 1 and gws[0].width == pytest.approx(1.5, abs=1e-6)
    assert find_gateways(room_with_wall(15, vertical), max_width_m=PAPER_MAX_WIDTH_M) == []


def test_a_gap_wider_than_the_widest_gateway_is_none() -> None:
    assert 3.5 > MAX_WIDTH_M
    assert find_gateways(room_with_wall(35)) == []
    assert find_gateways(room_with_wall(35, vertical=True)) == []


def test_a_doorway_with_a_few_unseen_cells_is_still_one_gateway() -> None:
    # a sonar's specular miss at a jamb leaves cells of the opening unknown: it stays open
    grid = room_with_wall(10)
    grid.data[30, 26] = UNKNOWN
    gws = find_gateways(grid)
    assert len(gws) == 1 and gws[0].width == pytest.approx(1.0, abs=1e-6)
    assert 0.0 < gws[0].confidence < 1.0


def test_a_sensor_hole_as_small_as_the_smoothing_threshold_is_no_gateway() -> None:
    assert find_gateways(room_with_wall(SMOOTHING_CELLS)) == []


def test_a_wall_without_a_gap_is_no_gateway() -> None:
    data = np.full((N_CELLS, N_CELLS), FREE, dtype=np.float32)
    data[30, :] = OCCUPIED
    assert find_gateways(OccupancyGrid(data, RES)) == []


@pytest.mark.parametrize("gap_cells", [6, 8, 10])
def test_a_gap_between_a_free_standing_block_and_a_wall_is_no_gateway(gap_cells: int) -> None:
    # a wall running north-south (two cells thick, unexplored beyond), and a 0.5 m block
    # standing free in the room, gap_cells from it: a passage, not a doorway
    data = np.full((N_CELLS, N_CELLS), FREE, dtype=np.float32)
    data[:, :3] = UNKNOWN
    data[:, 3:5] = OCCUPIED
    b0 = 5 + gap_cells
    data[27:32, b0 : b0 + 5] = OCCUPIED
    assert gap_cells * RES <= MAX_WIDTH_M
    assert find_gateways(OccupancyGrid(data, RES)) == []


def stepped_wall(gap_cells: int, vertical: bool = False) -> OccupancyGrid:
    """Free space split by a wall drawn a cell apart either side of its gap: row 30 west of
    the gap (columns 5 .. a-1), row 31 east of it (a+gap .. 54), the gap centred on cell 30
    (as a robot's belief, drifted by a cell between the scans that drew the two pieces)."""
    data = np.full((N_CELLS, N_CELLS), FREE, dtype=np.float32)
    a = 30 - gap_cells // 2
    data[30, 5:a] = OCCUPIED
    data[31, a + gap_cells : 55] = OCCUPIED
    return OccupancyGrid(data.T.copy() if vertical else data, RES, (0.0, 0.0))


@pytest.mark.parametrize("vertical", [False, True])
@pytest.mark.parametrize("gap_cells", [6, 8, 10])
def test_a_door_in_a_wall_stepped_a_cell_is_a_gateway_with_stepped_jambs(
    vertical: bool, gap_cells: int
) -> None:
    # no one row shows the gap between jambs: the row of the west piece runs on free east of
    # the gap, the row of the east piece free west of it (the paper's rule finds nothing)
    grid = stepped_wall(gap_cells, vertical)
    assert find_gateways(grid) == []
    gws = find_gateways(grid, stepped=True)
    assert len(gws) == 1, gws
    g = gws[0]
    assert g.width == pytest.approx(gap_cells * RES, abs=1e-6)
    along, across = (g.y, g.x) if vertical else (g.x, g.y)
    assert along == pytest.approx(3.0, abs=RES / 2 + 1e-6)
    assert 3.0 - 1e-6 <= across <= 3.2 + 1e-6  # between the two pieces' rows
    assert g.axis == ("y" if vertical else "x")


@pytest.mark.parametrize("vertical", [False, True])
def test_stepped_jambs_leave_a_door_in_a_straight_wall_as_it_was(vertical: bool) -> None:
    # the gap of a straight wall is read on its own row, with or without the step rule
    for thick in (1, 2):
        grid = room_with_wall(8, vertical, thick)
        plain, stepped = find_gateways(grid), find_gateways(grid, stepped=True)
        assert [(g.x, g.y, g.width, g.cells) for g in stepped] == [
            (g.x, g.y, g.width, g.cells) for g in plain
        ]
    assert find_gateways(room_with_wall(SMOOTHING_CELLS, vertical), stepped=True) == []
    assert find_gateways(room_with_wall(35, vertical), stepped=True) == []


def test_narrow_mask_marks_the_doorway_but_not_the_open_room() -> None:
    grid = room_with_wall(8)
    mask = narrow_mask(grid)
    assert mask[30, 26:34].all()
    assert not mask[10, :].any() and not mask[50, :].any()
    assert (grid.data[mask] == FREE).all()


# ------------------------------------------------------------------------------------------
# planning


def _dijkstra_cost(space: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    """Reference shortest 8-connected path cost without corner cutting."""
    rows, cols = space.shape
    best = {start: 0.0}
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) == goal:
            return d
        if d > best[(r, c)]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nr, nc = r + dr, c + dc
                if (
                    (dr, dc) == (0, 0)
                    or not (0 <= nr < rows and 0 <= nc < cols)
                    or not space[nr, nc]
                ):
                    continue
                if dr and dc and not (space[r, nc] and space[nr, c]):
                    continue
                nd = d + (math.sqrt(2.0) if dr and dc else 1.0)
                if nd < best.get((nr, nc), math.inf):
                    best[(nr, nc)] = nd
                    heapq.heappush(heap, (nd, (nr, nc)))
    return math.inf


def path_cost(path: list[tuple[int, int]]) -> float:
    return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(path, path[1:], strict=False))


@settings(max_examples=80, deadline=None)
@given(
    hnp.arrays(np.bool_, (12, 12), elements=st.sampled_from([True, True, True, False])), st.data()
)
def test_astar_path_is_8_connected_in_free_space_without_corner_cutting(
    space: np.ndarray, draw: st.DataObject
) -> None:
    cells = st.tuples(st.integers(0, 11), st.integers(0, 11))
    start, goal = draw.draw(cells), draw.draw(cells)
    path = astar(space, start, goal)
    four, _ = ndimage.label(space)  # with no corner cutting, 8-moves are two 4-moves
    connected = bool(space[start] and space[goal] and four[start] == four[goal])
    if path is None:
        assert not connected
        return
    assert connected
    assert path[0] == start and path[-1] == goal
    for (r0, c0), (r1, c1) in zip(path, path[1:], strict=False):
        assert max(abs(r1 - r0), abs(c1 - c0)) == 1
        assert space[r1, c1]
        if r1 != r0 and c1 != c0:
            assert space[r0, c1] and space[r1, c0]  # both cells beside a diagonal are free
    assert all(space[rc] for rc in path)
    assert path_cost(path) == pytest.approx(_dijkstra_cost(space, start, goal))


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(np.bool_, (12, 12), elements=st.sampled_from([True, True, True, False])), st.data()
)
def test_simplified_path_keeps_its_ends_and_is_a_subsequence(
    space: np.ndarray, draw: st.DataObject
) -> None:
    cells = st.tuples(st.integers(0, 11), st.integers(0, 11))
    path = astar(space, draw.draw(cells), draw.draw(cells))
    if path is None:
        return
    short = simplify(path, space)
    assert short[0] == path[0] and short[-1] == path[-1]
    idx = [path.index(p) for p in short]
    assert idx == sorted(idx)


@PROPS
@given(trinary(max_side=20, min_side=2), st.sampled_from([0.1, 0.2, 0.3]))
def test_free_space_is_free_and_clear_of_walls(data: np.ndarray, clearance: float) -> None:
    grid = OccupancyGrid(data, 0.1)
    space = free_space(grid, clearance=clearance)
    occ = np.argwhere(data == OCCUPIED)
    for r, c in np.argwhere(space):
        assert data[r, c] == FREE
        if len(occ):
            nearest = np.hypot(occ[:, 0] - r, occ[:, 1] - c).min() * 0.1
            assert nearest >= clearance - 1e-9


@settings(max_examples=40, deadline=None)
@given(bool_grids(max_side=8), st.data())
def test_reachable_is_where_astar_can_go_from_the_start(
    space: np.ndarray, draw: st.DataObject
) -> None:
    start = (
        draw.draw(st.integers(0, space.shape[0] - 1)),
        draw.draw(st.integers(0, space.shape[1] - 1)),
    )
    reach = reachable(space, start)
    if not space[start]:
        assert not reach.any()
        return
    assert reach[start] and (space[reach]).all()
    for r, c in np.ndindex(*space.shape):
        assert bool(reach[r, c]) == (astar(space, start, (r, c)) is not None), (r, c)


# ------------------------------------------------------------------------------------------
# the sonar model: persistent occupancy and the 2 m local grid


rays_st = st.lists(
    st.builds(
        ScanRay,
        x=st.floats(-0.3, 0.3),
        y=st.floats(-0.3, 0.3),
        bearing=st.floats(-math.pi, math.pi),
        range_m=st.one_of(st.none(), st.floats(0.1, 5.0)),
    ),
    max_size=40,
)


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(np.float32, (40, 40), elements=st.sampled_from([FREE, UNKNOWN, OCCUPIED])), rays_st
)
def test_apply_scan_never_clears_an_occupied_cell(data: np.ndarray, rays: list[ScanRay]) -> None:
    grid = OccupancyGrid(data.copy(), 0.1, (-2.0, -2.0))
    apply_scan(grid, 0.0, 0.0, rays)
    out = grid.data
    assert is_trinary(out)
    assert (out[data == OCCUPIED] == OCCUPIED).all()
    assert (data[out == UNKNOWN] == UNKNOWN).all()  # known cells never become unknown
    # nothing outside the 2 m local grid changes
    window = local_window(grid, 0.0, 0.0)
    outside = np.ones(data.shape, dtype=bool)
    outside[window] = False
    assert (out[outside] == data[outside]).all()


def test_local_grid_is_2_m_square_centred_on_the_robot() -> None:
    grid = OccupancyGrid.unknown(100, 100, 0.1, (-5.0, -5.0))
    rs, cs = local_window(grid, 0.05, 0.05)
    side = round(LOCAL_SIZE_M / 0.1)
    assert (rs.stop - rs.start, cs.stop - cs.start) == (side, side)
    assert rs.start <= 50 < rs.stop and cs.start <= 50 < cs.stop
    # clipped at the map's edge
    rs, cs = local_window(grid, -4.95, -4.95)
    assert rs.start == 0 and cs.start == 0 and rs.stop - rs.start < side


def _small_room() -> World:
    """A 1.6 m square room with 0.1 m walls, world resolution 0.05 m, origin at the wall."""
    occ = np.ones((36, 36), dtype=bool)
    occ[2:-2, 2:-2] = False
    return World(occ, 0.05, (-0.1, -0.1))


def test_one_scan_in_a_small_room_maps_its_walls_and_frees_its_inside() -> None:
    world = _small_room()
    robot = SimRobot(world, start=(0.8, 0.8), noise="none")
    grid = OccupancyGrid.unknown(60, 60, 0.1, (-3.0, -3.0))  # robot frame: start at (0, 0)
    before = grid.data.copy()
    rays = scan_full_turn(robot)
    pose = robot.odometry()
    apply_scan(grid, pose.x, pose.y, rays)
    # the floor around the robot is free (its sonars sit on its rim and look outward, so the
    # cells under the body itself are not seen: cleanup fills that hole as speckle)
    r0, c0 = grid.world_to_cell(0.0, 0.0)
    rr, cc = np.mgrid[0 : grid.rows, 0 : grid.cols]
    dist_m = np.hypot(rr - r0 - 0.5, cc - c0 - 0.5) * 0.1
    assert (grid.data[(dist_m > 0.25) & (dist_m < 0.6)] == FREE).all()
    assert (clean_map(grid).data[r0 - 3 : r0 + 4, c0 - 3 : c0 + 4] == FREE).all()
    # the mid-points of the four wall faces (0.8 m away, robot frame) are occupied
    for x, y in ((0.85, 0.0), (-0.85, 0.0), (0.0, 0.85), (0.0, -0.85)):
        assert grid.data[grid.world_to_cell(x, y)] == OCCUPIED, (x, y)
    # nothing beyond the walls is marked free
    r_out, c_out = grid.world_to_cell(0.0, 1.05)
    assert grid.data[r_out, c_out] != FREE
    # and the scan changed cells only inside the local grid
    changed = grid.data != before
    window = local_window(grid, pose.x, pose.y)
    inside = np.zeros(changed.shape, dtype=bool)
    inside[window] = True
    assert not (changed & ~inside).any()


# ------------------------------------------------------------------------------------------
# the accuracy metric's end points


def _perfect_map(world: World, start: tuple[float, float], res: float) -> OccupancyGrid:
    """The world on a ``res`` lattice in the robot frame (a cell corner at the start), a cell
    occupied when any part of it (of positive area) is wall or lies off the world: computed
    exactly, pixel ranges per cell, not by sampling."""
    wr = world.resolution_m
    margin = int(math.ceil(max(world.width_m, world.height_m) / res)) + 1
    n = 2 * margin
    origin = (-margin * res, -margin * res)  # robot frame
    rows, cols = world.occupied.shape
    padded = np.pad(world.occupied, 1, constant_values=True)  # off the world is wall

    def pixel_span(lo_m: float, hi_m: float, o: float, size: int) -> tuple[int, int]:
        a = math.floor((lo_m - o) / wr + 1e-9)
        b = math.ceil((hi_m - o) / wr - 1e-9) - 1
        return min(max(a, -1), size) + 1, min(max(b, -1), size) + 1  # indices into padded

    ox, oy = world.origin
    cspan = [
        pixel_span(start[0] + origin[0] + j * res, start[0] + origin[0] + (j + 1) * res, ox, cols)
        for j in range(n)
    ]
    rspan = [
        pixel_span(start[1] + origin[1] + i * res, start[1] + origin[1] + (i + 1) * res, oy, rows)
        for i in range(n)
    ]
    data = np.empty((n, n), dtype=np.float32)
    for i, (r0, r1) in enumerate(rspan):
        band = padded[r0 : r1 + 1].any(axis=0)
        for j, (c0, c1) in enumerate(cspan):
            data[i, j] = OCCUPIED if band[c0 : c1 + 1].any() else FREE
    return OccupancyGrid(data, res, origin)


def _box(origin: tuple[float, float]) -> World:
    """A 3 x 2 m room with 0.15 m walls at 0.05 m per pixel."""
    occ = np.ones((46, 66), dtype=bool)
    occ[3:-3, 3:-3] = False
    return World(occ, 0.05, origin)


@pytest.mark.parametrize("name", ["gateway", "l-place", "complex"])
def test_accuracy_of_a_perfect_map_is_one(name: str) -> None:
    world = load_world(name)
    start = world.default_start
    assert start is not None
    grid = _perfect_map(world, start, 0.1)
    acc, cov = accuracy(grid, world, start)
    assert acc == pytest.approx(1.0)
    assert cov == pytest.approx(1.0)


@pytest.mark.parametrize(
    "offset_px",
    [(0.0, 0.0), (0.5, 0.5), (0.5 + 1e-6, 0.5 + 1e-6), (0.3, 0.7)],
    ids=["corner", "centre", "near-centre", "anywhere"],
)
def test_accuracy_of_a_perfect_map_is_one_wherever_the_start_sits_in_a_pixel(
    offset_px: tuple[float, float],
) -> None:
    # floor plans put the start at a pixel's centre (tests/floorplans.py), users anywhere:
    # the truth is "a cell is occupied when any part of it is wall" in every case
    world = _box((0.0137, -0.0071))
    start = (
        world.origin[0] + (20 + offset_px[0]) * world.resolution_m,
        world.origin[1] + (20 + offset_px[1]) * world.resolution_m,
    )
    grid = _perfect_map(world, start, 0.1)
    acc, cov = accuracy(grid, world, start)
    assert acc == pytest.approx(1.0)
    assert cov == pytest.approx(1.0)


def test_accuracy_of_a_perfect_map_shifted_by_a_cell_is_still_one() -> None:
    world = load_world("gateway")
    start = world.default_start
    assert start is not None
    grid = _perfect_map(world, start, 0.1)
    moved = OccupancyGrid(grid.data, 0.1, (grid.origin[0] + 0.1, grid.origin[1] - 0.1))
    assert accuracy(moved, world, start)[0] == pytest.approx(1.0)  # the best fit undoes it


def test_accuracy_of_an_all_unknown_map_is_zero() -> None:
    world = load_world("gateway")
    start = world.default_start
    assert start is not None
    grid = OccupancyGrid.unknown(80, 80, 0.1, (-4.0, -4.0))
    assert accuracy(grid, world, start) == (0.0, 0.0)


def test_accuracy_of_an_inverted_map_is_low() -> None:
    world = load_world("gateway")
    start = world.default_start
    assert start is not None
    grid = _perfect_map(world, start, 0.1)
    inverted = OccupancyGrid(
        np.where(grid.data == FREE, OCCUPIED, FREE).astype(np.float32), 0.1, grid.origin
    )
    # worse than a coin toss (0.5, the score of a map guessed cell by cell): free and
    # occupied swapped agree with the truth only where the best of the shifts within two
    # cells lines a wall's edge up by chance (0.147 at this commit)
    assert accuracy(inverted, world, start)[0] < 0.5
