"""A robot that strayed out of its place retraces its way back (``back_into_place``); a pose
it retraced to before and stalled short of is not tried again: it goes further back instead of
driving into the same obstacle step after step until the budget is spent."""

from __future__ import annotations

import numpy as np

from aike_agent.strategies.base import Context, back_into_place, in_place
from shared.grid import FREE, OCCUPIED, OccupancyGrid

RES = 0.1


def two_rooms() -> tuple[OccupancyGrid, np.ndarray]:
    """Two 6 x 3 m rooms, one above the other, joined by a 1 m doorway whose cells are
    blocked (a gateway the robot keeps to its side of)."""
    data = np.full((64, 62), FREE, dtype=np.float32)
    data[:2, :] = data[-2:, :] = OCCUPIED
    data[:, :2] = data[:, -2:] = OCCUPIED
    data[31:33, :] = OCCUPIED
    data[31:33, 26:36] = FREE
    blocked = np.zeros(data.shape, dtype=bool)
    blocked[30:34, 26:36] = True
    return OccupancyGrid(data, RES, (0.0, 0.0)), blocked


def context(unreached: list[tuple[float, float]]) -> Context:
    grid, blocked = two_rooms()
    a = grid.cell_to_world(10, 30)  # where the place's mapping began
    b = grid.cell_to_world(24, 31)  # in front of the doorway
    c = grid.cell_to_world(45, 31)  # strayed through it
    return Context(
        grid, c[0], c[1], None, blocked, home=a, trail=[a, b, c], unreached=unreached
    )


def test_a_strayed_robot_retraces_to_its_last_pose_in_the_place() -> None:
    ctx = context([])
    assert not in_place(ctx)
    back = back_into_place(ctx)
    assert back is not None
    assert back.waypoints[-1] == ctx.trail[1]


def test_a_pose_it_stalled_short_of_is_passed_for_the_one_before() -> None:
    a, b, _ = context([]).trail
    back = back_into_place(context([b]))
    assert back is not None
    assert back.waypoints[-1] == a
    assert b in back.waypoints  # the way back still runs through it
    assert back_into_place(context([a, b])) is None  # no pose left to go back to: none
