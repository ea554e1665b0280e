"""Registration, state, liveness and operator commands."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.server.conftest import FLEET, OP, FakeClock, new_place, register


def test_register_returns_token_once_and_duplicate_name_conflicts(client: TestClient) -> None:
    a = register(client, "alpha")
    assert a.token.startswith("pka_") and a.id >= 1
    r = client.post("/api/v1/agents", json={"name": "alpha"}, headers=FLEET)
    assert r.status_code == 409 and r.json()["code"] == "name_taken"
    listed = client.get("/api/v1/agents", headers=OP).json()
    assert [x["name"] for x in listed] == ["alpha"]
    assert "token" not in listed[0] and "token_hash" not in listed[0]


def test_register_refuses_unknown_fields_and_bad_names(client: TestClient) -> None:
    r = client.post("/api/v1/agents", json={"name": "x", "role": "operator"}, headers=FLEET)
    assert r.status_code == 422 and r.json()["code"] == "invalid"
    assert "role" in r.json()["detail"]
    # a name that reads as an id (digits alone, or the CLI's #) would make `pike halt 1`
    # ambiguous
    for bad in ("", " ", "a" * 101, "bad name", "é", "1", "007", "#3"):
        r = client.post("/api/v1/agents", json={"name": bad}, headers=FLEET)
        assert r.status_code == 422, bad


def test_state_update_is_recorded_and_shown(client: TestClient, clock: FakeClock) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    clock.advance(5)
    body = {"mode": "exploring", "place_id": pid, "x": 1.5, "y": -2.0, "theta": 0.3,
            "battery": 80, "status": {"note": "ok", "sonar": 8}}
    r = client.put(f"/api/v1/agents/{a.id}/state", json=body, headers=a.headers)
    assert r.status_code == 200, r.text
    got = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
    assert (got["mode"], got["place_id"], got["x"], got["y"], got["theta"]) == (
        "exploring", pid, 1.5, -2.0, 0.3)
    assert got["state"] == "running" and got["status"] == {"note": "ok", "sonar": 8}


def test_state_refuses_out_of_range_and_unknown_place(client: TestClient) -> None:
    a = register(client, "alpha")
    url = f"/api/v1/agents/{a.id}/state"
    for body in ({"mode": "flying"}, {"mode": "idle", "x": 1e9}, {"mode": "idle", "z": 1},
                 {"mode": "idle", "battery": -1}, {"mode": "idle", "place_id": 2**40}):
        r = client.put(url, json=body, headers=a.headers)
        assert r.status_code == 422, body
    r = client.put(url, json={"mode": "idle", "place_id": 999}, headers=a.headers)
    assert r.status_code == 422 and "999" in r.json()["detail"]


def test_silent_agent_is_lost_and_its_lease_lapses(client: TestClient, clock: FakeClock,
                                                   settings: object) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    assert client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201
    clock.advance(25)  # past nothing yet: lease TTL is 30 s, agent timeout 30 s
    client.put(f"/api/v1/agents/{b.id}/state", json={"mode": "idle"}, headers=b.headers)
    assert client.post(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code == 409
    clock.advance(6)  # alpha silent for 31 s
    shown = {x["name"]: x["state"] for x in client.get("/api/v1/agents", headers=OP).json()}
    assert shown == {"alpha": "lost", "beta": "running"}
    assert client.get(f"/api/v1/places/{pid}", headers=OP).json()["lease"] is None
    r = client.post(f"/api/v1/places/{pid}/lease", headers=b.headers)
    assert r.status_code == 201 and r.json()["fencing"] == 2


def test_lost_agent_that_returns_does_not_get_its_lease_back(client: TestClient,
                                                             clock: FakeClock) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    clock.advance(29)
    # A lease that has not run out by TTL is still dropped once its holder was lost.
    client.app.state.pike.settings.agent_timeout_s = 10  # type: ignore[attr-defined]
    r = client.put(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"


def test_commands_are_stored_with_a_version_and_idempotent(client: TestClient) -> None:
    a = register(client, "alpha")
    url = f"/api/v1/agents/{a.id}/commands"
    r1 = client.post(url, json={"command": "pause"}, headers=OP)
    assert r1.status_code == 202 and r1.json()["state"] == "paused"
    r2 = client.post(url, json={"command": "pause"}, headers=OP)
    assert r2.json()["command_version"] == r1.json()["command_version"]
    assert r2.json()["changed"] is False
    got = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
    assert got["state"] == "paused" and got["command_version"] == 1
    r3 = client.post(url, json={"command": "resume"}, headers=OP)
    assert r3.json()["command_version"] == 2 and r3.json()["state"] == "running"
    assert client.post(url, json={"command": "jump"}, headers=OP).status_code == 422
    assert client.post("/api/v1/agents/999/commands", json={"command": "halt"},
                       headers=OP).status_code == 404


def test_command_all_reaches_every_agent(client: TestClient) -> None:
    ids = [register(client, f"a{i}").id for i in range(3)]
    r = client.post("/api/v1/commands", json={"command": "halt"}, headers=OP)
    assert r.status_code == 202
    assert sorted(x["agent_id"] for x in r.json()["agents"]) == ids
    states = {x["state"] for x in client.get("/api/v1/agents", headers=OP).json()}
    assert states == {"halted"}


def test_halt_releases_leases_and_blocks_new_ones_until_resumed(client: TestClient) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    gid = client.post("/api/v1/gateways", json={"place_a": pid, "x": 1, "y": 0, "width": 0.9},
                      headers=OP).json()["id"]
    assert client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers
                       ).status_code == 201
    client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "halt"}, headers=OP)
    assert client.get("/api/v1/leases", headers=OP).json() == []
    r = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "agent_halted"
    r = client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "agent_halted"
    assert client.get(f"/api/v1/agents/{a.id}", headers=OP).json()["mode"] == "idle"
    # resume promises nothing to a halted agent: refused; an order is its way back to work
    r = client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "resume"}, headers=OP)
    assert r.status_code == 409 and r.json()["code"] == "agent_halted"
    assert "order" in r.json()["detail"]
    r = client.post(f"/api/v1/agents/{a.id}/orders", json={"mode": "explore"}, headers=OP)
    assert r.status_code == 202 and r.json()["state"] == "running"
    assert client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201


def test_state_report_after_being_lost_finds_leases_lapsed(client: TestClient,
                                                           clock: FakeClock) -> None:
    client.app.state.pike.settings.lease_ttl_s = 300  # type: ignore[attr-defined]
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    assert client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201
    clock.advance(31)  # lost (timeout 30 s) long before the token's TTL runs out
    pike = client.app.state.pike  # type: ignore[attr-defined]
    from pike_server.schemas import AgentStateIn

    pike.report_state(a.id, AgentStateIn(mode="idle"))  # e.g. over its websocket session
    assert client.get("/api/v1/leases", headers=OP).json() == []
    r = client.put(f"/api/v1/places/{pid}/lease", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"


def test_any_request_after_being_lost_finds_leases_lapsed_and_a_live_agent_keeps_its_own(
        client: TestClient, clock: FakeClock) -> None:
    # the token check of an agent silent past TOUCH_INTERVAL_S notes it heard from: one that
    # was lost meanwhile (agent timeout 30 s) finds its leases lapsed first; one still live
    # keeps its own (the live case is one conditional UPDATE, the lost one the full lapse)
    client.app.state.pike.settings.lease_ttl_s = 300  # type: ignore[attr-defined]
    a, b = register(client, "alpha"), register(client, "beta")
    hall, room = new_place(client, "hall"), new_place(client, "room")
    assert client.post(f"/api/v1/places/{hall}/lease", headers=a.headers).status_code == 201
    assert client.post(f"/api/v1/places/{room}/lease", headers=b.headers).status_code == 201
    clock.advance(20)
    assert client.get("/api/v1/places", headers=b.headers).status_code == 200
    clock.advance(15)  # alpha silent 35 s: lost; beta heard 15 s ago
    assert client.get("/api/v1/places", headers=a.headers).status_code == 200
    assert client.get("/api/v1/places", headers=b.headers).status_code == 200
    held = [(x["resource_id"], x["holder"]) for x in client.get("/api/v1/leases",
                                                                  headers=OP).json()]
    assert held == [(room, b.id)]
    shown = {x["name"]: x["state"] for x in client.get("/api/v1/agents", headers=OP).json()}
    assert shown == {"alpha": "running", "beta": "running"}  # both heard from just now
    r = client.put(f"/api/v1/places/{hall}/lease", headers=a.headers)
    assert r.status_code == 409 and r.json()["code"] == "lease_expired"
    assert client.put(f"/api/v1/places/{room}/lease", headers=b.headers).status_code == 200


def test_an_agent_sees_where_the_others_in_a_place_stand_and_nothing_more(
        client: TestClient) -> None:
    # agents plan around each other: any agent reads the positions of the agents in a place
    # (in its frame); who they are beyond an id, and the rest of the fleet list, stay the
    # operator's (GET /agents is the operator's)
    a, b, c = register(client, "alpha"), register(client, "beta"), register(client, "gamma")
    here, there = new_place(client, "here"), new_place(client, "there")
    for agent, place, x in ((a, here, 1.0), (b, here, 2.5), (c, there, 7.0)):
        r = client.put(f"/api/v1/agents/{agent.id}/state", headers=agent.headers,
                       json={"mode": "exploring", "place_id": place, "x": x, "y": -0.5,
                             "theta": 0.25})
        assert r.status_code == 200, r.text
    r = client.get(f"/api/v1/places/{here}/positions", headers=c.headers)
    assert r.status_code == 200, r.text
    assert [(p["agent_id"], p["x"], p["y"], p["theta"]) for p in r.json()] == [
        (a.id, 1.0, -0.5, 0.25), (b.id, 2.5, -0.5, 0.25)]
    assert set(r.json()[0]) == {"agent_id", "state", "x", "y", "theta", "last_seen"}
    # an agent that gave no position is not in the answer, nor one elsewhere
    d = register(client, "delta")
    assert client.put(f"/api/v1/agents/{d.id}/state", headers=d.headers,
                      json={"mode": "idle", "place_id": there}).status_code == 200
    there_now = client.get(f"/api/v1/places/{there}/positions", headers=OP).json()
    assert [p["agent_id"] for p in there_now] == [c.id]
    assert client.get("/api/v1/places/99999/positions", headers=a.headers).status_code == 404
    assert client.get("/api/v1/agents", headers=a.headers).status_code == 403
