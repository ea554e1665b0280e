"""Refinement tokens and gateway reservations: exclusivity, fencing, expiry, renewal."""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor

from fastapi.testclient import TestClient

from shared.grid import OccupancyGrid
from tests.server.conftest import OP, AgentCred, FakeClock, new_place, register

RACERS = 32
ROUNDS = 3


def _grid_body(fencing: int, fill: float = 0.5) -> dict[str, object]:
    grid = OccupancyGrid.unknown(8, 12)
    grid.data[:, :] = fill
    return {**grid.to_wire(), "fencing": fencing}


def _race(client: TestClient, agents: list[AgentCred], url: str) -> list[int]:
    barrier = threading.Barrier(len(agents))

    def claim(a: AgentCred) -> int:
        barrier.wait(10)
        return client.post(url, headers=a.headers).status_code

    with ThreadPoolExecutor(len(agents)) as pool:
        return list(pool.map(claim, agents))


def test_32_way_lease_race_has_exactly_one_winner_every_round(client: TestClient) -> None:
    agents = [register(client, f"r{i}") for i in range(RACERS)]
    for rnd in range(ROUNDS):
        pid = new_place(client, f"race{rnd}")
        codes = _race(client, agents, f"/api/v1/places/{pid}/lease")
        assert codes.count(201) == 1, codes
        assert codes.count(409) == RACERS - 1, codes
        leases = [x for x in client.get("/api/v1/leases", headers=OP).json()
                  if x["resource_id"] == pid and x["kind"] == "place"]
        assert len(leases) == 1 and leases[0]["fencing"] == 1


def test_32_way_gateway_race_has_exactly_one_winner(client: TestClient) -> None:
    agents = [register(client, f"g{i}") for i in range(RACERS)]
    pid = new_place(client, "room")
    gid = client.post("/api/v1/gateways", json={"place_a": pid, "x": 0, "y": 1, "width": 0.8},
                      headers=OP).json()["id"]
    codes = _race(client, agents, f"/api/v1/gateways/{gid}/reservation")
    assert codes.count(201) == 1 and codes.count(409) == RACERS - 1, codes


def test_acquire_lease_held_by_other_agent_conflicts_with_holder(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    grant = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()
    r = client.post(f"/api/v1/places/{pid}/lease", headers=b.headers)
    assert r.status_code == 409
    body = r.json()
    assert body["code"] == "place_leased" and body["holder"] == a.id
    assert body["expires_at"] == grant["expires_at"]


def test_write_after_expiry_and_regrant_is_refused_as_stale(client: TestClient,
                                                           clock: FakeClock) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    fa = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
    assert client.post(f"/api/v1/places/{pid}/maps", json=_grid_body(fa),
                       headers=a.headers).status_code == 201
    clock.advance(31)  # alpha's token ran out
    r = client.post(f"/api/v1/places/{pid}/maps", json=_grid_body(fa), headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "stale_fencing"
    for who in (a, b):  # keep both alive
        client.put(f"/api/v1/agents/{who.id}/state", json={"mode": "idle"}, headers=who.headers)
    fb = client.post(f"/api/v1/places/{pid}/lease", headers=b.headers).json()["fencing"]
    assert fb > fa
    r = client.post(f"/api/v1/places/{pid}/maps", json=_grid_body(fa), headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "stale_fencing"
    # Even the new holder may not write with the old number.
    r = client.post(f"/api/v1/places/{pid}/maps", json=_grid_body(fa), headers=b.headers)
    assert r.status_code == 409 and r.json()["code"] == "stale_fencing"
    r = client.post(f"/api/v1/places/{pid}/maps", json=_grid_body(fb), headers=b.headers)
    assert r.status_code == 201 and r.json()["version"] == 2
    r = client.put(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "place_leased"


def test_fencing_only_grows_across_grants_and_releases(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    seen = []
    for who in (a, b, a, a, b):
        r = client.post(f"/api/v1/places/{pid}/lease", headers=who.headers)
        assert r.status_code == 201, r.text
        seen.append(r.json()["fencing"])
        assert client.delete(f"/api/v1/places/{pid}/lease", headers=who.headers
                             ).status_code == 204
    assert seen == sorted(seen) and len(set(seen)) == len(seen)


def test_renewal_extends_and_expiry_frees_the_token(client: TestClient, clock: FakeClock) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    g1 = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()
    clock.advance(20)
    r = client.put(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 200
    assert r.json()["fencing"] == g1["fencing"] and r.json()["expires_at"] > g1["expires_at"]
    clock.advance(20)  # 40 s after the grant, 20 s after renewal: still held
    client.put(f"/api/v1/agents/{b.id}/state", json={"mode": "idle"}, headers=b.headers)
    assert client.post(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code == 409
    clock.advance(11)  # 31 s after renewal: lapsed
    r = client.put(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"
    assert client.get(f"/api/v1/places/{pid}", headers=OP).json()["lease"] is None
    r = client.post(f"/api/v1/places/{pid}/lease", headers=b.headers)
    assert r.status_code == 201 and r.json()["fencing"] == g1["fencing"] + 1


def test_stale_release_is_ignored(client: TestClient, clock: FakeClock) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    clock.advance(31)
    client.put(f"/api/v1/agents/{b.id}/state", json={"mode": "idle"}, headers=b.headers)
    fb = client.post(f"/api/v1/places/{pid}/lease", headers=b.headers).json()["fencing"]
    assert client.delete(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 204
    lease = client.get(f"/api/v1/places/{pid}", headers=OP).json()["lease"]
    assert lease["holder"] == b.id and lease["fencing"] == fb


def test_gateway_reservation_is_exclusive_until_released_or_expired(client: TestClient,
                                                                    clock: FakeClock) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    p1, p2 = new_place(client, "room"), new_place(client, "hall")
    r = client.post("/api/v1/gateways", json={"place_a": p1, "place_b": p2, "x": 2, "y": 0,
                                              "width": 0.9, "x_b": 0, "y_b": 3}, headers=a.headers)
    assert r.status_code == 201
    gid = r.json()["id"]
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers
                       ).status_code == 201
    r = client.post(f"/api/v1/gateways/{gid}/reservation", headers=b.headers)
    assert r.status_code == 409
    assert r.json()["code"] == "gateway_reserved" and r.json()["holder"] == a.id
    shown = client.get("/api/v1/gateways", params={"place_id": p2}, headers=OP).json()
    assert shown[0]["reservation"]["holder"] == a.id
    assert client.delete(f"/api/v1/gateways/{gid}/reservation", headers=a.headers
                         ).status_code == 204
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=b.headers
                       ).status_code == 201
    clock.advance(16)  # reservation TTL is 15 s
    client.put(f"/api/v1/agents/{a.id}/state", json={"mode": "idle"}, headers=a.headers)
    r = client.put(f"/api/v1/gateways/{gid}/reservation", headers=b.headers)
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers
                       ).status_code == 201


def test_gateway_needs_existing_distinct_places_and_sane_width(client: TestClient) -> None:
    pid = new_place(client, "room")
    for body in ({"place_a": 99, "x": 0, "y": 0, "width": 0.8},
                 {"place_a": pid, "place_b": pid, "x": 0, "y": 0, "width": 0.8},
                 {"place_a": pid, "x": 0, "y": 0, "width": 50},
                 {"place_a": pid, "x": 0, "y": 0, "width": 0.8, "holder": 1}):
        assert client.post("/api/v1/gateways", json=body, headers=OP).status_code == 422, body


def test_a_gateway_keeps_its_direction_and_confidence_and_refuses_bad_ones(
        client: TestClient) -> None:
    # issue 9: each gateway carries the direction across it and the detector's confidence,
    # on the server as in the explorer's JSON; both may be left out (None), never be nonsense
    pid = new_place(client, "room")
    body = {"place_a": pid, "x": 1.0, "y": 2.0, "width": 0.9, "direction": -1.5708,
            "confidence": 0.75}
    r = client.post("/api/v1/gateways", json=body, headers=OP)
    assert r.status_code == 201, r.text
    made = r.json()
    listed = client.get("/api/v1/gateways", headers=OP).json()
    assert [(g["direction"], g["confidence"]) for g in listed if g["id"] == made["id"]] == [
        (-1.5708, 0.75)]
    bare = client.post("/api/v1/gateways", json={"place_a": pid, "x": 3.0, "y": 2.0,
                                                "width": 0.9}, headers=OP).json()
    assert (bare["direction"], bare["confidence"]) == (None, None)
    for bad in ({"direction": 3.5}, {"direction": "north"}, {"confidence": 1.5},
                {"confidence": -0.1}, {"confidence": True}):
        r = client.post("/api/v1/gateways", json={**body, **bad}, headers=OP)
        assert r.status_code == 422 and r.json()["code"] == "invalid", (bad, r.text)
    nan = f'{{"place_a": {pid}, "x": 1, "y": 2, "width": 0.9, "direction": NaN}}'
    for bad_text in (nan, nan.replace('"direction"', '"confidence"')):
        r = client.post("/api/v1/gateways", content=bad_text,
                        headers={**OP, "content-type": "application/json"})
        assert r.status_code == 422 and r.json()["code"] == "invalid", (bad_text, r.text)


def test_leases_of_unknown_objects_are_not_found(client: TestClient) -> None:
    a = register(client, "alpha")
    for method, url in (("POST", "/api/v1/places/77/lease"), ("PUT", "/api/v1/places/77/lease"),
                        ("DELETE", "/api/v1/places/77/lease"),
                        ("POST", "/api/v1/gateways/77/reservation"),
                        ("POST", "/api/v1/places/77/maps")):
        kw = {"json": _grid_body(1)} if url.endswith("maps") else {}
        r = client.request(method, url, headers=a.headers, **kw)  # type: ignore[arg-type]
        assert r.status_code == 404 and r.json()["code"] == "not_found", (method, url)


def test_only_the_reservation_holder_links_a_gateway_and_only_once(client: TestClient) -> None:
    """PUT /gateways/{id} records the place beyond a doorway: the holder of the doorway's
    reservation may, once; anyone else is refused and the link does not change."""
    a, b = register(client, "linker"), register(client, "bystander")
    hall = client.post("/api/v1/places", json={"name": "hall-l"}, headers=a.headers).json()["id"]
    room = client.post("/api/v1/places", json={"name": "room-l"}, headers=a.headers).json()["id"]
    gid = client.post("/api/v1/gateways", json={"place_a": hall, "x": 1, "y": 2, "width": 0.9},
                      headers=a.headers).json()["id"]
    body = {"place_b": room, "x_b": 0.0, "y_b": -0.7}
    assert client.put(f"/api/v1/gateways/{gid}", json=body, headers=a.headers).status_code == 403
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers).status_code == 201
    r = client.put(f"/api/v1/gateways/{gid}", json=body, headers=b.headers)
    assert r.status_code == 403 and r.json()["code"] == "forbidden"
    r = client.put(f"/api/v1/gateways/{gid}", json=body, headers=a.headers)
    assert r.status_code == 200
    assert (r.json()["place_b"], r.json()["x_b"], r.json()["y_b"]) == (room, 0.0, -0.7)
    again = client.put(f"/api/v1/gateways/{gid}", json={**body, "x_b": 9.0}, headers=a.headers)
    assert again.status_code == 409
    g = next(x for x in client.get("/api/v1/gateways", headers=a.headers).json() if x["id"] == gid)
    assert g["x_b"] == 0.0


def test_two_apps_on_one_database_never_grant_twice(settings: object, clock: FakeClock) -> None:
    """Two app instances (two engines, two connection pools) share the database only."""
    from pike_server.app import create_app

    apps = [create_app(settings, clock=clock) for _ in range(2)]  # type: ignore[arg-type]
    try:
        with TestClient(apps[0]) as c0, TestClient(apps[1]) as c1:
            clients = [c0, c1]
            agents = [register(clients[i % 2], f"two{i}") for i in range(16)]
            for rnd in range(3):
                pid = new_place(c0, f"shared{rnd}")
                barrier = threading.Barrier(len(agents))

                def claim(i: int, pid: int = pid, barrier: threading.Barrier = barrier) -> int:
                    barrier.wait(10)
                    return clients[i % 2].post(f"/api/v1/places/{pid}/lease",
                                               headers=agents[i].headers).status_code

                with ThreadPoolExecutor(len(agents)) as pool:
                    codes = list(pool.map(claim, range(len(agents))))
                assert codes.count(201) == 1 and codes.count(409) == len(agents) - 1, codes
    finally:
        for app in apps:
            app.state.pike.engine.dispose()


def _gateway(client: TestClient, place_a: int, x: float, y: float, **kw: object) -> int:
    r = client.post("/api/v1/gateways", json={"place_a": place_a, "x": x, "y": y, "width": 0.9,
                                              **kw}, headers=OP)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def test_doorways_beside_each_other_are_reserved_as_one(client: TestClient,
                                                        clock: FakeClock) -> None:
    # a robot whose belief is off along a wall crosses the doorway beside the one it holds:
    # doorways in one wall within BESIDE_M of each other along it, in a place's frame (their
    # own side or the side beyond a linked one), are reserved as one; a doorway across the
    # corridor, a farther one and the holder itself are not held back, and a holder lost to
    # the server holds nothing. Gateways that say no direction: within BESIDE_M at all
    from shared.doorways import BESIDE_M, SAME_WALL_M

    a, b = register(client, "alpha"), register(client, "beta")
    hall, room = new_place(client, "hall"), new_place(client, "room")
    north = math.pi / 2  # across these doorways: their walls run east-west
    g1 = _gateway(client, hall, 0.0, 1.0, direction=north)
    g2 = _gateway(client, hall, BESIDE_M - 0.3, 1.0, direction=north)
    across = _gateway(client, hall, 0.5, 1.0 - (SAME_WALL_M + 1.0), direction=north)
    far = _gateway(client, hall, 2 * BESIDE_M + 0.5, 1.0, direction=north)
    linked = _gateway(client, hall, 0.0, -6.0, place_b=room, x_b=1.0, y_b=-0.7,
                      direction=north)
    in_room = _gateway(client, room, 1.0 + (BESIDE_M - 0.3), -0.7, direction=north)
    plain = [_gateway(client, room, 8.0, 8.0), _gateway(client, room, 9.0, 9.0)]  # 1.4 m
    url = "/api/v1/gateways/{}/reservation"
    assert client.post(url.format(g1), headers=a.headers).status_code == 201
    r = client.post(url.format(g2), headers=b.headers)
    assert r.status_code == 409
    assert r.json()["code"] == "gateway_reserved" and r.json()["holder"] == a.id
    assert f"gateway {g1}" in r.json()["detail"]
    assert client.post(url.format(across), headers=b.headers).status_code == 201
    assert client.post(url.format(far), headers=b.headers).status_code == 201
    assert client.post(url.format(g2), headers=a.headers).status_code == 201  # its own
    assert client.delete(url.format(g2), headers=a.headers).status_code == 204
    assert client.post(url.format(linked), headers=a.headers).status_code == 201
    r = client.post(url.format(in_room), headers=b.headers)
    assert r.status_code == 409 and f"gateway {linked}" in r.json()["detail"]
    assert client.post(url.format(plain[0]), headers=a.headers).status_code == 201
    assert client.post(url.format(plain[1]), headers=b.headers).status_code == 409
    assert client.delete(url.format(g1), headers=a.headers).status_code == 204
    assert client.delete(url.format(across), headers=b.headers).status_code == 204
    assert client.post(url.format(g2), headers=b.headers).status_code == 201
    # alpha goes silent past the agent timeout: its reservations hold nothing
    clock.advance(client.app.state.pike.settings.agent_timeout_s + 1)  # type: ignore[attr-defined]
    client.put(f"/api/v1/agents/{b.id}/state", json={"mode": "idle"}, headers=b.headers)
    assert client.post(url.format(in_room), headers=b.headers).status_code == 201
    assert client.post(url.format(plain[1]), headers=b.headers).status_code == 201


def test_a_race_for_doorways_beside_each_other_has_one_winner(client: TestClient) -> None:
    # half the racers claim one doorway, half the one beside it, at once: one claim wins in
    # all (the claims on one place's doorways decide one after another)
    agents = [register(client, f"b{i}") for i in range(RACERS)]
    pid = new_place(client, "corridor")
    gids = [_gateway(client, pid, 0.0, 1.0), _gateway(client, pid, 1.0, 1.0)]
    barrier = threading.Barrier(len(agents))

    def claim(i: int) -> int:
        barrier.wait(10)
        return client.post(f"/api/v1/gateways/{gids[i % 2]}/reservation",
                           headers=agents[i].headers).status_code

    with ThreadPoolExecutor(len(agents)) as pool:
        codes = list(pool.map(claim, range(len(agents))))
    assert codes.count(201) == 1 and codes.count(409) == RACERS - 1, codes
