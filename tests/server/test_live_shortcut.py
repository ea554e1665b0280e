"""The state report's shortcut (``pike_server/fastpath.py``): an ordinary report is answered
beside the router with what the route would answer, and every other request goes on to the
app and gets the answer it got before."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.testclient import TestClient

from pike_server.fastpath import StateShortcut
from tests.server.conftest import OP, AgentCred, new_place, register

STATE = {"mode": "exploring", "x": 1.5, "y": -2.0, "theta": 0.25}


def _shortcut(app: FastAPI) -> StateShortcut:
    node: Any = app.middleware_stack
    while node is not None and not isinstance(node, StateShortcut):
        node = getattr(node, "app", None)
    assert node is not None, "the shortcut is not in the app's middleware"
    return node


def _report(client: TestClient, a: AgentCred, body: dict[str, Any], **kw: Any) -> Any:
    return client.put(f"/api/v1/agents/{a.id}/state", json=body, headers=a.headers, **kw)


def test_an_ordinary_report_is_taken_and_is_what_every_read_returns(
        client: TestClient, app: FastAPI) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    assert _report(client, a, {**STATE, "place_id": pid}).status_code == 200  # the database's
    shortcut = _shortcut(app)
    taken = shortcut.taken
    for k in range(5):
        body = {**STATE, "place_id": pid, "x": 0.5 * k, "battery": 90.0 - k}
        r = _report(client, a, body)
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        answer = r.json()
        assert (answer["x"], answer["battery"], answer["place_id"]) == (0.5 * k, 90.0 - k, pid)
        # acknowledged, then read: the same agent, through the router
        read = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
        assert read == answer
    assert shortcut.taken >= taken + 4  # the reports met the shortcut (one a second may not)
    metrics = client.get("/metrics", headers=OP).text
    line = next(x for x in metrics.splitlines() if x.startswith("pike_http_requests_total{")
                and 'route="/api/v1/agents/{agent_id}/state"' in x and 'method="PUT"' in x)
    assert float(line.split()[-1]) == 6.0  # labelled with the route, as the router does


def test_what_the_shortcut_does_not_take_gets_the_apps_answer(
        client: TestClient, app: FastAPI) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    assert _report(client, a, STATE).status_code == 200
    assert _report(client, b, STATE).status_code == 200
    shortcut = _shortcut(app)
    passed = shortcut.passed
    # someone else's agent: 403
    r = client.put(f"/api/v1/agents/{b.id}/state", json=STATE, headers=a.headers)
    assert r.status_code == 403 and r.json()["code"] == "forbidden"
    # a body the schema refuses: 422, the app's error format
    r = _report(client, a, {**STATE, "mode": "flying"})
    assert r.status_code == 422 and r.json()["code"] == "invalid"
    r = client.put(f"/api/v1/agents/{a.id}/state", content=b"{not json",
                   headers={**a.headers, "content-type": "application/json"})
    assert r.status_code == 422
    # a place nobody created: the database decides (404 or 422, not a taken report)
    r = _report(client, a, {**STATE, "place_id": 999})
    assert r.status_code in (404, 422)
    # no token, a wrong token: 401
    assert client.put(f"/api/v1/agents/{a.id}/state", json=STATE).status_code == 401
    r = client.put(f"/api/v1/agents/{a.id}/state", json=STATE,
                   headers={"Authorization": "Bearer pike_wrong"})
    assert r.status_code == 401
    # the operator key is not an agent's token: 403
    assert client.put(f"/api/v1/agents/{a.id}/state", json=STATE, headers=OP).status_code == 403
    assert shortcut.passed >= passed + 7
    # and the agent's state is still its last report
    assert client.get(f"/api/v1/agents/{a.id}", headers=OP).json()["mode"] == STATE["mode"]
