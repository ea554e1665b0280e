"""The map library: append-only versions, renderings, and refusal of bad grids and bodies."""

from __future__ import annotations

import base64

import numpy as np
import yaml
from fastapi.testclient import TestClient

from shared.grid import OccupancyGrid
from tests.server.conftest import OP, AgentCred, new_place, register


def _lease(client: TestClient, a: AgentCred, pid: int) -> int:
    r = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 201, r.text
    return int(r.json()["fencing"])


def _grid(seed: int, rows: int = 15, cols: int = 20) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    data = rng.choice(np.array([0.0, 0.5, 1.0], dtype=np.float32), size=(rows, cols))
    return OccupancyGrid(data, 0.1, (seed * 1.0, -2.0), 0.0)


def test_map_history_is_intact_across_versions(client: TestClient) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    f = _lease(client, a, pid)
    grids = [_grid(i) for i in range(1, 5)]
    for i, g in enumerate(grids, start=1):
        r = client.post(f"/api/v1/places/{pid}/maps", json={**g.to_wire(), "fencing": f},
                        headers=a.headers)
        assert r.status_code == 201 and r.json()["version"] == i
    history = client.get(f"/api/v1/places/{pid}/maps", headers=OP).json()
    assert [h["version"] for h in history] == [1, 2, 3, 4]
    assert all(h["author"] == "alpha" and h["fencing"] == f for h in history)
    for i, g in enumerate(grids, start=1):
        got = client.get(f"/api/v1/places/{pid}/maps/{i}", headers=OP).json()
        assert got["data"] == g.to_wire()["data"]
        assert got["origin"] == [float(i), -2.0, 0.0] and got["width"] == 20
        back = OccupancyGrid.from_wire(got)
        assert np.array_equal(back.data, g.data)
    latest = client.get(f"/api/v1/places/{pid}/maps/latest", headers=OP).json()
    assert latest["version"] == 4 and latest["data"] == grids[-1].to_wire()["data"]
    assert client.get(f"/api/v1/places/{pid}", headers=OP).json()["latest_version"] == 4
    assert client.get(f"/api/v1/places/{pid}/maps/9", headers=OP).status_code == 404


def test_renderings_are_ros_map_server_and_png(client: TestClient) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    f = _lease(client, a, pid)
    g = OccupancyGrid.unknown(4, 6)
    g.data[0, 0] = 1.0  # bottom-left occupied
    g.data[3, 5] = 0.0  # top-right free
    client.post(f"/api/v1/places/{pid}/maps", json={**g.to_wire(), "fencing": f},
                headers=a.headers)
    pgm = client.get(f"/api/v1/places/{pid}/maps/latest.pgm", headers=OP)
    assert pgm.status_code == 200 and pgm.content.startswith(b"P5")
    pixels = np.frombuffer(pgm.content[-24:], dtype=np.uint8).reshape(4, 6)
    assert pixels[3, 0] == 0 and pixels[0, 5] == 254 and pixels[1, 1] == 205
    doc = yaml.safe_load(client.get(f"/api/v1/places/{pid}/maps/latest.yaml", headers=OP).text)
    assert doc["image"] == "latest.pgm" and doc["resolution"] == 0.1 and doc["mode"] == "trinary"
    png = client.get(f"/api/v1/places/{pid}/maps/latest.png", headers=a.headers)
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    empty = new_place(client, "empty")
    assert client.get(f"/api/v1/places/{empty}/maps/latest.png", headers=OP).status_code == 404


def test_bad_grids_are_refused_with_the_reason(client: TestClient) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    f = _lease(client, a, pid)
    good = {**OccupancyGrid.unknown(4, 4).to_wire(), "fencing": f}
    bad_values = base64.b64encode(np.full(16, 50, dtype=np.int8).tobytes()).decode()
    cases = {
        "short data": {**good, "width": 5},
        "bad values": {**good, "data": bad_values},
        "not base64": {**good, "data": "!!!!"},
        "zero width": {**good, "width": 0},
        "huge side": {**good, "width": 100_000},
        "negative resolution": {**good, "resolution": -0.1},
        "nan origin": {**good, "origin": [0, 0]},
        "unknown field": {**good, "author": "mallory"},
        "no fencing": {k: v for k, v in good.items() if k != "fencing"},
        "fencing too big": {**good, "fencing": 2**60},
    }
    for name, body in cases.items():
        r = client.post(f"/api/v1/places/{pid}/maps", json=body, headers=a.headers)
        assert r.status_code == 422, (name, r.text)
        assert r.json()["code"] == "invalid" and r.json()["detail"], name
    assert client.get(f"/api/v1/places/{pid}/maps", headers=OP).json() == []


def test_grid_over_the_cell_limit_is_refused(client: TestClient) -> None:
    client.app.state.pike.settings.max_map_cells = 100  # type: ignore[attr-defined]
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    f = _lease(client, a, pid)
    body = {**OccupancyGrid.unknown(20, 20).to_wire(), "fencing": f}
    r = client.post(f"/api/v1/places/{pid}/maps", json=body, headers=a.headers)
    assert r.status_code == 422 and "at most 100" in r.json()["detail"]


def test_oversized_body_gets_413(client: TestClient) -> None:
    a = register(client, "alpha")
    limit = client.app.state.pike.settings.max_body_bytes  # type: ignore[attr-defined]
    big = b'{"name": "' + b"x" * limit + b'"}'
    r = client.post("/api/v1/places", content=big, headers={**a.headers,
                                                          "content-type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "payload_too_large"

    def chunks():  # no Content-Length: the limit still holds
        for _ in range(limit // 65536 + 2):
            yield b"x" * 65536

    r = client.post("/api/v1/places", content=chunks(), headers=a.headers)
    assert r.status_code == 413


def test_malformed_json_is_422_not_500(client: TestClient) -> None:
    a = register(client, "alpha")
    r = client.post("/api/v1/places", content=b"{not json",
                    headers={**a.headers, "content-type": "application/json"})
    assert r.status_code == 422 and r.json()["code"] == "invalid"
    r = client.post("/api/v1/places", content=b'{"name": NaN}',
                    headers={**a.headers, "content-type": "application/json"})
    assert r.status_code == 422


def test_places_have_gps_flags_features_and_unique_names(client: TestClient) -> None:
    a = register(client, "alpha")
    body = {"name": "lift-1", "gps": {"lat": 40.0, "lon": -105.2}, "flags": ["elevator"],
            "features": {"doors": 2}}
    r = client.post("/api/v1/places", json=body, headers=a.headers)
    assert r.status_code == 201
    got = r.json()
    assert got["gps"] == {"lat": 40.0, "lon": -105.2} and got["flags"] == ["elevator"]
    assert got["latest_version"] is None and got["lease"] is None
    assert client.post("/api/v1/places", json=body, headers=OP).json()["code"] == "name_taken"
    named = client.get("/api/v1/places", params={"name": "lift-1"}, headers=a.headers).json()
    assert [p["id"] for p in named] == [got["id"]]
    assert client.get("/api/v1/places", params={"name": "nowhere"}, headers=OP).json() == []
    bad = {"name": "x", "gps": {"lat": 91, "lon": 0}}
    assert client.post("/api/v1/places", json=bad, headers=OP).status_code == 422
    assert client.post("/api/v1/places", json={"name": "y", "flags": ["f"] * 17},
                       headers=OP).status_code == 422
