"""The ground-truth reader of ``benchmarks/bench_realmaps.py`` (the IPA room-segmentation
convention) on a small hand-made plan: two rooms, a wall between them with a 1.0 m door, the
door drawn as a dark line across the opening in the ground-truth image; a speck in the second
room's ground truth and a 0.5 m² closet that is too small to be a room."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from shared.grid import FREE, OCCUPIED, OccupancyGrid
from tests.bench_module import load_benchmark

RES = 0.05


def _bench() -> Any:
    return load_benchmark("bench_realmaps")


def _plan() -> tuple[np.ndarray, np.ndarray]:
    """(map, ground truth) grey images, top row first: 120 x 200 px (6 x 10 m)."""
    grey = np.zeros((120, 200), dtype=np.uint8)
    grey[10:110, 10:95] = 255  # west room, 5 x 4.25 m
    grey[10:110, 100:190] = 255  # east room
    grey[50:70, 95:100] = 255  # a 1.0 m door (rows 50-69) through the 5-px wall
    grey[2:8, 2:19] = 255  # a closet: 6 x 17 px = 0.255 m², too small to be a room
    gt = grey.copy()
    gt[50:70, 97] = 0  # the door line, drawn across the opening
    gt[30, 150] = 0  # a 1-px speck in the east room: not a doorway
    return grey, gt


def test_two_rooms_and_one_door_are_read_from_a_hand_made_plan() -> None:
    bench = _bench()
    grey, gt = _plan()
    truth = bench.read_ground_truth(grey, gt, RES)
    assert len(truth.room_ids) == 2
    sizes = sorted(int((truth.rooms == k).sum()) for k in truth.room_ids)
    # the west room takes the door's cells west of the line, the east room those east of it
    assert sizes == [100 * 85 + 20 * 2, 100 * 90 + 20 * 2 - 1]
    assert len(truth.doorways) == 1
    door = truth.doorways[0]
    assert door.width_m == pytest.approx(1.0, abs=RES)
    assert len(door.rooms) == 2 and set(door.rooms) == set(truth.room_ids)
    # the line is vertical at x = 97.5 px; rows 50-69 from the top are y = 2.5..3.5 m
    assert door.centre[0] == pytest.approx(97.5 * RES, abs=1e-6)
    assert door.centre[1] == pytest.approx((120 - 60) * RES, abs=RES)
    assert door.distance_m(97.5 * RES + 0.3, 3.0) == pytest.approx(0.3, abs=1e-6)


def test_rooms_are_the_pixels_white_in_both_images_and_row_zero_is_south() -> None:
    bench = _bench()
    grey, gt = _plan()
    truth = bench.read_ground_truth(grey, gt, RES)
    both = np.flipud((grey > 250) & (gt > 250))
    labelled = truth.rooms > 0
    assert not (labelled & ~both).any()
    # the closet is white in both but below 1 m²: not a room
    closet = np.flipud(np.zeros_like(grey, dtype=bool))
    closet[120 - 8 : 120 - 2, 2:19] = True
    assert both[closet].all() and not labelled[closet].any()


def test_gateways_are_matched_one_to_one_within_half_a_metre_of_the_line() -> None:
    bench = _bench()
    grey, gt = _plan()
    door = bench.read_ground_truth(grey, gt, RES).doorways[0]
    x, y = door.centre
    # two detections near one door: one is right, the other a false positive
    s = bench.match_gateways([(x + 0.1, y), (x - 0.2, y + 0.3), (x + 2.0, y)], [door])
    assert (s.detected, s.true, s.matched) == (3, 1, 1)
    # a detection 0.6 m from the line matches nothing
    assert bench.match_gateways([(x + 0.6, y)], [door]).matched == 0


def test_plan_and_ground_truth_of_different_sizes_are_refused() -> None:
    bench = _bench()
    grey, gt = _plan()
    with pytest.raises(ValueError, match="differ in size"):
        bench.read_ground_truth(grey, gt[:-1], RES)


@pytest.mark.parametrize(
    ("cells", "state"),
    [(0.0, "open"), (0.5, "unseen"), (1.0, "closed")],
)
def test_a_maps_doorway_is_open_unseen_or_closed_as_its_line_shows(
    cells: float, state: str
) -> None:
    """The benchmark reads how a final map shows a true doorway: its line's cells free, unknown
    or wall (a doorway the sonar's echoes at its jambs closed)."""
    bench = _bench()
    grey, gt = _plan()
    door = bench.read_ground_truth(grey, gt, RES).doorways[0]
    # a 0.1 m map around the door, in a frame whose origin lies at world (3, 1)
    data = np.full((60, 80), FREE, dtype=np.float32)
    grid = OccupancyGrid(data, 0.1, (0.0, 0.0))
    offset = (3.0, 1.0)
    for t in np.linspace(0.0, 1.0, 40):
        x = door.a[0] + (door.b[0] - door.a[0]) * t - offset[0]
        y = door.a[1] + (door.b[1] - door.a[1]) * t - offset[1]
        r, c = grid.world_to_cell(x, y)
        data[r, c] = cells
    assert bench.door_state(grid, door, offset) == state
    if state != "open":  # the same line in a map shifted away from it reads free: open
        assert bench.door_state(grid, door, (offset[0] + 1.0, offset[1])) == "open"


def test_scans_outside_the_place_are_those_past_a_doorway_into_another_room() -> None:
    bench = _bench()
    grey, gt = _plan()
    truth = bench.read_ground_truth(grey, gt, RES)
    x_line, y_door = truth.doorways[0].centre
    west = int(truth.rooms[int(y_door / RES), int((x_line - 1.0) / RES)])
    assert west in truth.room_ids
    inside = [(2.0, 3.0), (4.0, 1.0)]  # in the west room
    in_door = [(x_line, y_door)]  # on the doorway's line: less than 0.3 m past the room
    beyond = [(x_line + 0.5, y_door), (7.5, 3.0)]  # in the east room
    off_plan = [(-5.0, 3.0)]
    assert bench.outside_share(truth, west, inside + in_door) == 0.0
    assert bench.outside_share(truth, west, inside + beyond) == pytest.approx(0.5)
    assert bench.outside_share(truth, west, off_plan) == 1.0
    assert bench.outside_share(truth, west, []) == 0.0


def _left_through_the_door(map_of_west_room: Any) -> list[tuple[str, float]]:
    """``crossing_causes`` for a robot that scanned in the hand-made plan's west room, its
    map then ``map_of_west_room(grid, cell)`` (``cell``: world x, y -> row, col), and next
    stood in the east room."""
    from aike_agent.explorer import ExplorationResult, Explorer, StepRecord
    from aike_agent.robot.sim import SimRobot
    from aike_agent.strategies import make_strategy
    from shared.world import World

    bench = _bench()
    grey, gt = _plan()
    truth = bench.read_ground_truth(grey, gt, RES)
    world = World(np.flipud(grey <= 250), RES)
    start = (3.0, 3.0)
    x_line, y_door = truth.doorways[0].centre
    west = int(truth.rooms[int(y_door / RES), int((x_line - 1.0) / RES)])
    explorer = Explorer(SimRobot(world, start, noise="none"), make_strategy("aike"))
    data = explorer.grid.data.copy()

    def cell(x: float, y: float) -> tuple[int, int]:
        return explorer.grid.world_to_cell(x - start[0], y - start[1])

    map_of_west_room(data, cell)
    place = bench.Place("hand", west, "room", 21.0, 5.0, start, "dev")
    trace = []
    for i, (x, y) in enumerate([start, (x_line + 0.8, y_door)]):
        trace.append(StepRecord(i, x - start[0], y - start[1], 0.0, x, y, None, None, 0.0, "t"))
        explorer.snapshots.append(data)
    grid = explorer.grid
    result = ExplorationResult(grid, grid, np.zeros((2, 2)), 1, 1.0, 1.0, [], trace)
    return bench.crossing_causes(explorer, result, truth, place, start)


def test_leaving_the_place_is_told_apart_by_what_its_map_showed_at_the_doorway() -> None:
    def open_floor(data: np.ndarray, cell: Any) -> None:
        (r0, c0), (r1, c1) = cell(0.6, 0.6), cell(7.0, 5.4)
        data[r0:r1, c0:c1] = FREE  # free all round: no wall, no gap

    def wall_with_door(data: np.ndarray, cell: Any) -> None:
        open_floor(data, cell)
        (r0, c), (r1, _) = cell(4.875, 0.6), cell(4.875, 5.4)
        data[r0:r1, c - 1 : c + 2] = OCCUPIED  # the wall between the rooms, 0.3 m thick
        (d0, _), (d1, _) = cell(4.875, 2.6), cell(4.875, 3.4)
        data[d0:d1, c - 1 : c + 2] = FREE  # and a 0.8 m door in it

    def door_into_a_corridor(data: np.ndarray, cell: Any) -> None:
        wall_with_door(data, cell)
        (r0, c0), (r1, c1) = cell(4.875, 2.5), cell(6.5, 3.5)
        data[r0:r1, c0:c1] = OCCUPIED  # east of the door, a passage as narrow as it
        (r0, c0), (r1, c1) = cell(4.875, 2.6), cell(6.5, 3.4)
        data[r0:r1, c0:c1] = FREE

    assert _left_through_the_door(open_floor) == [("no narrowing", pytest.approx(1.0, abs=RES))]
    # the gap in the wall is found, but the free space beyond it does not widen: no pinch
    assert [c for c, _ in _left_through_the_door(door_into_a_corridor)] == ["gap dropped"]
    ((cause, width),) = _left_through_the_door(wall_with_door)
    assert cause == "kept out" and width == pytest.approx(1.0, abs=RES)


def test_the_drift_is_how_far_the_believed_way_lies_from_the_true_one() -> None:
    # the belief's frame starts at (0, 0), the world's at (3, 3): the offset is no drift; a
    # belief that says 1.0 m east where the robot went 1.2 m east and 0.5 m north drifted
    # by 0.54 m; a scan with no truth (a real robot) is left out
    from aike_agent.explorer import StepRecord

    bench = _bench()

    def rec(i: int, x: float, y: float, tx: float | None, ty: float | None) -> StepRecord:
        return StepRecord(i, x, y, 0.0, tx, ty, None, None, 0.0, "t")

    trace = [
        rec(0, 0.0, 0.0, 3.0, 3.0),
        rec(1, 0.5, 0.0, 3.5, 3.0),
        rec(2, 9.0, 9.0, None, None),
        rec(3, 1.0, 0.0, 4.2, 3.5),
    ]
    drift = bench.drift_of(trace)
    assert drift[:2] == [0.0, 0.0]
    assert drift[2] == pytest.approx(((0.2**2) + (0.5**2)) ** 0.5)
    assert len(drift) == 3
    assert bench.drift_of([rec(0, 0.0, 0.0, None, None)]) == []
