"""DetermineMoveDirection, paper Figure 7: each rule on its own, on hand-built grids.

The rule (``choose``) is tested on DirectionInfo lists; Range and Distance (``direction_info``)
on small OccupancyGrids; ``determine_move_direction`` puts the two together.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aike_agent.mapping.direction import (
    BODY_RADIUS_M,
    HALF_WIDTH_M,
    ORDER,
    STEP_M,
    TERMINAL,
    Direction,
    DirectionInfo,
    choose,
    determine_move_direction,
    direction_info,
)
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

N, E, S, W = Direction.NORTH, Direction.EAST, Direction.SOUTH, Direction.WEST
RES_M = 0.1
SIZE = 61  # cells a side; the robot sits on the centre cell
CENTRE = SIZE // 2
#: the robot's world position: the centre of the centre cell
X0 = Y0 = (CENTRE + 0.5) * RES_M
HALF = int(round(HALF_WIDTH_M / RES_M))  # corridor half-width in cells
BLOCK = int(math.ceil((STEP_M + BODY_RADIUS_M) / RES_M))  # the Range block's depth in cells


def info(d: Direction, in_range: bool = True, distance_m: float = 1.0) -> DirectionInfo:
    return DirectionInfo(d, in_range, distance_m)


def free_grid() -> OccupancyGrid:
    return OccupancyGrid(np.full((SIZE, SIZE), FREE, dtype=np.float32), RES_M, (0.0, 0.0))


def cell(d: Direction, ahead: int, lateral: int = 0) -> tuple[int, int]:
    """The cell ``ahead`` cells from the robot along ``d``, ``lateral`` cells to its side."""
    dr, dc = d.value
    return CENTRE + dr * ahead + dc * lateral, CENTRE + dc * ahead + dr * lateral


def unknown_beyond(grid: OccupancyGrid, d: Direction, ahead: int) -> None:
    """Everything from ``ahead`` cells along ``d`` onwards is unknown (a half-plane)."""
    if d is N:
        grid.data[CENTRE + ahead :, :] = UNKNOWN
    elif d is S:
        grid.data[: CENTRE - ahead + 1, :] = UNKNOWN
    elif d is E:
        grid.data[:, CENTRE + ahead :] = UNKNOWN
    else:
        grid.data[:, : CENTRE - ahead + 1] = UNKNOWN


def unknown_at_all(grid: OccupancyGrid, ahead: dict[Direction, int]) -> None:
    for d, k in ahead.items():
        unknown_beyond(grid, d, k)


# ------------------------------------------------------------------------------------------
# choose: the decision rule over Range / Distance values


def test_order_is_north_east_south_west() -> None:
    assert ORDER == (N, E, S, W)
    assert [d.opposite for d in ORDER] == [S, W, N, E]


@pytest.mark.parametrize("first", ORDER)
def test_ties_go_to_the_first_in_nesw_order(first: Direction) -> None:
    later = ORDER[ORDER.index(first) :]
    earlier = ORDER[: ORDER.index(first)]
    infos = [info(d, distance_m=1.0) for d in later] + [info(d, in_range=False) for d in earlier]
    assert choose(infos, None) is first


def test_all_equal_picks_north() -> None:
    assert choose([info(d) for d in ORDER], None) is N


def test_farthest_unknown_wins_whatever_its_place_in_the_order() -> None:
    for winner in ORDER:
        infos = [info(d, distance_m=2.5 if d is winner else 1.0) for d in ORDER]
        assert choose(infos, None) is winner


def test_a_direction_out_of_range_is_never_chosen_however_far() -> None:
    infos = [
        info(N, in_range=False, distance_m=9.0),
        info(E, distance_m=0.5),
        info(S, distance_m=0.4),
        info(W, distance_m=0.3),
    ]
    assert choose(infos, None) is E


def test_a_terminal_direction_is_never_chosen() -> None:
    infos = [
        info(N, distance_m=TERMINAL),
        info(E, distance_m=TERMINAL),
        info(S, distance_m=0.2),
        info(W, distance_m=TERMINAL),
    ]
    assert choose(infos, None) is S


@pytest.mark.parametrize("previous", ORDER)
def test_never_back_to_the_previous_location(previous: Direction) -> None:
    # the way back is the farthest and first in order, yet it is not taken
    back = previous.opposite
    infos = [info(d, distance_m=5.0 if d is back else 1.0) for d in ORDER]
    got = choose(infos, previous)
    assert got is not back
    assert got is [d for d in ORDER if d is not back][0]


def test_going_on_in_the_same_direction_is_allowed() -> None:
    infos = [info(d, distance_m=3.0 if d is E else 1.0) for d in ORDER]
    assert choose(infos, E) is E


def test_none_when_nothing_qualifies() -> None:
    assert choose([info(d, in_range=False) for d in ORDER], None) is None
    assert choose([info(d, distance_m=TERMINAL) for d in ORDER], None) is None
    assert choose([], None) is None
    # only the way back is open: no move (the paper then maps once more and searches)
    only_back = [info(S)] + [info(d, in_range=False) for d in (N, E, W)]
    assert choose(only_back, N) is None


# ------------------------------------------------------------------------------------------
# direction_info: Range and Distance on grids


def test_distance_is_to_the_first_unknown_cell_along_the_corridor() -> None:
    grid = free_grid()
    unknown_at_all(grid, {N: 10, E: 15, S: 8, W: 12})
    got = {d: direction_info(grid, X0, Y0, d).distance_m for d in ORDER}
    assert got == pytest.approx({N: 1.0, E: 1.5, S: 0.8, W: 1.2})
    assert all(direction_info(grid, X0, Y0, d).in_range for d in ORDER)


def test_the_maps_edge_counts_as_unknown() -> None:
    grid = free_grid()  # all free: the distance runs to the grid's edge
    for d in ORDER:
        di = direction_info(grid, X0, Y0, d)
        assert di.in_range
        assert di.distance_m == pytest.approx((CENTRE + 1) * RES_M)


def test_an_obstacle_before_the_unknown_makes_the_direction_terminal() -> None:
    grid = free_grid()
    unknown_beyond(grid, N, 20)
    grid.data[cell(N, 12)] = OCCUPIED  # beyond the Range block, before the unknown
    di = direction_info(grid, X0, Y0, N)
    assert di.distance_m == TERMINAL
    assert di.in_range  # the next step itself is clear


def test_an_obstacle_after_the_unknown_does_not_make_it_terminal() -> None:
    grid = free_grid()
    unknown_beyond(grid, N, 12)
    grid.data[cell(N, 15)] = OCCUPIED
    assert direction_info(grid, X0, Y0, N).distance_m == pytest.approx(1.2)


def test_an_obstacle_on_the_same_cross_section_as_the_unknown_is_terminal() -> None:
    grid = free_grid()
    grid.data[cell(N, 14, lateral=-1)] = UNKNOWN
    grid.data[cell(N, 14, lateral=1)] = OCCUPIED
    assert direction_info(grid, X0, Y0, N).distance_m == TERMINAL


def test_the_corridor_is_the_robots_width() -> None:
    for d in ORDER:
        inside = free_grid()
        inside.data[cell(d, 12, lateral=HALF)] = OCCUPIED
        assert direction_info(inside, X0, Y0, d).distance_m == TERMINAL, d
        outside = free_grid()
        outside.data[cell(d, 12, lateral=HALF + 1)] = OCCUPIED
        assert direction_info(outside, X0, Y0, d).distance_m != TERMINAL, d


@pytest.mark.parametrize("d", ORDER)
def test_an_occupied_cell_in_the_block_puts_the_direction_out_of_range(d: Direction) -> None:
    grid = free_grid()
    unknown_beyond(grid, d, 3)  # unknown comes first, so the direction is not terminal...
    grid.data[cell(d, BLOCK, lateral=-HALF)] = OCCUPIED  # ...but the step would hit this
    di = direction_info(grid, X0, Y0, d)
    assert di.distance_m == pytest.approx(0.3)
    assert not di.in_range


def test_an_occupied_cell_just_past_the_block_leaves_the_direction_in_range() -> None:
    grid = free_grid()
    unknown_beyond(grid, N, 3)
    grid.data[cell(N, BLOCK + 1)] = OCCUPIED
    assert direction_info(grid, X0, Y0, N).in_range


def test_the_block_running_off_the_map_is_out_of_range() -> None:
    grid = free_grid()
    near_edge_y = (SIZE - 3 + 0.5) * RES_M  # two cells from the north edge
    di = direction_info(grid, X0, near_edge_y, N)
    assert not di.in_range
    assert di.distance_m == pytest.approx(3 * RES_M)


def test_blocked_cells_count_as_occupied() -> None:
    grid = free_grid()
    unknown_beyond(grid, E, 20)
    blocked = np.zeros(grid.data.shape, dtype=bool)
    blocked[cell(E, 2)] = True  # a gateway of the place, right ahead
    plain = direction_info(grid, X0, Y0, E)
    masked = direction_info(grid, X0, Y0, E, blocked)
    assert plain.in_range and plain.distance_m == pytest.approx(2.0)
    assert not masked.in_range and masked.distance_m == TERMINAL
    assert (grid.data[blocked] == FREE).all()  # the map itself is untouched


# ------------------------------------------------------------------------------------------
# determine_move_direction: the two together


def test_moves_toward_the_farthest_unknown() -> None:
    grid = free_grid()
    unknown_at_all(grid, {N: 10, E: 15, S: 8, W: 12})
    assert determine_move_direction(grid, X0, Y0, None) is E


def test_equal_distances_give_north_then_east_when_north_is_the_way_back() -> None:
    grid = free_grid()
    unknown_at_all(grid, {N: 10, E: 10, S: 10, W: 10})
    assert determine_move_direction(grid, X0, Y0, None) is N
    assert determine_move_direction(grid, X0, Y0, S) is E  # came south: north is back


def test_never_into_an_obstacle_even_toward_the_farthest_unknown() -> None:
    grid = free_grid()
    unknown_at_all(grid, {N: 5, E: 3, S: 3, W: 3})
    grid.data[cell(N, 6)] = OCCUPIED  # past the unknown, but inside the Range block
    assert direction_info(grid, X0, Y0, N).distance_m == pytest.approx(0.5)  # the farthest
    assert determine_move_direction(grid, X0, Y0, None) is E


def test_a_mapped_out_room_gives_no_move() -> None:
    # walls on all four sides with free space between: every direction is terminal
    grid = free_grid()
    for d in ORDER:
        unknown_beyond(grid, d, 15)
    grid.data[CENTRE - 14, :] = OCCUPIED
    grid.data[CENTRE + 14, :] = OCCUPIED
    grid.data[:, CENTRE - 14] = OCCUPIED
    grid.data[:, CENTRE + 14] = OCCUPIED
    assert all(direction_info(grid, X0, Y0, d).distance_m == TERMINAL for d in ORDER)
    assert determine_move_direction(grid, X0, Y0, None) is None


def test_only_the_way_back_open_gives_no_move() -> None:
    grid = free_grid()
    unknown_beyond(grid, S, 10)
    for d in (N, E, W):
        grid.data[cell(d, 2)] = OCCUPIED
    assert determine_move_direction(grid, X0, Y0, None) is S
    assert determine_move_direction(grid, X0, Y0, N) is None


def test_decision_equals_choose_over_direction_info() -> None:
    rng = np.random.default_rng(5)
    for _ in range(30):
        data = rng.choice(
            np.array([FREE, UNKNOWN, OCCUPIED], dtype=np.float32),
            size=(SIZE, SIZE),
            p=[0.9, 0.07, 0.03],
        )
        grid = OccupancyGrid(data, RES_M, (0.0, 0.0))
        previous = [None, *ORDER][int(rng.integers(5))]
        infos = [direction_info(grid, X0, Y0, d) for d in ORDER]
        assert determine_move_direction(grid, X0, Y0, previous) is choose(infos, previous)
