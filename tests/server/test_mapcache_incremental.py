"""The building map's cache patched, not merged whole (``pike_server/mapcache.py``,
``shared.merge.MergeMemo``): after each new version only the windows of the places whose maps
or placement changed are painted again, and only refinements whose cells changed are matched
again; yet every answer is, byte for byte, the one a fresh process (an empty cache: a merge
from scratch) gives on the same database, the map the test merges itself from what it
uploaded, and the JSON pydantic writes for the answer the cache holds (its body is patched
and spliced, not written whole). The sequence covers a version that shrinks its place's
bounds, one that grows the building's, a place left out (its newest version unreadable) and
back, and a version with the same cells as the last.
"""

from __future__ import annotations

import zlib

import numpy as np
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from pike_server.app import create_app
from pike_server.models import MapVersion
from pike_server.settings import Settings
from shared.grid import FREE, OCCUPIED, OccupancyGrid
from tests.server.conftest import OP, FakeClock, new_place
from tests.server.test_building_map import _link, _room
from tests.server.test_map_cache import (
    RES,
    SIDE_M,
    Library,
    _assert_is_full_merge,
    _building,
    _row,
    _versions,
    _with_box,
)


def _from_scratch(settings: Settings, clock: FakeClock) -> bytes:
    """The answer of a process that has merged nothing yet, on the same database."""
    fresh = create_app(settings, clock=clock)
    try:
        with TestClient(fresh) as c:
            r = c.get("/api/v1/map", headers=OP)
            assert r.status_code == 200, r.text
            return r.content
    finally:
        fresh.state.pike.engine.dispose()


def _north(lib: Library, a: int, b: int) -> None:
    """Place ``b`` north of ``a`` through a doorway in the wall between them."""
    half = SIDE_M / 2
    _link(lib.client, a, b, (0.0, half), (0.0, -half))
    lib.gateways.append({"place_a": a, "place_b": b, "x": 0.0, "y": half, "x_b": 0.0,
                         "y_b": -half})


def _cropped(grid: OccupancyGrid, rows: int) -> OccupancyGrid:
    """``grid`` without its top ``rows`` rows (its box shrinks; its corner stays)."""
    return OccupancyGrid(grid.data[:-rows].copy(), grid.resolution_m, grid.origin)


def _grown_east(grid: OccupancyGrid, cols: int) -> OccupancyGrid:
    """``grid`` reaching ``cols`` columns further east (free, walled at the new end)."""
    data = np.pad(grid.data, ((0, 0), (0, cols)), constant_values=FREE)
    data[:, -1] = OCCUPIED
    data[0, :] = data[-1, :] = OCCUPIED
    return OccupancyGrid(data, grid.resolution_m, grid.origin)


def test_each_answer_is_patched_yet_byte_for_byte_a_merge_from_scratch(
        client: TestClient, app: FastAPI, settings: Settings, clock: FakeClock) -> None:
    cache = app.state.pike.map_cache
    lib, pids, a, b = _building(client)
    # two rooms north of the row (the second keeps the building's height when the first
    # is left out)
    annexes = [new_place(client, f"annex-{i}") for i in range(2)]
    for pid, south in zip(annexes, (pids[1], pids[3]), strict=True):
        lib.upload(a, pid, _room(RES, SIDE_M))
        _north(lib, south, pid)
    first = client.get("/api/v1/map", headers=OP)
    assert first.content == _from_scratch(settings, clock)
    _assert_is_full_merge(first.json(), lib)

    def step(who_pid: tuple[int, int], grid: OccupancyGrid, patched: bool,
             bad: bool = False) -> dict[str, object]:
        who = a if who_pid[0] == a.id else b
        pid = who_pid[1]
        read, done = cache.stats.versions_read, cache.stats.patched
        lib.upload(who, pid, grid)
        if bad:  # a row written before today's checks: its cells are not what it says
            with app.state.pike.tx() as s:
                row = (s.query(MapVersion).filter(MapVersion.place_id == pid)
                       .order_by(MapVersion.version.desc()).first())
                assert row is not None
                row.cells = zlib.compress(b"\x00" * 7)
            del lib.newest[(pid, who.id)]
        r = client.get("/api/v1/map", headers=OP)
        assert r.status_code == 200, r.text
        assert r.content == _from_scratch(settings, clock)
        # the body (its base64 patched, spliced into the rest) is what pydantic writes for
        # the answer the cache holds
        assert r.content == cache.get().public.model_dump_json().encode()
        body: dict[str, object] = r.json()
        _assert_is_full_merge(body, lib)
        assert cache.stats.versions_read == read + 1  # only the new version was read
        assert cache.stats.patched == done + patched
        return body

    # news in one room: its window patched
    step((a.id, pids[1]), _with_box(lib.newest[(pids[1], a.id)], 0.4, -0.4), patched=True)
    # a room's bounds shrink (its old cells must go): still a patch
    step((a.id, pids[3]), _cropped(lib.newest[(pids[3], a.id)], 4), patched=True)
    # the second author of the middle room
    step((b.id, pids[2]), _with_box(lib.newest[(pids[2], b.id)], -0.3, 0.5), patched=True)
    # the east room reaches further east: the building grows, so it is painted whole
    step((a.id, pids[4]), _grown_east(lib.newest[(pids[4], a.id)], 6), patched=False)
    # an annex's newest version cannot be read: it is left out, its cells patched away
    body = step((a.id, annexes[0]), _with_box(_room(RES, SIDE_M), 0.2, 0.2), patched=True,
                bad=True)
    assert body["left_out"] == [annexes[0]]
    assert "cannot be read" in str(body["warnings"])
    # a good version again: back in, patched in
    body = step((a.id, annexes[0]), _with_box(_room(RES, SIDE_M), -0.2, 0.2), patched=True)
    assert body["left_out"] == []
    assert annexes[0] in {p["place_id"] for p in body["places"]}  # type: ignore[attr-defined]
    # a new version with the very cells of the last: no placement is matched again (each
    # refinement reads what it read before), and no cell changes
    refines, same = cache.stats.refines, cache.stats.same_cells
    before = client.get("/api/v1/map", headers=OP).json()
    again = step((a.id, pids[1]), lib.newest[(pids[1], a.id)], patched=True)
    assert cache.stats.refines == refines and cache.stats.same_cells > same
    assert again["data"] == before["data"]


def test_a_late_lower_id_that_lands_with_a_higher_one_is_not_missed(
        client: TestClient, app: FastAPI, settings: Settings, clock: FakeClock) -> None:
    """Between two reads a version with a lower id than one already read commits, and so does
    one with a higher id: the versions above the highest seen are one fewer than the count
    grew by, so the cache reads every version's metadata again (it takes the count as read
    only when the new rows account for all of it)."""
    cache = app.state.pike.map_cache
    lib, pids, a, _b = _building(client)
    pike = app.state.pike
    # each place's next version number (whoever wrote its last)
    nxt = {pid: 1 + max(v for (p, _w), v in _versions(app).items() if p == pid)
           for pid in pids}
    with pike.tx() as s:
        top = int(s.scalar(select(func.max(MapVersion.id))))
        template = s.scalars(select(MapVersion).where(MapVersion.place_id == pids[1])).first()
        assert template is not None and template.author_id == a.id
        grids = {pid: _with_box(lib.newest[(pid, a.id)], 0.5, 0.5) for pid in pids[1:4]}
        s.add(_row(template, top + 10, pids[1], grids[pids[1]], nxt[pids[1]]))
    lib.newest[(pids[1], a.id)] = grids[pids[1]]
    assert client.get("/api/v1/map", headers=OP).content == _from_scratch(settings, clock)
    rescans = cache.stats.rescans
    with pike.tx() as s:
        s.add(_row(template, top + 5, pids[2], grids[pids[2]], nxt[pids[2]]))
        s.add(_row(template, top + 20, pids[3], grids[pids[3]], nxt[pids[3]]))
    lib.newest[(pids[2], a.id)] = grids[pids[2]]
    lib.newest[(pids[3], a.id)] = grids[pids[3]]
    r = client.get("/api/v1/map", headers=OP)
    assert r.content == _from_scratch(settings, clock)
    _assert_is_full_merge(r.json(), lib)
    assert cache.stats.rescans == rescans + 1
