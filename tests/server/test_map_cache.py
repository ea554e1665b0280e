"""The building map's cache (``pike_server/mapcache.py``): updated by each new version, yet
always the map a merge from scratch gives; other processes' versions seen at the next read;
memory counted, reported and bounded.

The expected maps are computed here by ``shared.merge.merge_building`` without a memo, from
the grids the test itself uploaded: never from a run of the cache.
"""

from __future__ import annotations

import base64
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from pike_server.app import create_app
from pike_server.models import MapVersion
from shared import merge
from shared.grid import FREE, OCCUPIED, OccupancyGrid
from tests.server.conftest import OP, AgentCred, FakeClock, make_settings, new_place, register
from tests.server.test_building_map import _link, _room, _upload

RES = 0.1
SIDE_M = 2.0
#: rooms in a row, each linked to the next through a doorway in the wall between them
ROOMS = 5


def _with_box(grid: OccupancyGrid, x: float, y: float) -> OccupancyGrid:
    """``grid`` with a wall cell added at (x, y) in its frame (a new version's news)."""
    g = OccupancyGrid(grid.data.copy(), grid.resolution_m, grid.origin, grid.yaw)
    r, c = g.world_to_cell(x, y)
    g.data[r, c] = OCCUPIED
    return g


class Library:
    """What the test uploaded: each (place, author)'s newest grid, and the links."""

    def __init__(self, client: TestClient) -> None:
        self.client = client
        self.newest: dict[tuple[int, int], OccupancyGrid] = {}
        self.gateways: list[dict[str, float | int]] = []

    def upload(self, who: AgentCred, pid: int, grid: OccupancyGrid) -> None:
        assert _upload(self.client, who, pid, grid) == 201
        self.newest[(pid, who.id)] = grid

    def link(self, a: int, b: int) -> None:
        half = SIDE_M / 2
        _link(self.client, a, b, (half, 0.0), (-half, 0.0))
        self.gateways.append({"place_a": a, "place_b": b, "x": half, "y": 0.0,
                              "x_b": -half, "y_b": 0.0})

    def expected(self) -> merge.Merged:
        """The building map merged from scratch (no memo) from what was uploaded."""
        per_place: dict[int, list[OccupancyGrid]] = {}
        for (pid, _author), g in sorted(self.newest.items()):
            per_place.setdefault(pid, []).append(g)
        return merge.merge_building(per_place, self.gateways, min(per_place),
                                    merge.refine_by_matching(), RES, 4_000_000)


def _answer_grid(body: dict[str, object]) -> np.ndarray:
    raw = base64.b64decode(str(body["data"]))
    return np.frombuffer(raw, dtype=np.int8).reshape(int(str(body["height"])),
                                                     int(str(body["width"])))


def _assert_is_full_merge(body: dict[str, object], lib: Library) -> None:
    want = lib.expected()
    assert np.array_equal(_answer_grid(body), want.grid.to_int8())
    assert body["origin"] == [want.grid.origin[0], want.grid.origin[1], 0.0]
    got = {p["place_id"]: (p["x"], p["y"]) for p in body["places"]}  # type: ignore[attr-defined]
    assert got == {pid: (float(x), float(y)) for pid, (x, y) in want.offsets.items()}


def _building(client: TestClient) -> tuple[Library, list[int], AgentCred, AgentCred]:
    a, b = register(client, "alpha"), register(client, "beta")
    lib = Library(client)
    pids = [new_place(client, f"room-{i}") for i in range(ROOMS)]
    for i, pid in enumerate(pids):
        room = _room(RES, SIDE_M)
        lib.upload(a, pid, room)
        if i:
            lib.link(pids[i - 1], pid)
    # a second author of the middle room: its maps are fused with the first's
    lib.upload(b, pids[2], _with_box(_room(RES, SIDE_M), 0.3, 0.3))
    return lib, pids, a, b


def test_each_new_version_updates_the_cache_to_what_a_full_merge_gives(
        client: TestClient, app: FastAPI) -> None:
    cache = app.state.pike.map_cache
    lib, pids, a, b = _building(client)
    r = client.get("/api/v1/map", headers=OP)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    _assert_is_full_merge(r.json(), lib)
    for step, (who, pid) in enumerate([(a, pids[0]), (b, pids[2]), (a, pids[4]),
                                       (a, pids[2]), (b, pids[1])]):
        read_before, refines_before = cache.stats.versions_read, cache.stats.refines
        lib.upload(who, pid, _with_box(lib.newest.get((pid, who.id), _room(RES, SIDE_M)),
                                       -0.5 + 0.2 * step, 0.4))
        body = client.get("/api/v1/map", headers=OP).json()
        _assert_is_full_merge(body, lib)
        assert {p["place_id"]: p["version"] for p in body["places"]}[pid] == max(
            v for (p, _w), v in _versions(app).items() if p == pid)
        # incremental: only the new version was read, and not every placement matched again
        assert cache.stats.versions_read == read_before + 1
        assert cache.stats.refines - refines_before < ROOMS - 1
    merges = cache.stats.merges
    for _ in range(3):  # nothing new: answered from the cache
        assert client.get("/api/v1/map", headers=OP).json() == body
    assert cache.stats.merges == merges and cache.stats.hits >= 3


def _versions(app: FastAPI) -> dict[tuple[int, int | None], int]:
    with app.state.pike._sessions() as s:
        rows = s.execute(select(MapVersion.place_id, MapVersion.author_id,
                                func.max(MapVersion.version))
                         .group_by(MapVersion.place_id, MapVersion.author_id)).all()
    return {(int(p), w): int(v) for p, w, v in rows}


def test_a_new_link_lays_the_map_out_again(client: TestClient) -> None:
    lib, pids, a, _b = _building(client)
    extra = new_place(client, "room-extra")
    lib.upload(a, extra, _room(RES, SIDE_M))
    before = client.get("/api/v1/map", headers=OP).json()
    assert extra not in {p["place_id"] for p in before["places"]}  # not linked yet
    lib.link(pids[-1], extra)
    after = client.get("/api/v1/map", headers=OP).json()
    assert extra in {p["place_id"] for p in after["places"]}
    _assert_is_full_merge(after, lib)


@pytest.fixture
def two_apps(db_url: str, tmp_path: Path, clock: FakeClock) -> Iterator[tuple[FastAPI, FastAPI]]:
    settings = make_settings(db_url, tmp_path / "data")
    one, two = create_app(settings, clock=clock), create_app(settings, clock=clock)
    yield one, two
    for app in (one, two):
        app.state.pike.engine.dispose()


def test_a_version_posted_to_another_process_is_in_the_next_read(
        two_apps: tuple[FastAPI, FastAPI]) -> None:
    one, two = two_apps
    with TestClient(one) as c1, TestClient(two) as c2:
        lib, pids, a, _b = _building(c1)
        _assert_is_full_merge(c2.get("/api/v1/map", headers=OP).json(), lib)
        lib.upload(a, pids[3], _with_box(lib.newest[(pids[3], a.id)], 0.5, -0.5))
        # acknowledged by process one: process two's next answer has it
        _assert_is_full_merge(c2.get("/api/v1/map", headers=OP).json(), lib)


def test_a_version_that_commits_after_a_higher_id_is_not_missed(
        client: TestClient, app: FastAPI) -> None:
    """On Postgres two uploads to different places can commit out of id order; the cache
    reads past the highest id it saw, and notices by the count that a lower one came late."""
    lib, pids, a, _b = _building(client)
    client.get("/api/v1/map", headers=OP)
    pike = app.state.pike
    versions = _versions(app)
    with pike.tx() as s:
        top = int(s.scalar(select(func.max(MapVersion.id))))
        template = s.scalars(select(MapVersion).where(MapVersion.place_id == pids[1])).first()
        assert template is not None
        early = _with_box(lib.newest[(pids[1], a.id)], 0.6, 0.6)
        late = _with_box(lib.newest[(pids[3], a.id)], -0.6, -0.6)
        s.add(_row(template, top + 10, pids[1], early, versions[(pids[1], a.id)] + 1))
    lib.newest[(pids[1], a.id)] = early
    _assert_is_full_merge(client.get("/api/v1/map", headers=OP).json(), lib)
    with pike.tx() as s:  # a lower id than one already read
        s.add(_row(template, top + 5, pids[3], late, versions[(pids[3], a.id)] + 1))
    lib.newest[(pids[3], a.id)] = late
    _assert_is_full_merge(client.get("/api/v1/map", headers=OP).json(), lib)


def _row(like: MapVersion, vid: int, pid: int, grid: OccupancyGrid, version: int) -> MapVersion:
    return MapVersion(id=vid, place_id=pid, version=version, resolution=grid.resolution_m,
                      origin_x=grid.origin[0], origin_y=grid.origin[1], yaw=0.0,
                      width=grid.cols, height=grid.rows,
                      cells=zlib.compress(grid.to_int8().tobytes()), author_id=like.author_id,
                      fencing=like.fencing, created_at=like.created_at)


def test_the_cache_stays_within_its_budget_and_is_reported(
        db_url: str, tmp_path: Path, clock: FakeClock) -> None:
    budget = 1 << 20  # the least allowed: the rooms below need more, prepared
    app = create_app(make_settings(db_url, tmp_path / "data", map_cache_max_bytes=budget),
                     clock=clock)
    try:
        with TestClient(app) as client:
            a = register(client, "alpha")
            lib = Library(client)
            side = 20.0  # 200 x 200 cells a room
            pids = [new_place(client, f"hall-{i}") for i in range(4)]
            for i, pid in enumerate(pids):
                lib.upload(a, pid, _room(RES, side))
                if i:
                    half = side / 2
                    _link(client, pids[i - 1], pid, (half, 0.0), (-half, 0.0))
                    lib.gateways.append({"place_a": pids[i - 1], "place_b": pid, "x": half,
                                         "y": 0.0, "x_b": -half, "y_b": 0.0})
            cache = app.state.pike.map_cache
            _assert_is_full_merge(client.get("/api/v1/map", headers=OP).json(), lib)
            assert cache.stats.trimmed >= 1 and 0 < cache.bytes_held <= budget
            lib.upload(a, pids[1], _with_box(lib.newest[(pids[1], a.id)], 1.0, 1.0))
            full = cache.stats.full_merges
            _assert_is_full_merge(client.get("/api/v1/map", headers=OP).json(), lib)
            assert cache.stats.full_merges == full + 1  # let go of, so merged in full
            assert cache.bytes_held <= budget
            text = client.get("/metrics", headers=OP).text
            values = {line.split()[0]: float(line.split()[1]) for line in text.splitlines()
                      if line and not line.startswith("#")}
            assert values["pike_map_cache_bytes"] == cache.bytes_held
            assert values["pike_map_cache_max_bytes"] == budget
            assert values["process_resident_memory_bytes"] > 0
            assert values["pike_state_store_agents"] == app.state.pike.live.held()
    finally:
        app.state.pike.engine.dispose()


def test_free_space_of_every_room_is_in_the_map(client: TestClient) -> None:
    """A sanity anchor independent of merge: each room's middle is free where it was laid."""
    lib, pids, _a, _b = _building(client)
    body = client.get("/api/v1/map", headers=OP).json()
    grid = OccupancyGrid.from_wire({**body, "origin": body["origin"]})
    for p in body["places"]:
        r, c = grid.world_to_cell(p["x"], p["y"])
        assert grid.data[r, c] == FREE
    assert [p["place_id"] for p in body["places"]] == pids
