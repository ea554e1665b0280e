"""Who may do what: every route against the operator, the agent itself, another agent, the
fleet key, a wrong key and no key. 401 for a missing or wrong key; 403 (or the object's own
conflict) for a right key on the wrong object or role."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from pike_server.routes import router
from pike_server.settings import Settings
from pike_server.ws import ws_router
from shared.grid import OccupancyGrid
from tests.server.conftest import FLEET, OP, make_settings, receive_json, register

WHO = ("none", "wrong", "fleet", "other", "op", "self")  # self last: its writes stick
_n = itertools.count()

Body = Callable[[], Any] | None
# method, path, body, {who: status}; unlisted callers: none/wrong 401, fleet 403.
Row = tuple[str, str, Body, dict[str, int]]


def _rows(client: TestClient, pid: int, gid: int, a_id: int) -> list[Row]:
    grid = OccupancyGrid.unknown(4, 4).to_wire()

    def map_body() -> dict[str, Any]:
        lease = client.get(f"/api/v1/places/{pid}", headers=OP).json()["lease"]
        return {**grid, "fencing": lease["fencing"]}

    def name() -> dict[str, Any]:
        return {"name": f"n{next(_n)}"}

    def link_body() -> dict[str, Any]:
        beyond = client.post("/api/v1/places", json=name(), headers=OP).json()["id"]
        return {"place_b": beyond, "x_b": 0.5, "y_b": -0.2}

    read = {"op": 200, "self": 200, "other": 200}
    agent_only = {"op": 403, "other": 403, "self": 200}
    operator = {"op": 200, "self": 403, "other": 403}
    place = f"/api/v1/places/{pid}"
    # the operator's orders and revocations go to an agent and a place of their own, so
    # that they leave the rows after them alone
    spare = register(client, f"spare{next(_n)}").id
    spare_place = client.post("/api/v1/places", json=name(), headers=OP).json()["id"]
    return [
        ("POST", "/api/v1/agents", name, {"fleet": 201, "op": 403, "self": 403, "other": 403}),
        ("GET", "/api/v1/agents", None, {"op": 200, "self": 403, "other": 403}),
        ("GET", f"/api/v1/agents/{a_id}", None, {"op": 200, "self": 200, "other": 403}),
        ("PUT", f"/api/v1/agents/{a_id}/state", lambda: {"mode": "idle"}, agent_only),
        ("POST", f"/api/v1/agents/{a_id}/commands", lambda: {"command": "resume"},
         {"op": 202, "self": 403, "other": 403}),
        ("POST", "/api/v1/commands", lambda: {"command": "resume"},
         {"op": 202, "self": 403, "other": 403}),
        ("POST", f"/api/v1/agents/{spare}/orders", lambda: {"mode": "explore"},
         {"op": 202, "self": 403, "other": 403}),
        ("POST", f"/api/v1/agents/{spare}/revoke", None, operator),
        # only an agent itself rotates its token (the spare one: "self" keeps its own)
        ("POST", f"/api/v1/agents/{spare}/token", None, {"op": 403, "self": 403, "other": 403}),
        ("POST", "/api/v1/places", name, {"op": 201, "self": 201, "other": 201}),
        ("PATCH", place, name, {"op": 200, "self": 200, "other": 403}),
        ("GET", "/api/v1/places", None, read),
        ("GET", place, None, read),
        # where the agents in a place stand: every agent plans around the others with it
        ("GET", f"{place}/positions", None, read),
        ("POST", f"{place}/lease", None, {"op": 403, "other": 409, "self": 201}),
        ("PUT", f"{place}/lease", None, {"op": 403, "other": 409, "self": 200}),
        ("POST", f"{place}/maps", map_body, {"op": 403, "other": 409, "self": 201}),
        ("GET", f"{place}/maps", None, read),
        ("GET", f"{place}/maps/latest", None, read),
        ("GET", f"{place}/maps/1", None, read),
        ("GET", f"{place}/maps/latest.pgm", None, read),
        ("GET", f"{place}/maps/latest.yaml", None, read),
        ("GET", f"{place}/maps/latest.png", None, read),
        ("POST", "/api/v1/gateways", lambda: {"place_a": pid, "x": 0, "y": 0, "width": 0.8},
         {"op": 201, "self": 201, "other": 201}),
        ("GET", "/api/v1/gateways", None, read),
        # only the reservation holder links a doorway to the place beyond
        ("PUT", f"/api/v1/gateways/{gid}", link_body, {"op": 403, "other": 403, "self": 200}),
        ("POST", f"/api/v1/gateways/{gid}/reservation", None,
         {"op": 403, "other": 409, "self": 201}),
        ("PUT", f"/api/v1/gateways/{gid}/reservation", None,
         {"op": 403, "other": 409, "self": 200}),
        ("DELETE", f"/api/v1/gateways/{gid}/reservation", None,
         {"op": 403, "other": 204, "self": 204}),
        # any agent reports a failed crossing; only the operator clears them
        ("POST", f"/api/v1/gateways/{gid}/failures", lambda: {"reason": "blocked"},
         {"op": 403, "other": 201, "self": 201}),
        ("DELETE", f"/api/v1/gateways/{gid}/failures", None, operator),
        ("DELETE", f"{place}/lease", None, {"op": 403, "other": 204, "self": 204}),
        ("GET", "/api/v1/leases", None, read),
        ("DELETE", f"/api/v1/leases/place/{spare_place}", None, operator),
        ("GET", "/api/v1/map", None, read),
        ("GET", "/api/v1/map.png", None, read),
        ("GET", "/api/v1/map.pgm", None, read),
        ("GET", "/api/v1/map.yaml", None, read),
        ("GET", "/healthz", None, dict.fromkeys(WHO, 200)),
        # the load benchmark's yardstick: open to all on purpose, and it tells nothing
        ("GET", "/api/v1/noop", None, dict.fromkeys(WHO, 200)),
        ("GET", "/metrics", None, operator),
    ]


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    # every route is tried with a wrong key: far more failures than the default allowance
    # of failed authentications, which test_limits proves on its own
    return make_settings(db_url, tmp_path / "data", rate_auth_failures_per_min=100_000)


def test_every_route_checks_its_caller(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = client.post("/api/v1/places", json={"name": "hall"}, headers=a.headers).json()["id"]
    gid = client.post("/api/v1/gateways", json={"place_a": pid, "x": 1, "y": 1, "width": 0.8},
                      headers=a.headers).json()["id"]
    fencing = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
    client.post(f"/api/v1/places/{pid}/maps",
                json={**OccupancyGrid.unknown(4, 4).to_wire(), "fencing": fencing},
                headers=a.headers)
    client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers)
    headers = {"none": {}, "wrong": {"Authorization": "Bearer pka_not-a-token"},
               "fleet": FLEET, "other": b.headers, "op": OP, "self": a.headers}
    rows = _rows(client, pid, gid, a.id)
    failures = []
    for method, path, body, expect in rows:
        for who in WHO:
            want = expect.get(who, 401 if who in ("none", "wrong") else 403)
            kw = {"json": body()} if body is not None else {}
            r = client.request(method, path, headers=headers[who], **kw)
            if r.status_code != want:
                failures.append(f"{method} {path} as {who}: {r.status_code} != {want} {r.text}")
            elif r.status_code >= 400:
                assert set(r.json()) >= {"code", "detail"}
    assert not failures, "\n".join(failures)
    covered = {(m, _template(p)) for m, p, _, _ in rows}
    in_schema = {(m.upper(), p) for p, ops in client.get("/openapi.json").json()["paths"].items()
                 for m in ops}
    # ... and the API's routes left out of the schema (include_in_schema=False) as well
    routed = {(m, r.path) for r in router.routes if isinstance(r, APIRoute)
              for m in r.methods}
    assert in_schema | routed <= covered, (in_schema | routed) - covered


def test_every_websocket_route_checks_its_caller(client: TestClient) -> None:
    # the same callers as above, on each websocket route the server has: a refusal is the
    # close code (4401 no or wrong key, 4403 a right key for another role or agent); the
    # right caller's first message is the route's own. A key comes in the header; with
    # none, the first message is a bare hello (the route wants an auth message first).
    a, b = register(client, "alpha"), register(client, "beta")
    headers = {"none": {}, "wrong": {"Authorization": "Bearer pka_not-a-token"},
               "fleet": FLEET, "other": b.headers, "op": OP, "self": a.headers}
    want = {
        "/api/v1/agents/{agent_id}/session": {"none": 4401, "wrong": 4401, "fleet": 4403,
                                              "other": 4403, "op": 4403, "self": "command"},
        "/api/v1/events": {"none": 4401, "wrong": 4401, "fleet": 4403, "other": 4403,
                           "op": "snapshot", "self": 4403},
    }
    assert {r.path for r in ws_router.routes if isinstance(r, APIWebSocketRoute)} == set(want)
    failures = []
    for path, expect in want.items():
        url = path.replace("{agent_id}", str(a.id))
        for who in WHO:
            try:
                with client.websocket_connect(url, headers=headers[who]) as ws:
                    if not headers[who]:
                        ws.send_json({"type": "hello"})
                    got: int | str = str(receive_json(ws).get("type"))
            except WebSocketDisconnect as exc:
                got = int(exc.code)
            if got != expect[who]:
                failures.append(f"{path} as {who}: {got} != {expect[who]}")
    assert not failures, "\n".join(failures)


def _template(path: str) -> str:
    parts = path.split("/")
    out = []
    for i, part in enumerate(parts):
        if part.isdigit():
            name = {"agents": "agent_id", "places": "place_id", "gateways": "gateway_id",
                    "maps": "version", "place": "resource_id"}[parts[i - 1]]
            out.append("{" + name + "}")
        elif part == "place" and parts[i - 1] == "leases":
            out.append("{kind}")
        else:
            out.append(part)
    return "/".join(out)


def test_other_agents_release_does_not_free_the_holders_lease(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = client.post("/api/v1/places", json={"name": "hall"}, headers=OP).json()["id"]
    client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert client.delete(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code == 204
    assert client.get(f"/api/v1/places/{pid}", headers=OP).json()["lease"]["holder"] == a.id


def test_agents_see_only_their_own_leases(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = client.post("/api/v1/places", json={"name": "hall"}, headers=OP).json()["id"]
    client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert len(client.get("/api/v1/leases", headers=a.headers).json()) == 1
    assert client.get("/api/v1/leases", headers=b.headers).json() == []
    assert len(client.get("/api/v1/leases", headers=OP).json()) == 1


def test_malformed_authorization_headers_are_401(client: TestClient) -> None:
    for value in ("", "Bearer", "Basic abc", "Bearer " + "x" * 500, "bearer\tpka_"):
        r = client.get("/api/v1/places", headers={"Authorization": value})
        assert r.status_code == 401, value
        assert r.json()["code"] == "not_authorized"
