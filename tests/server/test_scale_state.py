"""State updates taken in memory and written in batches (``pike_server.live``): what was
acknowledged is what every read returns, before and after the flush, and after a restart;
past capacity the server answers 503 with Retry-After."""

from __future__ import annotations

import asyncio
import random
import threading
from collections.abc import MutableMapping
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine
from sqlalchemy.exc import OperationalError

from pike_server.app import create_app
from pike_server.live import StateStore
from pike_server.overload import InFlightLimit
from shared.errors import ServerUnavailable
from tests.server.conftest import (
    OP,
    FakeClock,
    make_settings,
    new_place,
    receive_json,
    register,
)


def _agents(client: TestClient) -> dict[int, dict[str, Any]]:
    return {a["id"]: a for a in client.get("/api/v1/agents", headers=OP).json()}


def _pose(a: dict[str, Any]) -> tuple[Any, ...]:
    return (a["mode"], a["place_id"], a["x"], a["y"], a["theta"], a["battery"])


def test_acknowledged_states_are_what_every_read_returns(client: TestClient) -> None:
    agents = [register(client, f"a{i}") for i in range(5)]
    places = [new_place(client, f"p{i}") for i in range(3)]
    rng = random.Random(7)
    acked: dict[int, tuple[Any, ...]] = {}
    pike = client.app.state.pike  # type: ignore[attr-defined]
    with client.websocket_connect("/api/v1/events", headers=OP) as feed:
        assert receive_json(feed)["type"] == "snapshot"
        for turn in range(60):
            a = rng.choice(agents)
            body = {"mode": rng.choice(["exploring", "idle", "refining"]),
                    "place_id": rng.choice([None, *places]), "x": rng.uniform(-9, 9),
                    "y": rng.uniform(-9, 9), "theta": rng.uniform(-3, 3)}
            if turn % 3 == 0:
                body["battery"] = rng.uniform(0, 100)
            r = client.put(f"/api/v1/agents/{a.id}/state", json=body, headers=a.headers)
            assert r.status_code == 200, r.text
            before = acked.get(a.id, (None,) * 6)
            shown = (body["mode"], body["place_id"], body["x"], body["y"], body["theta"],
                     body.get("battery", before[5]))
            assert _pose(r.json()) == shown  # the answer: the state as now stored
            acked[a.id] = shown
            # the operator's feed tells this very update
            while True:
                msg = receive_json(feed)
                if msg["type"] == "agent" and msg["agent"]["id"] == a.id:
                    break
            assert _pose(msg["agent"]) == shown
            if turn % 10 == 9:
                pike.live.flush()  # reads before and after a flush alike
            listed = _agents(client)
            assert {i: _pose(listed[i]) for i in acked} == acked
            one = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
            assert _pose(one) == shown and one["state"] == "running"


def test_flushed_states_survive_a_crash_and_a_clean_stop_loses_none(
        db_url: str, tmp_path: Path, clock: FakeClock) -> None:
    settings = make_settings(db_url, tmp_path / "data", state_flush_interval_s=3600)
    with TestClient(create_app(settings, clock=clock)) as c:
        a, b = register(c, "alpha"), register(c, "beta")
        for i in range(3):  # the first report goes to the database, the next ones to memory
            for who in (a, b):
                r = c.put(f"/api/v1/agents/{who.id}/state",
                          json={"mode": "exploring", "x": float(i), "y": 1.0, "theta": 0.0},
                          headers=who.headers)
                assert r.status_code == 200
        c.app.state.pike.live.flush()  # type: ignore[attr-defined]
        # another process on the same database (as after a crash of this one) reads what
        # was flushed
        with TestClient(create_app(settings, clock=clock)) as other:
            got = _agents(other)
            assert [(got[x.id]["mode"], got[x.id]["x"]) for x in (a, b)] == [
                ("exploring", 2.0), ("exploring", 2.0)]
        c.put(f"/api/v1/agents/{a.id}/state", json={"mode": "idle", "x": 9.0}, headers=a.headers)
    # the clean stop (the app's shutdown) wrote the last one too
    with TestClient(create_app(settings, clock=clock)) as c2:
        got = _agents(c2)
        assert (got[a.id]["mode"], got[a.id]["x"]) == ("idle", 9.0)
        assert (got[b.id]["mode"], got[b.id]["x"]) == ("exploring", 2.0)


def test_an_unknown_place_is_refused_on_the_fast_path_too(client: TestClient) -> None:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    url = f"/api/v1/agents/{a.id}/state"
    assert client.put(url, json={"mode": "idle", "place_id": pid}, headers=a.headers
                      ).status_code == 200
    r = client.put(url, json={"mode": "idle", "place_id": pid + 50}, headers=a.headers)
    assert r.status_code == 422 and str(pid + 50) in r.json()["detail"]
    assert _agents(client)[a.id]["place_id"] == pid


def test_a_command_given_meanwhile_shows_in_the_next_state_answer(client: TestClient) -> None:
    a = register(client, "alpha")
    url = f"/api/v1/agents/{a.id}/state"
    client.put(url, json={"mode": "exploring"}, headers=a.headers)
    client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "pause"}, headers=OP)
    r = client.put(url, json={"mode": "exploring"}, headers=a.headers)
    assert (r.json()["commanded"], r.json()["command_version"]) == ("paused", 1)
    # a halt ends the mode even if a state taken before it is not written yet
    client.post(f"/api/v1/agents/{a.id}/commands", json={"command": "halt"}, headers=OP)
    got = client.get(f"/api/v1/agents/{a.id}", headers=OP).json()
    assert (got["mode"], got["state"]) == ("idle", "halted")


def test_state_store_refuses_updates_while_the_database_refuses_flushes(
        tmp_path: Path) -> None:
    # a database that is not there: every flush fails
    engine = create_engine(f"sqlite:///{tmp_path / 'missing' / 'no.sqlite3'}")
    store = StateStore(engine, lambda: 100.0, lambda: 100.0, interval_s=60)
    store.accept(1, {"mode": "idle"})
    with pytest.raises(OperationalError):
        store.flush()
    with pytest.raises(ServerUnavailable) as refused:
        store.accept(1, {"mode": "exploring"})
    assert refused.value.extra["retry_after_s"] >= 1
    assert store.pending() == 1  # kept for the next try, not dropped
    store.close()


def test_past_the_in_flight_limit_requests_get_503_with_retry_after() -> None:
    release = asyncio.Event()
    entered = asyncio.Event()

    async def slow_app(_scope: Any, _receive: Any, send: Any) -> None:
        entered.set()
        await release.wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    limit = InFlightLimit(slow_app, limit=1)

    async def call() -> tuple[int, dict[bytes, bytes], bytes]:
        out: dict[str, Any] = {"body": b""}

        async def send(msg: MutableMapping[str, Any]) -> None:
            if msg["type"] == "http.response.start":
                out["status"], out["headers"] = msg["status"], dict(msg["headers"])
            else:
                out["body"] += msg["body"]

        async def receive() -> MutableMapping[str, Any]:
            return {"type": "http.request", "body": b"", "more_body": False}

        await limit({"type": "http", "method": "GET", "path": "/"}, receive, send)
        return out["status"], out["headers"], out["body"]

    async def scenario() -> None:
        first = asyncio.create_task(call())
        await entered.wait()
        status, headers, body = await call()  # the second, while the first is in flight
        assert status == 503 and headers[b"retry-after"] == b"1"
        assert b'"code": "unavailable"' in body
        release.set()
        assert (await first)[0] == 200
        assert (await call())[0] == 200  # in flight again: served
        assert limit.refused == 1 and limit.in_flight == 0

    # a thread of its own: the test must not depend on whether this thread has a loop
    errors: list[BaseException] = []

    def run() -> None:
        try:
            asyncio.run(scenario())
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(exc)

    worker = threading.Thread(target=run)
    worker.start()
    worker.join()
    if errors:
        raise errors[0]


def test_a_refused_state_update_is_503_with_retry_after() -> None:
    from pike_server.errors import error_response

    answer = error_response(ServerUnavailable("state updates are paused", retry_after_s=2))
    assert answer.status_code == 503 and answer.headers["retry-after"] == "2"


#: how long a test waits for the flusher before calling it stuck (a hang bound on a loaded
#: machine, not a timing expectation: the flush interval in these tests is an hour)
HANG_S = 60.0


class _Flushes:
    """Records what the state store says it flushed (then tells the hub, as it did); with
    ``hold``, the first call waits for ``release``: the flusher is busy with that flush."""

    def __init__(self, then: Any, hold: bool = False) -> None:
        self.then = then
        self.calls: list[list[int]] = []
        self.changed = threading.Condition()
        self.entered = threading.Event()
        self.release = threading.Event()
        self.hold = hold

    def __call__(self, ids: list[int]) -> None:
        with self.changed:
            self.calls.append(list(ids))
            self.changed.notify_all()
        if self.hold and len(self.calls) == 1:
            self.entered.set()
            assert self.release.wait(HANG_S)
        self.then(ids)

    def wait_for(self, n: int) -> list[list[int]]:
        with self.changed:
            assert self.changed.wait_for(lambda: len(self.calls) >= n, HANG_S), self.calls
            return list(self.calls)


def _report(c: TestClient, who: Any, **body: Any) -> None:
    r = c.put(f"/api/v1/agents/{who.id}/state", json={"mode": "exploring", **body},
              headers=who.headers)
    assert r.status_code == 200, r.text


def test_an_update_is_flushed_at_once_not_at_the_next_interval(
        db_url: str, tmp_path: Path, clock: FakeClock) -> None:
    # an interval of an hour: the old flusher (a flush every interval) wrote nothing here
    settings = make_settings(db_url, tmp_path / "data", state_flush_interval_s=3600)
    with TestClient(create_app(settings, clock=clock)) as c:
        live = c.app.state.pike.live  # type: ignore[attr-defined]
        flushes = _Flushes(live.on_flushed)
        live.on_flushed = flushes
        a, b = register(c, "alpha"), register(c, "beta")
        for who in (a, b):  # the first report goes to the database itself
            _report(c, who, x=0.0)
        _report(c, a, x=1.0)  # into memory: the store was quiet, so it is flushed at once
        assert flushes.wait_for(1) == [[a.id]]
        # written without anyone calling flush(): another process reads it
        with TestClient(create_app(settings, clock=clock)) as other:
            assert _agents(other)[a.id]["x"] == 1.0
        # within the interval after that flush began: held, and written together
        _report(c, a, x=2.0)
        _report(c, b, x=3.0)
        assert live.pending() == 2 and flushes.calls == [[a.id]]
    # the clean stop wrote both in one batch
    assert flushes.calls == [[a.id], sorted([a.id, b.id])]
    with TestClient(create_app(settings, clock=clock)) as c2:
        got = _agents(c2)
        assert (got[a.id]["x"], got[b.id]["x"]) == (2.0, 3.0)


def test_what_arrives_while_a_flush_runs_goes_in_the_next_one(
        db_url: str, tmp_path: Path, clock: FakeClock) -> None:
    # no interval at all: a flush as soon as something is pending; batching comes from the
    # updates that arrive while one runs
    settings = make_settings(db_url, tmp_path / "data", state_flush_interval_s=0)
    with TestClient(create_app(settings, clock=clock)) as c:
        live = c.app.state.pike.live  # type: ignore[attr-defined]
        flushes = _Flushes(live.on_flushed, hold=True)
        live.on_flushed = flushes
        agents = [register(c, f"a{i}") for i in range(4)]
        for who in agents:
            _report(c, who, x=0.0)
        _report(c, agents[0], x=1.0)
        assert flushes.entered.wait(HANG_S)  # the flusher is in that flush's fan-out
        for k, who in enumerate(agents):  # meanwhile: all four, the first one twice
            _report(c, who, x=10.0 + k)
        _report(c, agents[0], x=20.0)
        assert flushes.calls == [[agents[0].id]] and live.pending() == 4
        flushes.release.set()
        # the four, newest states each, in one flush
        assert flushes.wait_for(2) == [[agents[0].id], sorted(w.id for w in agents)]
        with TestClient(create_app(settings, clock=clock)) as other:
            got = _agents(other)
            assert [got[w.id]["x"] for w in agents] == [20.0, 11.0, 12.0, 13.0]
    assert len(flushes.calls) == 2  # nothing was left for the clean stop
