"""Clean edges: text no database can store, loose types and unparsable bodies are refused
with a clear ``{code, detail}`` answer, alike on SQLite and Postgres, and the OpenAPI lists
every status a route can give."""

from __future__ import annotations

import json

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from shared.grid import OccupancyGrid
from tests.server.conftest import OP, new_place, register


@pytest.mark.parametrize("query", ["name=%00", "name=a%00b", "place_id=%00"])
def test_nul_in_a_query_is_422_on_both_databases(client: TestClient, query: str) -> None:
    # Postgres answered 503 "the database did not answer" for ?name=%00, SQLite 200
    route = "/api/v1/gateways" if query.startswith("place_id") else "/api/v1/places"
    r = client.get(f"{route}?{query}", headers=OP)
    assert r.status_code == 422 and r.json()["code"] == "invalid", r.text


@pytest.mark.parametrize("text", ["a\x00b", "\ud800"])
def test_unstorable_text_in_a_body_is_422(client: TestClient, text: str) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    # json.dumps writes both as \\u escapes, which JSON allows and a database does not
    bodies = [
        ("POST", "/api/v1/places", {"name": "room", "features": {"note": text}}, OP),
        ("POST", "/api/v1/places", {"name": "room", "features": {text: 1}}, OP),
        ("PUT", f"/api/v1/agents/{a.id}/state", {"mode": "idle", "status": {"s": text}},
         a.headers),
    ]
    for method, route, body, who in bodies:
        r = client.request(method, route, content=json.dumps(body),
                           headers={**who, "Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["code"] == "invalid", (route, r.text)
    assert client.get(f"/api/v1/places/{pid}", headers=OP).status_code == 200


def test_booleans_and_strings_are_not_numbers(client: TestClient) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    lease = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()
    assert lease["fencing"] == 1
    grid = OccupancyGrid.unknown(3, 3).to_wire()
    for fencing in (True, "1", 1.0):  # each once read as fencing 1
        r = client.post(f"/api/v1/places/{pid}/maps", json={**grid, "fencing": fencing},
                        headers=a.headers)
        assert r.status_code == 422 and "fencing" in r.json()["detail"], (fencing, r.text)
    for bad in ({"x": True}, {"place_id": "1"}, {"battery": "50"}):
        r = client.put(f"/api/v1/agents/{a.id}/state", json={"mode": "idle", **bad},
                       headers=a.headers)
        assert r.status_code == 422, (bad, r.text)
    # a whole number where a real is asked for is a number
    assert client.put(f"/api/v1/agents/{a.id}/state", json={"mode": "idle", "x": 1},
                      headers=a.headers).status_code == 200
    r = client.post(f"/api/v1/places/{pid}/maps", json={**grid, "fencing": 1},
                    headers=a.headers)
    assert r.status_code == 201, r.text


@pytest.mark.parametrize(("body", "status", "code"), [
    (b"\xff\xfe{}", 422, "invalid"),  # not UTF-8: FastAPI's JSON decode error
    (b"[" * 100_000 + b"]" * 100_000, 400, "bad_request"),  # past the parser's depth
])
def test_an_unparsable_body_is_answered_in_the_documented_shape(
        client: TestClient, body: bytes, status: int, code: str) -> None:
    r = client.post("/api/v1/places", content=body,
                    headers={**OP, "Content-Type": "application/json"})
    assert r.status_code == status and r.json()["code"] == code, r.text
    assert set(r.json()) == {"code", "detail"}


def test_every_route_documents_400_with_the_error_shape(app: FastAPI) -> None:
    spec = app.openapi()
    for path, ops in spec["paths"].items():
        if not path.startswith("/api/v1"):
            continue
        for method, op in ops.items():
            bad = op["responses"].get("400")
            assert bad is not None, (method, path)
            ref = bad["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/ErrorPublic"), (method, path)
    assert set(spec["components"]["schemas"]["ErrorPublic"]["required"]) == {"code", "detail"}
