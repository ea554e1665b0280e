"""The building map (``GET /api/v1/map`` and its renderings) cannot be poisoned by uploads.

Each test states the property it proves; the expected values come from the settings the test
chooses (the library's resolution, a place's reach, the building map's cell budget), never
from a run of the code.
"""

from __future__ import annotations

import tracemalloc
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from pike_server.app import create_app
from pike_server.models import MapVersion
from shared.grid import FREE, OCCUPIED, OccupancyGrid
from tests.server.conftest import OP, AgentCred, FakeClock, make_settings, new_place, register

MAP_ROUTES = ("/api/v1/map", "/api/v1/map.png", "/api/v1/map.pgm", "/api/v1/map.yaml")


def _room(res: float, side_m: float = 2.0, origin: tuple[float, float] | None = None
          ) -> OccupancyGrid:
    """A walled square room ``side_m`` across, its frame origin in the middle."""
    n = int(round(side_m / res))
    data = np.full((n, n), FREE, dtype=np.float32)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return OccupancyGrid(data, res, origin or (-side_m / 2, -side_m / 2))


def _upload(client: TestClient, a: AgentCred, pid: int, grid: OccupancyGrid) -> int:
    lease = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert lease.status_code == 201, lease.text
    r = client.post(f"/api/v1/places/{pid}/maps",
                    json={**grid.to_wire(), "fencing": lease.json()["fencing"]},
                    headers=a.headers)
    client.delete(f"/api/v1/places/{pid}/lease", headers=a.headers)
    return r.status_code


def _link(client: TestClient, a: int, b: int, at: tuple[float, float],
          at_b: tuple[float, float]) -> None:
    r = client.post("/api/v1/gateways", headers=OP, json={
        "place_a": a, "place_b": b, "x": at[0], "y": at[1], "width": 0.8,
        "x_b": at_b[0], "y_b": at_b[1]})
    assert r.status_code == 201, r.text


def _all_renderings_answer(client: TestClient) -> dict[str, Any]:
    for route in MAP_ROUTES:
        r = client.get(route, headers=OP)
        assert r.status_code == 200, (route, r.text)
    out: dict[str, Any] = client.get("/api/v1/map", headers=OP).json()
    return out


def test_uploads_at_two_resolutions_merge_at_the_librarys(client: TestClient) -> None:
    # the attack that made every map route answer 500: two tiny maps, 0.1 m and 0.05 m
    a = register(client, "alpha")
    p1, p2 = new_place(client, "hall"), new_place(client, "room")
    assert _upload(client, a, p1, _room(0.1)) == 201
    assert _upload(client, a, p2, _room(0.05)) == 201
    _link(client, p1, p2, (1.0, 0.0), (-1.0, 0.0))
    # the library keeps one resolution: the 0.05 m upload is stored at the settings' 0.1 m
    stored = client.get(f"/api/v1/places/{p2}/maps/latest", headers=OP).json()
    assert stored["resolution"] == pytest.approx(0.1) and stored["width"] == 20
    back = OccupancyGrid.from_wire(stored)
    assert back.data[0, 5] == OCCUPIED and back.data[10, 10] == FREE  # wall and floor kept
    body = _all_renderings_answer(client)
    assert body["resolution"] == pytest.approx(0.1)
    assert {p["place_id"] for p in body["places"]} == {p1, p2}
    assert body["left_out"] == []


@pytest.mark.parametrize("origin", [(1e6, 0.0), (0.0, -1e6), (95.0, 95.0)])
def test_a_map_reaching_past_the_places_extent_is_refused(
        client: TestClient, origin: tuple[float, float]) -> None:
    # the default reach is 100 m from the frame's origin; a 2 m room at (95, 95) ends at 97 m,
    # one at (99.5, 0) would end at 101.5 m
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    assert _upload(client, a, pid, _room(0.1, origin=origin)) == (
        201 if origin == (95.0, 95.0) else 422)
    assert _upload(client, a, pid, _room(0.1, origin=(99.5, 0.0))) == 422


def test_gateway_offsets_are_bounded(client: TestClient) -> None:
    p1, p2 = new_place(client, "hall"), new_place(client, "room")
    base = {"place_a": p1, "place_b": p2, "x": 1.0, "y": 0.0, "width": 0.8,
            "x_b": -1.0, "y_b": 0.0}
    for far in ({"x": 1e6}, {"y_b": -100.5}, {"x_b": 5e5}):
        r = client.post("/api/v1/gateways", headers=OP, json={**base, **far})
        assert r.status_code == 422 and r.json()["code"] == "invalid", r.text
    assert client.post("/api/v1/gateways", headers=OP, json=base).status_code == 201


@pytest.fixture
def small_budget_app(db_url: str, tmp_path: Path, clock: FakeClock) -> FastAPI:
    # a building map of at most 200 x 200 cells (20 m across at 0.1 m)
    return create_app(make_settings(db_url, tmp_path / "data", max_building_cells=40_000),
                      clock=clock)


def test_a_hostile_upload_leaves_the_map_small_and_spoils_only_itself(
        small_budget_app: FastAPI) -> None:
    budget = 40_000
    with TestClient(small_budget_app) as client:
        a = register(client, "alpha")
        hall = new_place(client, "hall")
        assert _upload(client, a, hall, _room(0.1, side_m=6.0)) == 201
        # the attack: 20 x 20 cells at 0.01 m, each place 100 m (and more) from the last
        far: list[int] = []
        for i in range(4):
            pid = new_place(client, f"far{i}")
            assert _upload(client, a, pid, _room(0.01, side_m=0.2)) == 201
            _link(client, hall if i == 0 else far[-1], pid, (99.0, 99.0), (-1.0, -1.0))
            far.append(pid)
        near = new_place(client, "near")
        assert _upload(client, a, near, _room(0.1, side_m=4.0)) == 201
        _link(client, hall, near, (3.0, 0.0), (-2.0, 0.0))
        tracemalloc.start()
        try:
            body = _all_renderings_answer(client)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        # the map holds the good places, within the budget; every far place is left out,
        # each with its reason
        assert int(body["width"]) * int(body["height"]) <= budget
        assert {p["place_id"] for p in body["places"]} == {hall, near}
        assert body["left_out"] == far
        assert all("too far" in w for w in body["warnings"])
        png = client.get("/api/v1/map.png", headers=OP)
        assert png.headers["X-PIKE-Left-Out"] == ",".join(str(p) for p in far)
        # memory: the four renderings and the merge stayed within a few budgets' worth of
        # cells (a float32 and two masks per cell, a few copies), nowhere near the 4.96 GB
        # the unbounded merge took for two such places
        assert peak < 64 * budget * 4 + 8_000_000


def test_a_place_whose_stored_map_is_unreadable_is_left_out(client: TestClient,
                                                            app: FastAPI) -> None:
    a = register(client, "alpha")
    hall, bad = new_place(client, "hall"), new_place(client, "bad")
    assert _upload(client, a, hall, _room(0.1)) == 201
    assert _upload(client, a, bad, _room(0.1)) == 201
    _link(client, hall, bad, (1.0, 0.0), (-1.0, 0.0))
    # a row written before today's checks: its cells are not what its shape says
    with app.state.pike.tx() as s:
        row = s.query(MapVersion).filter(MapVersion.place_id == bad).one()
        row.cells = zlib.compress(b"\x00" * 7)
    body = _all_renderings_answer(client)
    assert [p["place_id"] for p in body["places"]] == [hall]
    assert body["left_out"] == [bad]
    assert "cannot be read" in body["warnings"][0]


def test_several_authors_of_one_place_are_fused(client: TestClient) -> None:
    # two agents each mapped one half of a hall (each author's newest version counts)
    a, b = register(client, "alpha"), register(client, "beta")
    hall = new_place(client, "hall")
    west = _room(0.1, side_m=2.0, origin=(-2.0, -1.0))
    east = _room(0.1, side_m=2.0, origin=(0.0, -1.0))
    assert _upload(client, a, hall, west) == 201
    assert _upload(client, b, hall, east) == 201
    body = client.get("/api/v1/map", headers=OP).json()
    grid = OccupancyGrid.from_wire({**body, "origin": body["origin"]})
    for x in (-1.5, 1.5):  # the middle of each half is free
        r, c = grid.world_to_cell(x, 0.0)
        assert grid.data[r, c] == FREE
    assert body["places"] == [{"place_id": hall, "version": 2, "x": 0.0, "y": 0.0}]


def test_the_building_map_is_merged_once_per_change(client: TestClient, app: FastAPI) -> None:
    pike = app.state.pike
    a = register(client, "alpha")
    hall, room = new_place(client, "hall"), new_place(client, "room")
    assert _upload(client, a, hall, _room(0.1)) == 201
    for route in MAP_ROUTES * 2:
        assert client.get(route, headers=OP).status_code == 200
    assert pike.building_merges == 1  # eight answers, one merge
    first = client.get("/api/v1/map", headers=OP).json()
    assert _upload(client, a, room, _room(0.1)) == 201  # a new version: merged again
    assert client.get("/api/v1/map", headers=OP).json() == first  # room not linked yet
    assert pike.building_merges == 2
    _link(client, hall, room, (1.0, 0.0), (-1.0, 0.0))  # a new link: merged again
    linked = client.get("/api/v1/map", headers=OP).json()
    assert pike.building_merges == 3
    assert [p["place_id"] for p in linked["places"]] == [hall, room]
