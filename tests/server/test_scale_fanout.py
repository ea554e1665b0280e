"""Several server processes as one (Postgres LISTEN/NOTIFY, ``pike_server.fanout``): an update
posted to process A reaches an operator's feed on process B as an event (not only in B's next
periodic snapshot), and so does a command; ``pike serve --workers 2`` serves as one server."""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.sync.client import ClientConnection, connect
from websockets.sync.connection import Connection

from tests.server.conftest import FLEET, OP, OPERATOR_KEY, free_port, fresh_postgres
from tests.server.test_two_servers import _pike_command, _serve_two, stop_group

#: how long one read of a feed may hang before the test calls it lost (a hang bound on a
#: loaded machine, not a timing expectation)
HANG_S = 60.0
#: updates posted before giving up (B's listener may not listen yet when the first lands)
TRIES = 20


def _feed(url: str) -> ClientConnection:
    ws = connect(url.replace("http://", "ws://") + "/api/v1/events",
                 additional_headers={"Authorization": f"Bearer {OPERATOR_KEY}"})
    assert json.loads(ws.recv(timeout=HANG_S))["type"] == "snapshot"
    return ws


def _until(ws: Connection, match: Any, limit: int = 200) -> dict[str, Any] | None:
    """The first event ``match`` accepts among the next ``limit``; None when not among them
    or when a periodic snapshot came first (the feed resynced: post again)."""
    for _ in range(limit):
        msg = json.loads(ws.recv(timeout=HANG_S))
        if match(msg):
            return dict(msg)
        if msg.get("type") == "snapshot":
            return None
    return None


def _post_until_seen(post: Callable[[int], None], feed: Connection,
                     seen: Callable[[int, dict[str, Any]], bool]) -> dict[str, Any] | None:
    """``post(k)`` for k = 0, 1, ... until the feed shows an event ``seen(k, event)`` accepts
    (the first ones may land before the other process listens); None after TRIES."""
    for k in range(TRIES):
        post(k)
        got = _until(feed, lambda m, k=k: seen(k, m), limit=20)
        if got is not None:
            return got
    return None


def _register(url: str, name: str) -> tuple[int, dict[str, str]]:
    r = httpx.post(f"{url}/api/v1/agents", json={"name": name}, headers=FLEET, timeout=30)
    assert r.status_code == 201, r.text
    return int(r.json()["id"]), {"Authorization": f"Bearer {r.json()['token']}"}


def test_an_update_posted_to_one_process_is_an_event_on_the_others_feed(
        tmp_path: Path) -> None:
    with _serve_two(tmp_path) as (url_a, url_b):
        aid, headers = _register(url_a, "alpha")
        def post(k: int) -> None:
            r = httpx.put(f"{url_a}/api/v1/agents/{aid}/state", headers=headers,
                          json={"mode": "exploring", "x": 10.0 + k, "y": 2.0, "theta": 0.5},
                          timeout=30)
            assert r.status_code == 200, r.text

        with _feed(url_b) as feed:
            # the agent's event on B's feed (the periodic snapshot does not count)
            got = _post_until_seen(post, feed, lambda k, m: m.get("type") == "agent"
                                   and m["agent"]["id"] == aid and m["agent"]["x"] == 10.0 + k)
            assert got is not None, "no update posted to A reached B's feed as an event"
            assert (got["agent"]["mode"], got["agent"]["y"], got["agent"]["theta"]) == (
                "exploring", 2.0, 0.5)
        # B was told after the update was written: B's answer is the same
        shown = httpx.get(f"{url_b}/api/v1/agents/{aid}", headers=OP, timeout=30).json()
        assert shown["x"] == got["agent"]["x"]


def _held(url: str) -> float:
    """Agents whose newest state the process holds in memory (its /metrics)."""
    text = httpx.get(f"{url}/metrics", headers=OP, timeout=30).text
    return next(float(line.split()[-1]) for line in text.splitlines()
                if line.startswith("pike_state_store_agents "))


def _commander(url: str, aid: int) -> Callable[[int], None]:
    """Posts the k-th command through ``url``: pause, resume, pause, ...: each one a change."""
    def post(k: int) -> None:
        r = httpx.post(f"{url}/api/v1/agents/{aid}/commands", headers=OP, timeout=30,
                       json={"command": "resume" if k % 2 else "pause"})
        assert r.status_code == 202

    return post


def test_an_update_in_memory_on_one_process_reaches_the_others_feed_before_the_interval(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # an hour between flushes: the old flusher (one flush every interval) told B nothing
    # here; an update that finds the store quiet is written and relayed at once
    monkeypatch.setenv("PIKE_STATE_FLUSH_INTERVAL_S", "3600")
    monkeypatch.setenv("PIKE_EVENTS_RESYNC_S", "1")  # quiet feeds send snapshots: no hang
    with _serve_two(tmp_path) as (url_a, url_b):
        aid, headers = _register(url_a, "alpha")

        with _feed(url_b) as feed:
            # a command through A on B's feed: B listens, A's relay sends
            assert _post_until_seen(_commander(url_a, aid), feed,
                                    lambda k, m: m.get("type") == "command"
                                    and m["version"] == k + 1) is not None
            # reports until one is taken into A's memory (the first meets the database, and
            # so does one after a long stall: those reach B without any flush)
            for k in range(TRIES):
                r = httpx.put(f"{url_a}/api/v1/agents/{aid}/state", headers=headers,
                              json={"mode": "exploring", "x": float(k)}, timeout=30)
                assert r.status_code == 200, r.text
                if _held(url_a) == 1:
                    break
            else:
                raise AssertionError("A never took a report into memory")
            for _ in range(60):  # B's feed, snapshots at least each second meanwhile
                msg = json.loads(feed.recv(timeout=HANG_S))
                if msg.get("type") == "agent" and msg["agent"]["id"] == aid \
                        and msg["agent"]["x"] == float(k):
                    break
            else:
                raise AssertionError("the update held by A never reached B's feed as an event")
        # B was told after the update was written: B reads it from the database
        assert httpx.get(f"{url_b}/api/v1/agents/{aid}", headers=OP, timeout=30
                         ).json()["x"] == float(k)


def test_a_command_given_through_one_process_is_an_event_on_the_others_feed(
        tmp_path: Path) -> None:
    with _serve_two(tmp_path) as (url_a, url_b):
        aid, _ = _register(url_a, "alpha")
        with _feed(url_b) as feed:
            got = _post_until_seen(_commander(url_a, aid), feed,
                                   lambda k, m: m.get("type") == "command"
                                   and m.get("agent_id") == aid and m["version"] == k + 1)
            assert got is not None, "no command given through A reached B's feed"
            assert got["state"] == ("running" if got["version"] % 2 == 0 else "paused")


def test_a_token_revoked_through_one_process_is_refused_by_the_other_at_once(
        tmp_path: Path) -> None:
    # B trusts a token it checked against the database for TOUCH_INTERVAL_S (5 s) without
    # asking again; a revocation through A reaches B over the relay, and B stops trusting
    # the token then (issue 14: 401 everywhere after), before its session hears of it
    with _serve_two(tmp_path) as (url_a, url_b):
        aid, headers = _register(url_a, "alpha")

        with _feed(url_b) as feed:  # commands through A until B's feed shows one: B listens
            assert _post_until_seen(_commander(url_a, aid), feed,
                                    lambda k, m: m.get("type") == "command"
                                    and m["version"] == k + 1) is not None
        session_url = url_b.replace("http://", "ws://") + f"/api/v1/agents/{aid}/session"
        with connect(session_url, additional_headers=headers) as session:
            assert json.loads(session.recv(timeout=HANG_S))["type"] == "command"
            # B has just checked the token (the session's opening): it trusts it for 5 s
            assert httpx.get(f"{url_b}/api/v1/agents/{aid}", headers=headers,
                             timeout=30).status_code == 200
            r = httpx.post(f"{url_a}/api/v1/agents/{aid}/revoke", headers=OP, timeout=30)
            assert r.status_code == 200, r.text
            for _ in range(50):  # B's session is told (over the relay, or at its next poll)
                if json.loads(session.recv(timeout=HANG_S))["type"] == "revoked":
                    break
            else:
                raise AssertionError("B's session was never told of the revocation")
            r = httpx.get(f"{url_b}/api/v1/agents/{aid}", headers=headers, timeout=30)
            assert r.status_code == 401, r.text


def test_serve_with_two_workers_takes_states_and_tells_its_feed(tmp_path: Path) -> None:
    with fresh_postgres() as db:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "PIKE_DATA_DIR": str(tmp_path), "PIKE_OPERATOR_KEY": OPERATOR_KEY,
               "PIKE_FLEET_KEY": FLEET["Authorization"].split()[1]}
        log = (tmp_path / "serve.log").open("w")
        proc = subprocess.Popen([*_pike_command(), "serve", "--workers", "2", "--database-url",
                                 db, "--port", str(port), "--log-level", "warning"],
                                env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            for _ in range(600):  # up to a minute of 0.1 s waits for both workers
                assert proc.poll() is None, (tmp_path / "serve.log").read_text()
                try:
                    if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            aid, headers = _register(url, "alpha")
            def post(k: int) -> None:  # a fresh connection each time: workers share the port
                r = httpx.put(f"{url}/api/v1/agents/{aid}/state", headers=headers,
                              json={"mode": "idle", "x": float(k)}, timeout=30)
                assert r.status_code == 200, r.text

            with _feed(url) as feed:
                assert _post_until_seen(post, feed, lambda k, m: m.get("type") == "agent"
                                        and m["agent"]["x"] == float(k)) is not None
        finally:
            stop_group([proc])
            log.close()
