"""Places get names people read, and the operator (or the agent mapping a place, while it
holds the place's token) can rename them: ``PATCH /api/v1/places/{id}``."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.server.conftest import OP, new_place, register


def test_operator_renames_a_place_and_the_list_shows_the_new_name(client: TestClient) -> None:
    pid = new_place(client, "aike-1-4")
    r = client.patch(f"/api/v1/places/{pid}", json={"name": "room-4"}, headers=OP)
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "room-4"
    names = [p["name"] for p in client.get("/api/v1/places", headers=OP).json()]
    assert names == ["room-4"]


def test_the_agent_holding_the_token_may_rename_its_place(client: TestClient) -> None:
    a = register(client, "mapper")
    pid = new_place(client, "mapper-7", a.headers)
    assert client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201
    r = client.patch(f"/api/v1/places/{pid}", json={"name": "corridor-7"}, headers=a.headers)
    assert r.status_code == 200, r.text
    assert client.get(f"/api/v1/places/{pid}", headers=OP).json()["name"] == "corridor-7"


def test_an_agent_without_the_token_may_not_rename(client: TestClient) -> None:
    holder, other = register(client, "holder"), register(client, "other")
    pid = new_place(client, "p-1", holder.headers)
    # nobody holds the token: not even the creator may rename it
    r = client.patch(f"/api/v1/places/{pid}", json={"name": "x-1"}, headers=holder.headers)
    assert r.status_code == 403 and r.json()["code"] == "forbidden", r.text
    client.post(f"/api/v1/places/{pid}/lease", headers=holder.headers)
    r = client.patch(f"/api/v1/places/{pid}", json={"name": "x-1"}, headers=other.headers)
    assert r.status_code == 403, r.text
    assert client.get(f"/api/v1/places/{pid}", headers=OP).json()["name"] == "p-1"


def test_a_taken_or_bad_name_is_refused_and_changes_nothing(client: TestClient) -> None:
    first, second = new_place(client, "room-1"), new_place(client, "room-2")
    r = client.patch(f"/api/v1/places/{second}", json={"name": "room-1"}, headers=OP)
    assert r.status_code == 409 and r.json()["code"] == "name_taken", r.text
    for body in ({"name": ""}, {"name": "has space"}, {"name": "x" * 101}, {},
                 {"name": "ok", "id": first}):
        r = client.patch(f"/api/v1/places/{second}", json=body, headers=OP)
        assert r.status_code == 422, (body, r.text)
    assert client.get(f"/api/v1/places/{second}", headers=OP).json()["name"] == "room-2"
    assert client.patch("/api/v1/places/999", json={"name": "z"}, headers=OP).status_code == 404
