"""Issue 9's gateways on a real plan: a development-set room of the IPA room-segmentation maps
(``../shared/maps/ipa`` beside the checkout, or ``$AIKE_IPA_DIR``), explored as
``benchmarks/bench_realmaps.py`` explores it (strategy ``aike``, realistic noise, seed 0).

The run's final map shows both of this room's doorways open (``door_state``): both must be found
(the square-window pinch rule found one; the other's skeleton passes by another branch of less
clearance), and every gateway it reports must carry a width of 0.5-3 m, a confidence in
[0, 1] and a direction across that leads out of the true room (a point 0.5 m ahead of a right
gateway lies outside the room, one 0.5 m behind it inside). Skipped, saying why, where the
plans are absent.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from tests.bench_module import load_benchmark

PLACE = "lab_f_scan#46"


def _bench() -> Any:
    return load_benchmark("bench_realmaps")


def _room_at(truth: Any, x: float, y: float) -> int:
    """The true room label at world (x, y) (0: none)."""
    r = int(math.floor((y - truth.origin[1]) / truth.resolution_m))
    c = int(math.floor((x - truth.origin[0]) / truth.resolution_m))
    if not (0 <= r < truth.rooms.shape[0] and 0 <= c < truth.rooms.shape[1]):
        return 0
    # the room's label nearest to the point (it may fall on a doorway's line of pixels)
    win = truth.rooms[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3]
    labels = [int(k) for k in np.unique(win) if k]
    return labels[0] if len(labels) == 1 else int(truth.rooms[r, c])


def test_a_real_rooms_doorway_is_found_with_width_confidence_and_the_way_out() -> None:
    bench = _bench()
    if not (bench.data_dir() / "lab_f_scan.yaml").is_file():
        pytest.skip(f"the IPA plans are not at {bench.data_dir()} (set AIKE_IPA_DIR)")
    building = PLACE.split("#")[0]
    plan = bench.load_plan(building)
    place = next(p for p in bench.places_of(plan, "dev") if p.name == PLACE)
    run = bench.explore_place(plan, place, "aike", 0)
    sx, sy = place.start
    dx, dy = run.shift[1] * 0.1, run.shift[0] * 0.1
    doors = [d for d in plan.truth.doorways if place.room in d.rooms]
    offset = (sx + dx, sy + dy)
    mapped_open = [d for d in doors if bench.door_state(run.result.grid, d, offset) == "open"]
    assert len(mapped_open) == 2, "the map this test is about shows both doorways open"
    assert run.gateways_open is not None
    assert run.gateways_open.matched == len(mapped_open), run.gateways
    right = 0
    for g in run.result.gateways:
        assert 0.5 - 1e-9 <= g.width <= 3.0 + 1e-9, g
        assert 0.0 <= g.confidence <= 1.0, g
        x, y = g.x + sx + dx, g.y + sy + dy
        if not any(d.distance_m(x, y) <= bench.MATCH_M for d in doors):
            continue
        right += 1
        ux, uy = math.cos(g.direction), math.sin(g.direction)
        assert _room_at(plan.truth, x - 0.5 * ux, y - 0.5 * uy) == place.room, g
        assert _room_at(plan.truth, x + 0.5 * ux, y + 0.5 * uy) != place.room, g
    assert right >= len(mapped_open)
