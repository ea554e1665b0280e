"""List routes page with a cursor (``?limit=&after=``, Link / X-Next-After) and filter; pages
are complete and stable while items are inserted between them; without ``limit`` the answer
is the plain list it always was."""

from __future__ import annotations

import base64
import random
from collections.abc import Callable
from typing import Any

from fastapi.testclient import TestClient

from tests.server.conftest import OP, new_place, register


def _walk(client: TestClient, path: str, limit: int, key: str = "id",
          between: Callable[[int], None] | None = None, **params: Any) -> list[dict[str, Any]]:
    """Every page of ``path`` by its Link headers; ``between(page_no)`` runs after each."""
    out: list[dict[str, Any]] = []
    r = client.get(path, params={**params, "limit": limit}, headers=OP)
    for page_no in range(10_000):
        assert r.status_code == 200, r.text
        page = r.json()
        assert len(page) <= limit
        out += page
        if between is not None:
            between(page_no)
        if "link" not in r.headers:
            assert "x-next-after" not in r.headers
            return out
        assert r.headers["x-next-after"] == str(page[-1][key])
        nxt = r.headers["link"].split(">")[0].lstrip("<")
        assert 'rel="next"' in r.headers["link"]
        r = client.get(nxt, headers=OP)
    raise AssertionError("paging did not end")


def test_agent_pages_are_complete_and_stable_under_concurrent_registrations(
        client: TestClient) -> None:
    before = [register(client, f"a{i}").id for i in range(23)]
    added: list[int] = []

    def register_more(page_no: int) -> None:  # new agents land while the operator pages
        added.extend(register(client, f"late{page_no}-{j}").id for j in range(2))

    seen = [a["id"] for a in _walk(client, "/api/v1/agents", 5, between=register_more)]
    assert len(seen) == len(set(seen))  # none twice
    assert seen == sorted(seen)  # in id order
    assert set(before) <= set(seen)  # none that existed when paging began is missed
    assert set(seen) <= set(before) | set(added)
    # without limit: the plain list, as every client reads it
    plain = client.get("/api/v1/agents", headers=OP)
    assert "link" not in plain.headers
    assert [a["id"] for a in plain.json()] == sorted(before + added)


def test_agent_filters_see_the_newest_states(client: TestClient) -> None:
    agents = [register(client, f"a{i}") for i in range(9)]
    pid = new_place(client, "hall")
    rng = random.Random(3)
    modes = {}
    for a in agents:
        modes[a.id] = rng.choice(["exploring", "idle"])
        for _ in range(2):  # the second report is taken in memory, not yet written
            r = client.put(f"/api/v1/agents/{a.id}/state", headers=a.headers,
                           json={"mode": modes[a.id],
                                 "place_id": pid if a.id % 2 else None})
            assert r.status_code == 200
    client.post(f"/api/v1/agents/{agents[0].id}/commands", json={"command": "pause"},
                headers=OP)
    exploring = _walk(client, "/api/v1/agents", 2, mode="exploring")
    assert [a["id"] for a in exploring] == sorted(i for i, m in modes.items() if m == "exploring")
    in_hall = _walk(client, "/api/v1/agents", 3, place_id=pid)
    assert [a["id"] for a in in_hall] == [a.id for a in agents if a.id % 2]
    paused = client.get("/api/v1/agents", params={"state": "paused"}, headers=OP).json()
    assert [a["id"] for a in paused] == [agents[0].id]
    assert client.get("/api/v1/agents", params={"mode": "flying"}, headers=OP
                      ).status_code == 422


def test_place_gateway_and_map_pages_are_complete(client: TestClient) -> None:
    pids = [new_place(client, f"p{i}") for i in range(7)]
    extra: list[int] = []
    seen = _walk(client, "/api/v1/places", 3,
                 between=lambda n: extra.append(new_place(client, f"late{n}")))
    ids = [p["id"] for p in seen]
    assert len(ids) == len(set(ids)) and set(pids) <= set(ids) <= set(pids) | set(extra)
    for i in range(5):
        r = client.post("/api/v1/gateways", headers=OP,
                        json={"place_a": pids[0], "x": float(i), "y": 0.0, "width": 0.9})
        assert r.status_code == 201
    client.post("/api/v1/gateways", headers=OP,
                json={"place_a": pids[1], "x": 0.0, "y": 0.0, "width": 0.9})
    gws = _walk(client, "/api/v1/gateways", 2, place_id=pids[0])
    assert len(gws) == 5 and all(g["place_a"] == pids[0] for g in gws)
    # map versions: keyed by version
    a = register(client, "mapper")
    fencing = client.post(f"/api/v1/places/{pids[0]}/lease", headers=a.headers).json()["fencing"]
    grid = {"resolution": 0.1, "origin": [0.0, 0.0, 0.0], "width": 4, "height": 3,
            "data": base64.b64encode(bytes(12)).decode(), "fencing": fencing}
    for _ in range(6):
        r = client.post(f"/api/v1/places/{pids[0]}/maps", json=grid, headers=a.headers)
        assert r.status_code == 201, r.text
    versions = [m["version"] for m in _walk(client, f"/api/v1/places/{pids[0]}/maps", 4,
                                            key="version")]
    assert versions == [1, 2, 3, 4, 5, 6]
    assert [m["version"] for m in client.get(
        f"/api/v1/places/{pids[0]}/maps", params={"after": 4}, headers=OP).json()] == [5, 6]
    assert client.get(f"/api/v1/places/{pids[0]}/maps", params={"author": a.id + 1},
                      headers=OP).json() == []


def test_bad_page_parameters_are_422(client: TestClient) -> None:
    for params in ({"limit": 0}, {"limit": 1001}, {"after": -1}, {"limit": "x"}):
        r = client.get("/api/v1/agents", params=params, headers=OP)
        assert r.status_code == 422 and r.json()["code"] == "invalid", params
