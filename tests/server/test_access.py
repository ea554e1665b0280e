"""Secrets and access: keys kept apart, private files, /metrics behind the operator key, the
operator revoking an agent's token or a single lease, and no key or token in any log line."""

from __future__ import annotations

import gc
import logging
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from aike_agent.client import AgentSession, PikeClient
from pike_server.app import create_app
from pike_server.cli import main
from pike_server.services import TOUCH_INTERVAL_S
from pike_server.settings import Settings
from shared.errors import NotAuthorized
from shared.grid import OccupancyGrid
from tests.server.conftest import (
    FLEET,
    FLEET_KEY,
    HANG_S,
    OP,
    OPERATOR_KEY,
    FakeClock,
    ThreadServer,
    free_port,
    make_settings,
    new_place,
    next_message,
    receive_json,
    register,
)


def test_metrics_are_for_the_operator(client: TestClient) -> None:
    a = register(client, "alpha")
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers=FLEET).status_code == 403
    assert client.get("/metrics", headers=a.headers).status_code == 403
    r = client.get("/metrics", headers=OP)
    assert r.status_code == 200 and "pike_" in r.text


def test_an_operator_key_equal_to_the_fleet_key_is_refused_at_start(tmp_path: Path) -> None:
    same = make_settings(f"sqlite:///{tmp_path / 'p.db'}", tmp_path, fleet_key=OPERATOR_KEY)
    with pytest.raises(ValueError, match="same key"):
        create_app(same)
    # also when one of them comes from the stored keys file
    stored = tmp_path / "keys"
    stored.mkdir()
    (stored / "keys.json").write_text(f'{{"fleet_key": "{OPERATOR_KEY}"}}')
    half = Settings(database_url=f"sqlite:///{tmp_path / 'q.db'}", data_dir=stored,
                    operator_key=OPERATOR_KEY)
    with pytest.raises(ValueError, match="same key"):
        create_app(half)


def test_the_database_and_keys_files_are_private(tmp_path: Path) -> None:
    data = tmp_path / "data"
    # no keys configured: they are generated and stored; the default SQLite file in data
    app = create_app(Settings(data_dir=data))
    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 200
        keys = (data / "keys.json").read_text()
        assert "operator_key" in keys
        c.post("/api/v1/places", json={"name": "hall"},
               headers={"Authorization": f"Bearer {app.state.pike._operator_key}"})
    files = [p for p in data.iterdir() if p.name.startswith(("pike.sqlite3", "keys.json"))]
    assert {p.name for p in files} >= {"pike.sqlite3", "keys.json"}
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) & 0o077 == 0, (p.name, oct(p.stat().st_mode))
    app.state.pike.engine.dispose()


def test_a_revoked_agent_gets_401_everywhere(client: TestClient, app: FastAPI,
                                             settings: Settings, clock: FakeClock) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid = new_place(client, "hall")
    assert client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201
    # a second server on the same database has the token in its cache already
    with TestClient(create_app(settings, clock=clock)) as other:
        assert other.get(f"/api/v1/agents/{a.id}", headers=a.headers).status_code == 200
        r = client.post(f"/api/v1/agents/{a.id}/revoke", headers=OP)
        assert r.status_code == 200, r.text
        assert client.post(f"/api/v1/agents/{b.id}/revoke", headers=a.headers
                           ).status_code == 401
        for method, path, body in (
            ("GET", f"/api/v1/agents/{a.id}", None),
            ("PUT", f"/api/v1/agents/{a.id}/state", {"mode": "idle"}),
            ("POST", "/api/v1/places", {"name": "annex"}),
            ("POST", f"/api/v1/places/{pid}/lease", None),
            ("GET", "/api/v1/map", None),
        ):
            r = client.request(method, path, json=body, headers=a.headers)
            assert r.status_code == 401, (method, path, r.text)
        # the other server finds out at its next look in the database
        clock.advance(TOUCH_INTERVAL_S + 1)
        assert other.get(f"/api/v1/agents/{a.id}", headers=a.headers).status_code == 401
    # what it held is free for another agent, and the rest of the fleet is untouched
    assert client.post(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code == 201
    assert client.get(f"/api/v1/agents/{b.id}", headers=b.headers).status_code == 200
    assert client.post("/api/v1/agents/999/revoke", headers=OP).status_code == 404


def test_the_operator_revokes_one_lease(client: TestClient) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    pid, other = new_place(client, "hall"), new_place(client, "annex")
    f = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
    keep = client.post(f"/api/v1/places/{other}/lease", headers=a.headers)
    assert keep.status_code == 201
    gid = client.post("/api/v1/gateways", headers=OP,
                      json={"place_a": pid, "x": 1.0, "y": 0.0, "width": 0.8}).json()["id"]
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=a.headers
                       ).status_code == 201
    assert client.delete(f"/api/v1/leases/place/{pid}", headers=a.headers).status_code == 403
    r = client.delete(f"/api/v1/leases/place/{pid}", headers=OP)
    assert r.status_code == 200 and r.json()["holder"] == a.id
    r = client.delete(f"/api/v1/leases/gateway/{gid}", headers=OP)
    assert r.status_code == 200 and r.json()["holder"] == a.id
    # the former holder can neither renew nor write
    assert client.put(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 409
    grid = {**OccupancyGrid.unknown(3, 3).to_wire(), "fencing": f}
    w = client.post(f"/api/v1/places/{pid}/maps", json=grid, headers=a.headers)
    assert w.status_code == 409 and w.json()["code"] == "stale_fencing"
    assert client.put(f"/api/v1/gateways/{gid}/reservation", headers=a.headers
                      ).status_code == 409
    # another agent takes both; the lease not revoked is still the first agent's
    assert client.post(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code == 201
    assert client.post(f"/api/v1/gateways/{gid}/reservation", headers=b.headers
                       ).status_code == 201
    assert client.put(f"/api/v1/places/{other}/lease", headers=a.headers).status_code == 200
    # revoking a free lease answers null; an unknown one 404, a bad kind 422
    assert client.delete(f"/api/v1/leases/place/{other}", headers=OP).json() is not None
    assert client.delete(f"/api/v1/leases/place/{other}", headers=OP).json() is None
    assert client.delete("/api/v1/leases/place/999", headers=OP).status_code == 404
    assert client.delete(f"/api/v1/leases/door/{pid}", headers=OP).status_code == 422


@pytest.fixture
def chatty_server(app: FastAPI, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A real uvicorn with its access log at DEBUG, its records left to propagate (no
    logging config of its own) so the test's capture sees every line it writes."""
    # an earlier uvicorn in this process (its default logging config) may have left its
    # loggers not propagating, at WARNING: this one's lines must reach the capture
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        monkeypatch.setattr(logging.getLogger(name), "propagate", True)
        monkeypatch.setattr(logging.getLogger(name), "level", logging.NOTSET)
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="debug",
                            log_config=None, access_log=True, lifespan="off",
                            ws="websockets-sansio")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


def test_no_key_or_token_reaches_a_log_line(chatty_server: str, app: FastAPI,
                                            caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    with httpx.Client(base_url=chatty_server, timeout=10) as c:
        reg = c.post("/api/v1/agents", json={"name": "alpha"}, headers=FLEET).json()
        token = reg["token"]
        secrets = [OPERATOR_KEY, FLEET_KEY, token]
        # secrets where they belong, and where they do not: in URLs, wrong, odd-shaped
        c.get("/api/v1/places", headers={"Authorization": f"Bearer {token}"})
        c.get(f"/api/v1/places?token={token}", headers=OP)
        c.get(f"/api/v1/places?name=x&api_key={OPERATOR_KEY}")
        c.get(f"/api/v1/events?token={OPERATOR_KEY}")
        c.get(f"/api/v1/agents/{reg['id']}?fleet={FLEET_KEY}",
              headers={"Authorization": f"Bearer {token}x"})
        c.get(f"/metrics?k={OPERATOR_KEY}", headers=OP)
        c.post(f"/api/v1/agents/{reg['id']}/revoke", headers=OP)
        c.get("/api/v1/places", headers={"Authorization": f"Bearer {token}"})
    lines = [r.getMessage() for r in caplog.records]
    assert any("GET /api/v1/places" in line for line in lines), lines  # the log was on
    leaked = [line for line in lines for s in secrets if s in line]
    assert leaked == []
    assert any("token=***" in line for line in lines)


def test_pike_agents_revoke_name(live_server: ThreadServer, capsys: pytest.CaptureFixture[str]
                                 ) -> None:
    with TestClient(live_server.app) as c:
        a, b = register(c, "alpha"), register(c, "beta")
    base = ("--url", live_server.url, "--key", OPERATOR_KEY)
    assert main([*base, "agents", "revoke", "alpha"]) == 0
    assert "alpha (#" in capsys.readouterr().out
    with TestClient(live_server.app) as c:
        assert c.get(f"/api/v1/agents/{a.id}", headers=a.headers).status_code == 401
        assert c.get(f"/api/v1/agents/{b.id}", headers=b.headers).status_code == 200
    assert main([*base, "agents", "revoke", "nobody"]) == 1
    assert "no agent named 'nobody'" in capsys.readouterr().err
    assert main([*base, "agents", "revoke"]) == 2
    assert main([*base, "agents"]) == 0 and "beta" in capsys.readouterr().out


@pytest.fixture
def short_tokens(db_url: str, tmp_path: Path, clock: FakeClock) -> Iterator[TestClient]:
    app = create_app(make_settings(db_url, tmp_path / "data", agent_token_ttl_s=100.0,
                                   agent_timeout_s=1000.0), clock=clock)
    with TestClient(app) as c:
        yield c
    app.state.pike.engine.dispose()


def test_agent_tokens_expire_and_rotate(short_tokens: TestClient, clock: FakeClock) -> None:
    c = short_tokens
    a, b = register(c, "alpha"), register(c, "beta")
    reg = c.post("/api/v1/agents", json={"name": "gamma"}, headers=FLEET).json()
    assert reg["token_expires_at"] is not None  # the agent is told when
    clock.advance(60)
    # alpha rotates before its token lapses: the new one works, the old one at once not
    r = c.post(f"/api/v1/agents/{a.id}/token", headers=a.headers)
    assert r.status_code == 200, r.text
    fresh = {"Authorization": f"Bearer {r.json()['token']}"}
    assert r.json()["token"] != a.token
    assert c.get(f"/api/v1/agents/{a.id}", headers=fresh).status_code == 200
    assert c.get(f"/api/v1/agents/{a.id}", headers=a.headers).status_code == 401
    # an agent rotates only its own token; the operator has none to rotate
    assert c.post(f"/api/v1/agents/{a.id}/token", headers=b.headers).status_code == 403
    assert c.post(f"/api/v1/agents/{a.id}/token", headers=OP).status_code == 403
    clock.advance(50)  # 110 s: beta's token (100 s) lapsed, alpha's new one has 50 s left
    r = c.get(f"/api/v1/agents/{b.id}", headers=b.headers)
    assert r.status_code == 401 and "expired" in r.json()["detail"]
    assert c.put(f"/api/v1/agents/{b.id}/state", json={"mode": "idle"},
                 headers=b.headers).status_code == 401
    assert c.get(f"/api/v1/agents/{a.id}", headers=fresh).status_code == 200
    clock.advance(60)  # and the rotated one lapses a term after its rotation
    assert c.get(f"/api/v1/agents/{a.id}", headers=fresh).status_code == 401


def _until_closed(ws: Any) -> tuple[list[dict[str, Any]], int]:
    """Every message the session gets until the server closes it, and the close code (a
    session the server never closes hangs here, and the suite's timeout fails the test)."""
    got: list[dict[str, Any]] = []
    while True:
        try:
            got.append(receive_json(ws))
        except WebSocketDisconnect as exc:
            return got, exc.code


def test_a_revoked_agents_open_sessions_are_closed_on_every_server(
        client: TestClient, settings: Settings, clock: FakeClock) -> None:
    a, b = register(client, "alpha"), register(client, "beta")
    with TestClient(create_app(settings, clock=clock)) as other:
        url = f"/api/v1/agents/{a.id}/session"
        with client.websocket_connect(url, headers=a.headers) as here, \
                other.websocket_connect(url, headers=a.headers) as there, \
                client.websocket_connect(f"/api/v1/agents/{b.id}/session",
                                         headers=b.headers) as bystander:
            for ws in (here, there, bystander):
                assert receive_json(ws)["type"] == "command"
            assert client.post(f"/api/v1/agents/{a.id}/revoke", headers=OP).status_code == 200
            # through the server that revoked it at once; through the other at its next poll
            for ws in (here, there):
                got, code = _until_closed(ws)
                assert code == 4401
                assert got[-1] == {"type": "revoked",
                                   "detail": "the operator revoked this agent's token"}
            # the rest of the fleet keeps its session
            bystander.send_json({"type": "state", "mode": "idle", "seq": 1})
            assert next_message(bystander, "ack")["seq"] == 1
        # and it cannot open a new one
        with pytest.raises(WebSocketDisconnect) as refused, \
                client.websocket_connect(url, headers=a.headers):
            pass
        assert refused.value.code == 4401


def test_a_token_replaced_through_another_server_is_refused_here_after_its_next_check(
        client: TestClient, settings: Settings, clock: FakeClock) -> None:
    # this server knows alpha's token (its cache, and alpha heard from lately); the token is
    # replaced through another server; once the silence passes TOUCH_INTERVAL_S this server
    # checks again, in the one statement that notes alpha heard from, and refuses the old one
    from pike_server.services import TOUCH_INTERVAL_S

    a = register(client, "alpha")
    assert client.get(f"/api/v1/agents/{a.id}", headers=a.headers).status_code == 200
    with TestClient(create_app(settings, clock=clock)) as other:
        r = other.post(f"/api/v1/agents/{a.id}/token", headers=a.headers)
        assert r.status_code == 200
        fresh = {"Authorization": f"Bearer {r.json()['token']}"}
    clock.advance(TOUCH_INTERVAL_S + 1)
    assert client.get(f"/api/v1/agents/{a.id}", headers=a.headers).status_code == 401
    assert client.get(f"/api/v1/agents/{a.id}", headers=fresh).status_code == 200


def test_what_a_revoked_session_still_sends_is_not_taken(client: TestClient) -> None:
    # a state already on its way when the operator revokes the agent: the session is closed
    # (4401) and the state is not recorded, nor acknowledged (issue 14: 401 everywhere after)
    a = register(client, "alpha")
    with client.websocket_connect(f"/api/v1/agents/{a.id}/session", headers=a.headers) as ws:
        assert receive_json(ws)["type"] == "command"
        ws.send_json({"type": "state", "mode": "exploring", "seq": 1})
        assert next_message(ws, "ack")["seq"] == 1
        assert client.post(f"/api/v1/agents/{a.id}/revoke", headers=OP).status_code == 200
        ws.send_json({"type": "state", "mode": "refining", "seq": 2})
        got, code = _until_closed(ws)
    assert code == 4401 and got[-1]["type"] == "revoked"
    assert not [m for m in got if m.get("type") == "ack"], got
    agent = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
    assert agent["mode"] == "exploring", agent


def test_a_session_whose_token_expired_is_closed(tmp_path: Path, clock: FakeClock) -> None:
    settings = make_settings(f"sqlite:///{tmp_path / 'p.db'}", tmp_path,
                             agent_token_ttl_s=3600.0)
    with TestClient(create_app(settings, clock=clock)) as c:
        a = register(c, "alpha")
        with c.websocket_connect(f"/api/v1/agents/{a.id}/session", headers=a.headers) as ws:
            assert receive_json(ws)["type"] == "command"
            clock.advance(3601.0)
            got, code = _until_closed(ws)
        assert code == 4401 and got[-1]["type"] == "revoked"
        assert "expired" in got[-1]["detail"]


def test_the_agents_session_tells_it_of_the_revocation_and_does_not_dial_again(
        live_server: ThreadServer) -> None:
    with PikeClient(live_server.url) as fleet, PikeClient(live_server.url, OPERATOR_KEY) as op:
        reg = fleet.register("alpha", FLEET_KEY)
        with AgentSession(live_server.url, reg.id, reg.token, backoff_s=(0.05, 0.1)) as s:
            s.wait_for(lambda m: m.get("type") == "command", timeout_s=HANG_S)
            op.request("POST", f"/agents/{reg.id}/revoke")
            msg = s.wait_for(lambda m: m.get("type") == "revoked", timeout_s=HANG_S)
            assert "revoked" in msg["detail"]
            assert s.wait_ended(HANG_S)  # the session ended: it does not dial again
            assert s.connects == 1 and isinstance(s.error, NotAuthorized)


def test_metrics_time_the_garbage_collectors_pauses(client: TestClient) -> None:
    # a full collection while the app runs shows in its histogram and the longest pause
    def full() -> tuple[float, float]:
        text = client.get("/metrics", headers=OP).text
        count = next(float(line.split()[-1]) for line in text.splitlines()
                     if line.startswith('pike_gc_pause_seconds_count{generation="2"}'))
        longest = next(float(line.split()[-1]) for line in text.splitlines()
                       if line.startswith('pike_gc_pause_longest_seconds{generation="2"}'))
        return count, longest

    before, _ = full()
    gc.collect()
    gc.collect()
    after, longest = full()
    assert after >= before + 2
    assert longest > 0.0


def test_a_started_server_keeps_its_start_up_heap_out_of_full_collections(
        tmp_path: Path) -> None:
    # gc_freeze (the default outside the test suite): once started, what was built is frozen
    db_url = f"sqlite:///{tmp_path / 'p.db'}"
    app = create_app(make_settings(db_url, tmp_path / "d", gc_freeze=True))
    try:
        with TestClient(app) as c:
            assert c.get("/healthz").status_code == 200
            assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
        app.state.pike.engine.dispose()
    assert gc.get_freeze_count() == 0
    # off (as the suite runs): nothing is frozen
    app = create_app(make_settings(db_url, tmp_path / "e", gc_freeze=False))
    try:
        with TestClient(app):
            assert gc.get_freeze_count() == 0
    finally:
        app.state.pike.engine.dispose()
