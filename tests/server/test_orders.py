"""Operator orders (a new job for an agent) and commands that mean what they say."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.server.conftest import OP, new_place, next_message, receive_json, register


def _order(client: TestClient, agent_id: int, body: dict[str, Any],
           who: dict[str, str] = OP) -> Any:
    return client.post(f"/api/v1/agents/{agent_id}/orders", json=body, headers=who)


def test_an_order_names_its_goal_by_id_or_by_name(client: TestClient) -> None:
    a = register(client, "alpha")
    hall = new_place(client, "hall")
    r = _order(client, a.id, {"mode": "navigate", "goal": hall})
    assert r.status_code == 202, r.text
    assert (r.json()["goal"], r.json()["goal_name"], r.json()["version"]) == (hall, "hall", 1)
    r = _order(client, a.id, {"mode": "refine", "goal": "hall"})
    assert r.status_code == 202 and r.json()["goal"] == hall and r.json()["version"] == 2
    r = _order(client, a.id, {"mode": "refine"})  # any place
    assert r.status_code == 202 and r.json()["goal"] is None
    r = _order(client, a.id, {"mode": "explore"})
    assert r.status_code == 202 and r.json()["mode"] == "explore"


@pytest.mark.parametrize("body", [
    {"mode": "fly"},
    {"mode": "navigate"},                      # navigate needs a goal
    {"mode": "explore", "goal": "hall"},       # explore takes none
    {"mode": "navigate", "goal": "nowhere"},   # no such place
    {"mode": "navigate", "goal": 999},
    {"mode": "navigate", "goal": True},        # not an id
    {"mode": "navigate", "goal": 0},
    {"mode": "navigate", "goal": "bad name"},
    {"mode": "navigate", "goal": "hall", "fencing": 3},
])
def test_a_bad_order_is_refused_with_a_clear_error(client: TestClient,
                                                   body: dict[str, Any]) -> None:
    a = register(client, "alpha")
    new_place(client, "hall")
    r = _order(client, a.id, body)
    assert r.status_code == 422 and r.json()["code"] == "invalid", r.text
    assert r.json()["detail"]
    got = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
    assert got["commanded"] == "running"


def test_only_the_operator_gives_orders_and_only_to_an_agent_that_exists(
        client: TestClient) -> None:
    a = register(client, "alpha")
    r = _order(client, a.id, {"mode": "explore"}, who=a.headers)
    assert r.status_code == 403
    assert _order(client, 999, {"mode": "explore"}).status_code == 404


def test_resume_all_leaves_halted_agents_halted(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "halt"}, headers=OP)
    client.post(f"/api/v1/agents/{b.id}/commands", json={"command": "pause"}, headers=OP)
    r = client.post("/api/v1/commands", json={"command": "resume"}, headers=OP)
    assert r.status_code == 202
    got = {x["name"]: (x["state"], x["changed"]) for x in r.json()["agents"]}
    assert got == {"alpha": ("halted", False), "beta": ("running", True)}
    shown = {x["name"]: x["state"] for x in client.get("/api/v1/agents", headers=OP).json()}
    assert shown == {"alpha": "halted", "beta": "running"}


def test_an_order_lifts_a_halt_and_reaches_the_session_now_and_on_reconnect(
        client: TestClient) -> None:
    a = register(client, "alpha")
    hall = new_place(client, "hall")
    url = f"/api/v1/agents/{a.id}/session"
    client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "halt"}, headers=OP)
    with client.websocket_connect(url, headers=a.headers) as ws:
        assert next_message(ws, "command")["state"] == "halted"
        assert _order(client, a.id, {"mode": "refine", "goal": "hall"}).status_code == 202
        # the order and the lifted halt, in either order: posted while the session was still
        # reading the latest order on connect, the order comes first (CI once hung here)
        got = _command_and_order(ws)
        assert got["command"]["state"] == "running"
        order = got["order"]
        assert (order["mode"], order["goal"], order["goal_name"], order["version"]) == (
            "refine", hall, "hall", 1)
    with client.websocket_connect(url, headers=a.headers) as ws:  # the latest order again
        got = _command_and_order(ws)
        assert got["command"]["state"] == "running" and got["order"]["version"] == 1


def _command_and_order(ws: Any) -> dict[str, dict[str, Any]]:
    """The session's next ``command`` and ``order`` messages, whichever comes first; a second
    command before the order (a state already sent) is kept over the first."""
    got: dict[str, dict[str, Any]] = {}
    for _ in range(20):
        msg = receive_json(ws)
        if msg.get("type") in ("command", "order"):
            got[msg["type"]] = msg
            if len(got) == 2:
                return got
    raise AssertionError(f"not both a command and an order in 20 messages: {got}")
