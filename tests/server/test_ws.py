"""Live feeds: command delivery over the agent session (and after reconnect), map news, events."""

from __future__ import annotations

import json
import re
import time
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from aike_agent.client import AgentSession, PikeClient
from pike_server import ws as ws_module
from pike_server.domain import to_datetime
from shared.grid import OccupancyGrid
from tests.server.conftest import (
    HANG_S,
    OP,
    OPERATOR_KEY,
    FakeClock,
    ThreadServer,
    new_place,
    next_message,
    receive_json,
    register,
)


def test_session_gets_current_command_then_new_ones(client: TestClient) -> None:
    a = register(client, "alpha")
    url = f"/api/v1/agents/{a.id}/session"
    with client.websocket_connect(url, headers=a.headers) as ws:
        first = receive_json(ws)
        assert first == {"type": "command", "command": "resume", "state": "running",
                         "version": 0}
        client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "pause"}, headers=OP)
        msg = next_message(ws, "command")
        assert (msg["command"], msg["state"], msg["version"]) == ("pause", "paused", 1)
        client.post("/api/v1/commands", json={"command": "halt"}, headers=OP)
        assert next_message(ws, "command")["command"] == "halt"


def test_commanded_state_survives_a_reconnect(client: TestClient) -> None:
    a = register(client, "alpha")
    url = f"/api/v1/agents/{a.id}/session"
    with client.websocket_connect(url, headers=a.headers) as ws:
        assert receive_json(ws)["state"] == "running"
    client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "pause"}, headers=OP)
    with client.websocket_connect(url) as ws:  # this time by first message
        ws.send_json({"type": "auth", "token": a.token})
        msg = receive_json(ws)
        assert (msg["type"], msg["command"], msg["version"]) == ("command", "pause", 1)


def test_state_messages_update_the_agent_and_are_acked(client: TestClient) -> None:
    a = register(client, "alpha")
    with client.websocket_connect(f"/api/v1/agents/{a.id}/session", headers=a.headers) as ws:
        receive_json(ws)
        ws.send_json({"type": "state", "mode": "exploring", "x": 1.0, "y": 2.0, "theta": 0.5,
                      "seq": 7})
        assert next_message(ws, "ack")["seq"] == 7
        ws.send_json({"type": "state", "mode": "flying"})
        err = next_message(ws, "error")
        assert err["code"] == "invalid" and "mode" in err["detail"]
        ws.send_text("not json")
        assert next_message(ws, "error")["code"] == "invalid"
    got = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
    assert (got["mode"], got["x"], got["y"]) == ("exploring", 1.0, 2.0)


def test_session_refuses_missing_wrong_and_other_agents_tokens(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    url = f"/api/v1/agents/{a.id}/session"
    for headers, code in (({}, 4401), ({"Authorization": "Bearer pka_nope"}, 4401),
                          (b.headers, 4403), (OP, 4403)):
        with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(
                url, headers=headers) as ws:
            receive_json(ws)
        assert exc.value.code == code
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(
            "/api/v1/events", headers=a.headers) as ws:
        receive_json(ws)
    assert exc.value.code == 4403


def _closed_with(client: TestClient, url: str, first: Any = None,
                 headers: dict[str, str] | None = None) -> int:
    """The close code a socket to ``url`` ends with, after sending ``first`` (if not None)."""
    with pytest.raises(WebSocketDisconnect) as exc, client.websocket_connect(
            url, headers=headers or {}) as ws:
        if first is not None:
            ws.send_text(first if isinstance(first, str) else json.dumps(first))
        for _ in range(5):
            receive_json(ws)
    return int(exc.value.code)


def test_first_message_authenticates_both_feeds(client: TestClient) -> None:
    a = register(client, "alpha")
    with client.websocket_connect(f"/api/v1/agents/{a.id}/session") as ws:
        ws.send_json({"type": "auth", "token": a.token})
        assert receive_json(ws)["type"] == "command"
        ws.send_json({"type": "state", "mode": "idle", "x": 3.0, "seq": 1})
        assert next_message(ws, "ack")["seq"] == 1
    with client.websocket_connect("/api/v1/events") as ws:
        ws.send_json({"type": "auth", "token": OPERATOR_KEY})
        snap = receive_json(ws)
        assert snap["type"] == "snapshot" and snap["agents"][0]["x"] == 3.0


def test_first_message_refuses_wrong_missing_and_misplaced_keys(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    session, events = f"/api/v1/agents/{a.id}/session", "/api/v1/events"
    assert _closed_with(client, events, {"type": "auth", "token": "wrong-key"}) == 4401
    assert _closed_with(client, events, {"type": "auth", "token": a.token}) == 4403
    assert _closed_with(client, events, {"type": "hello"}) == 4401
    assert _closed_with(client, events, {"type": "auth", "token": 5}) == 4401
    assert _closed_with(client, events, {"type": "auth", "token": "x" * 600}) == 4401
    assert _closed_with(client, events, "not json") == 4401
    assert _closed_with(client, session, {"type": "auth", "token": b.token}) == 4403
    assert _closed_with(client, session, {"type": "auth", "token": OPERATOR_KEY}) == 4403
    assert _closed_with(client, session, {"type": "state", "mode": "idle"}) == 4401


def test_a_token_in_the_url_is_refused_even_when_right(client: TestClient) -> None:
    a = register(client, "alpha")
    assert _closed_with(client, f"/api/v1/agents/{a.id}/session?token={a.token}") == 4401
    assert _closed_with(client, f"/api/v1/events?token={OPERATOR_KEY}") == 4401
    # ... and with the right header as well: the URL alone decides
    assert _closed_with(client, f"/api/v1/events?token={OPERATOR_KEY}", headers=OP) == 4401


def test_a_silent_socket_is_closed_unauthenticated(client: TestClient,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ws_module, "AUTH_TIMEOUT_S", 0.05)
    assert _closed_with(client, "/api/v1/events") == 4401


def test_agents_that_fetched_a_place_hear_of_new_versions(client: TestClient) -> None:
    writer, reader = register(client, "writer"), register(client, "reader")
    pid = new_place(client, "hall")
    f = client.post(f"/api/v1/places/{pid}/lease", headers=writer.headers).json()["fencing"]
    grid = OccupancyGrid.unknown(5, 5).to_wire()
    client.post(f"/api/v1/places/{pid}/maps", json={**grid, "fencing": f}, headers=writer.headers)
    assert client.get(f"/api/v1/places/{pid}/maps/latest", headers=reader.headers
                      ).status_code == 200
    with client.websocket_connect(f"/api/v1/agents/{reader.id}/session",
                                  headers=reader.headers) as ws:
        receive_json(ws)
        client.post(f"/api/v1/places/{pid}/maps", json={**grid, "fencing": f},
                    headers=writer.headers)
        assert next_message(ws, "map_updated") == {"type": "map_updated", "place_id": pid,
                                                   "version": 2}
    # Offline when version 3 lands: told on the next connect.
    client.post(f"/api/v1/places/{pid}/maps", json={**grid, "fencing": f}, headers=writer.headers)
    with client.websocket_connect(f"/api/v1/agents/{reader.id}/session",
                                  headers=reader.headers) as ws:
        receive_json(ws)
        assert next_message(ws, "map_updated")["version"] == 3


def test_one_batch_poll_answers_every_session_as_its_own_poll_would(app: FastAPI,
                                                                    client: TestClient) -> None:
    # a process's sessions are polled in one batch (ws.SessionPolls): per agent it must say
    # what that agent's own poll says (commanded state, newer watched maps, a revoked
    # token), and leave out an agent that does not exist
    pike = app.state.pike
    writer, reader, paused, revoked = (register(client, n)
                                       for n in ("writer", "reader", "paused", "revoked"))
    pid, other = new_place(client, "hall"), new_place(client, "yard")
    grid = OccupancyGrid.unknown(5, 5).to_wire()
    for place in (pid, other):
        f = client.post(f"/api/v1/places/{place}/lease", headers=writer.headers).json()
        client.post(f"/api/v1/places/{place}/maps", json={**grid, "fencing": f["fencing"]},
                    headers=writer.headers)
        assert client.get(f"/api/v1/places/{place}/maps/latest",
                          headers=reader.headers).status_code == 200
        client.post(f"/api/v1/places/{place}/maps", json={**grid, "fencing": f["fencing"]},
                    headers=writer.headers)
    client.post(f"/api/v1/agents/{paused.id}/commands", json={"command": "pause"}, headers=OP)
    assert client.post(f"/api/v1/agents/{revoked.id}/revoke", headers=OP).status_code == 200
    ids = [writer.id, reader.id, paused.id, revoked.id]
    batch = pike.session_polls([*ids, max(ids) + 100])
    assert batch == {i: pike.session_poll(i) for i in ids}
    assert sorted(batch[reader.id].newer_maps) == [(pid, 2), (other, 2)]
    assert (batch[paused.id].commanded, batch[paused.id].command_version) == ("paused", 1)
    assert batch[revoked.id].refused is not None and batch[writer.id].refused is None


def test_operator_events_start_with_a_snapshot_then_changes(client: TestClient) -> None:
    a = register(client, "alpha")
    with client.websocket_connect("/api/v1/events", headers=OP) as ws:
        snap = receive_json(ws)
        assert snap["type"] == "snapshot" and [x["name"] for x in snap["agents"]] == ["alpha"]
        client.put(f"/api/v1/agents/{a.id}/state", json={"mode": "navigating"},
                   headers=a.headers)
        msg = next_message(ws, "agent")
        assert msg["agent"]["mode"] == "navigating"
        pid = new_place(client, "hall")
        assert next_message(ws, "place")["place"]["id"] == pid
        client.post(f"/api/v1/places/{pid}/lease", headers=a.headers)
        lease = next_message(ws, "lease")
        assert lease["event"] == "granted" and lease["holder"] == a.id
        client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "pause"}, headers=OP)
        assert next_message(ws, "command")["agent_id"] == a.id


def test_client_session_reconnects_and_sees_commands_across_restarts(app: FastAPI) -> None:
    server = ThreadServer(app).start()
    port = server.port
    try:
        with PikeClient(server.url) as op:
            op.token = OP["Authorization"].split()[1]
            with PikeClient(server.url) as fleet:
                reg = fleet.register("alpha", "test-fleet-key-0123456789")
            session = AgentSession(server.url, reg.id, reg.token, backoff_s=(0.05, 0.3)).start()
            # every wait is for an event, bounded only against a hang (HANG_S), never timed
            try:
                assert session.connected.wait(HANG_S)
                session.wait_for(lambda m: m.get("type") == "command", timeout_s=HANG_S)
                assert session.commanded == "running"
                op.command(reg.id, "pause")
                session.wait_for(lambda m: m.get("state") == "paused", timeout_s=HANG_S)
                server.stop()  # the server goes away ...
                deadline = time.monotonic() + HANG_S
                while session.connected.is_set() and time.monotonic() < deadline:
                    time.sleep(0.02)
                assert not session.connected.is_set(), f"still connected after {HANG_S:g} s"
                server = ThreadServer(app, port).start()  # ... and comes back
                op.command(reg.id, "halt")
                msg = session.wait_for(lambda m: m.get("state") == "halted", timeout_s=HANG_S)
                assert msg["version"] == 2 and session.connects >= 2
                assert session.send_state("idle", x=1.0, seq=1)
                session.wait_for(lambda m: m.get("type") == "ack", timeout_s=HANG_S)
            finally:
                session.stop()
    finally:
        server.stop()


def test_idle_event_feed_gets_a_fresh_snapshot(client: TestClient) -> None:
    client.app.state.pike.settings.events_resync_s = 0.2  # type: ignore[attr-defined]
    with client.websocket_connect("/api/v1/events", headers=OP) as ws:
        assert receive_json(ws)["type"] == "snapshot"
        register(client, "late")  # made "elsewhere": here it also arrives as an event
        assert next_message(ws, "snapshot")["agents"][0]["name"] == "late"


def test_quiet_client_session_heartbeats_keep_the_agent_alive(app: FastAPI,
                                                              clock: FakeClock) -> None:
    server = ThreadServer(app).start()
    try:
        with PikeClient(server.url) as fleet:
            reg = fleet.register("quiet", "test-fleet-key-0123456789")
        with AgentSession(server.url, reg.id, reg.token, heartbeat_s=0.1) as session:
            session.wait_for(lambda m: m.get("type") == "command", timeout_s=HANG_S)
            clock.advance(25)
            moved = to_datetime(clock())
            assert moved is not None
            # a pong may answer a ping the server handled before the clock moved: wait for
            # the event itself, the server noting the agent heard at the new time (the session
            # sends nothing but pings; each wait is bounded, none measures a duration)
            for _ in range(100):
                seen = app.state.pike.get_agent(reg.id).last_seen
                if seen is not None and seen >= moved:
                    break
                session.wait_for(lambda m: m.get("type") == "pong", timeout_s=HANG_S)
            else:
                raise AssertionError("no ping heard after the clock moved")
            clock.advance(25)  # 50 s after registration, but heard from 25 s ago
            assert app.state.pike.get_agent(reg.id).state == "running"
    finally:
        server.stop()


def test_dashboard_page_is_served_with_its_own_assets_and_holds_no_data(
        client: TestClient) -> None:
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "PIKE" in r.text and OPERATOR_KEY not in r.text
    assets = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert "/static/dashboard.js" in assets and "/static/dashboard.css" in assets
    for asset in assets:  # every asset from the package: nothing from another host
        assert asset.startswith(("/static/", "data:")), asset
        if asset.startswith("/static/"):
            assert client.get(asset).status_code == 200
    script = client.get("/static/dashboard.js").text
    assert "/events" in script and "?token" not in script
