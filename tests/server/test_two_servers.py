"""Two real ``pike serve`` processes on one Postgres: agents racing through both never see two
holders of a refinement token, because the database, not a process, holds the invariant."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from shared.grid import OccupancyGrid
from tests.server.conftest import FLEET, FLEET_KEY, OP, OPERATOR_KEY, free_port, fresh_postgres

AGENTS = 12
ROUNDS = 4
#: the churn ends once this many turns inside were taken (or each agent tried MAX_TRIES):
#: a count of events, not a stretch of wall time, so a loaded machine only makes it slower
CHURN_WINS = 24
MAX_TRIES = 400


def _pike_command() -> list[str]:
    script = Path(sys.executable).parent / "pike"
    return [str(script)] if script.exists() else [sys.executable, "-m", "pike_server.cli"]


def stop_group(procs: list[subprocess.Popen[bytes]]) -> None:
    """Stop each process started with ``start_new_session`` and whatever it started: the
    whole process group (faketime runs the server as its child, and uvicorn's workers are
    the supervisor's: stopping the first alone left the server running after the suite)."""
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
    for p in procs:  # the group's other members, once its leader is gone
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)


@contextmanager
def _serve_two(tmp_path: Path, second_env: dict[str, str] | None = None,
               second_wrap: tuple[str, ...] = ()) -> Iterator[list[str]]:
    """Two ``pike serve`` processes on one fresh Postgres; the second with ``second_env``
    added to its environment and its command line after ``second_wrap``."""
    with fresh_postgres() as url:
        env = {**os.environ, "PIKE_DATA_DIR": str(tmp_path), "PIKE_OPERATOR_KEY": OPERATOR_KEY,
               "PIKE_FLEET_KEY": FLEET_KEY, "PIKE_POLL_INTERVAL_S": "0.2"}
        procs, urls = [], []
        try:
            for i in range(2):
                port = free_port()
                log = (tmp_path / f"server{i}.log").open("w")
                procs.append(subprocess.Popen(
                    [*(second_wrap if i == 1 else ()), *_pike_command(), "serve",
                     "--database-url", url, "--host", "127.0.0.1",
                     "--port", str(port), "--log-level", "warning"],
                    env={**env, **(second_env or {})} if i == 1 else env,
                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
                log.close()
                urls.append(f"http://127.0.0.1:{port}")
            # a bound on waiting, not a speed claim: two servers migrating one database on
            # a loaded 2-core machine have taken over a minute to answer
            deadline = time.monotonic() + 240
            for u, p in zip(urls, procs, strict=True):
                while True:
                    assert p.poll() is None, (tmp_path / "server0.log").read_text()
                    try:
                        if httpx.get(f"{u}/healthz", timeout=1).status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                    assert time.monotonic() < deadline, "pike serve did not come up"
                    time.sleep(0.1)
            yield urls
        finally:
            stop_group(procs)


@pytest.fixture
def two_servers(tmp_path: Path) -> Iterator[list[str]]:
    with _serve_two(tmp_path) as urls:
        yield urls


#: the second server's clock runs this far ahead: past the lease TTL (30 s) and the
#: reservation TTL (15 s), so judged by its own clock it would take everything held
SKEW_S = 31


def _ahead() -> tuple[dict[str, str], tuple[str, ...]]:
    """How the second server's clock is put ahead: under faketime where it is installed
    (every clock the process reads), else by the offset setting (every reading the process
    takes outside a deciding statement)."""
    faketime = shutil.which("faketime")
    if faketime:
        return {}, (faketime, "-f", f"+{SKEW_S}s")
    return {"PIKE_CLOCK_OFFSET_S": str(SKEW_S)}, ()


def test_a_server_31_s_ahead_hands_out_nothing_held(tmp_path: Path) -> None:
    env, wrap = _ahead()
    with _serve_two(tmp_path, env, wrap) as urls:
        right, ahead = (httpx.Client(base_url=u, timeout=15) for u in urls)
        try:
            tokens = [right.post("/api/v1/agents", json={"name": f"agent{i}"},
                                 headers=FLEET).json()["token"] for i in range(AGENTS)]
            heads = [{"Authorization": f"Bearer {t}"} for t in tokens]
            doubles = 0
            for rnd in range(ROUNDS):
                pid = right.post("/api/v1/places", json={"name": f"room{rnd}"},
                                 headers=OP).json()["id"]
                gid = right.post("/api/v1/gateways", headers=OP, json={
                    "place_a": pid, "x": 1.0, "y": 0.0, "width": 0.8}).json()["id"]
                # agent 0 holds both through the right server; the rest claim them through
                # the one that is ahead, at once
                assert right.post(f"/api/v1/places/{pid}/lease",
                                  headers=heads[0]).status_code == 201
                assert right.post(f"/api/v1/gateways/{gid}/reservation",
                                  headers=heads[0]).status_code == 201
                barrier = threading.Barrier(AGENTS - 1)

                def claim(i: int, pid: int = pid, gid: int = gid,
                          barrier: threading.Barrier = barrier) -> list[int]:
                    barrier.wait(10)
                    return [ahead.post(path, headers=heads[i]).status_code for path in (
                        f"/api/v1/places/{pid}/lease", f"/api/v1/gateways/{gid}/reservation")]

                with ThreadPoolExecutor(AGENTS - 1) as pool:
                    codes = [c for cs in pool.map(claim, range(1, AGENTS)) for c in cs]
                doubles += codes.count(201)
                assert set(codes) == {409}, codes
            assert doubles == 0
        finally:
            right.close()
            ahead.close()


def test_agents_racing_through_two_servers_never_see_two_holders(two_servers: list[str]
                                                                 ) -> None:
    clients = [httpx.Client(base_url=u, timeout=15) for u in two_servers]
    try:
        tokens = []
        for i in range(AGENTS):
            r = clients[i % 2].post("/api/v1/agents", json={"name": f"agent{i}"}, headers=FLEET)
            assert r.status_code == 201, r.text
            tokens.append(r.json()["token"])
        # A name registered through one server is taken on the other as well.
        assert clients[1].post("/api/v1/agents", json={"name": "agent0"},
                               headers=FLEET).status_code == 409

        # Rounds: everyone claims a fresh place at once, half through each server.
        for rnd in range(ROUNDS):
            pid = clients[0].post("/api/v1/places", json={"name": f"room{rnd}"},
                                  headers=OP).json()["id"]
            barrier = threading.Barrier(AGENTS)

            def claim(i: int, pid: int = pid, barrier: threading.Barrier = barrier) -> int:
                barrier.wait(10)
                return clients[i % 2].post(f"/api/v1/places/{pid}/lease",
                                           headers={"Authorization": f"Bearer {tokens[i]}"}
                                           ).status_code

            with ThreadPoolExecutor(AGENTS) as pool:
                codes = list(pool.map(claim, range(AGENTS)))
            assert codes.count(201) == 1 and codes.count(409) == AGENTS - 1, codes

        # Churn: agents take, use and give back one token through either server for a while;
        # the test watches that no two of them are ever inside at once.
        pid = clients[0].post("/api/v1/places", json={"name": "contested"},
                              headers=OP).json()["id"]
        grid = OccupancyGrid.unknown(4, 4).to_wire()
        lock = threading.Lock()
        inside = [0]
        worst = [0]
        fencings: list[int] = []

        def churn(i: int) -> int:
            wins = 0
            headers = {"Authorization": f"Bearer {tokens[i]}"}
            n = 0
            while n < MAX_TRIES and len(fencings) < CHURN_WINS:
                n += 1
                c = clients[(i + n) % 2]
                r = c.post(f"/api/v1/places/{pid}/lease", headers=headers)
                if r.status_code != 201:
                    assert r.status_code == 409 and r.json()["code"] == "place_leased"
                    continue
                f = r.json()["fencing"]
                with lock:
                    inside[0] += 1
                    worst[0] = max(worst[0], inside[0])
                    fencings.append(f)
                w = clients[(i + n + 1) % 2].post(f"/api/v1/places/{pid}/maps",
                                                  json={**grid, "fencing": f}, headers=headers)
                assert w.status_code == 201, w.text
                with lock:
                    inside[0] -= 1
                assert c.delete(f"/api/v1/places/{pid}/lease", headers=headers
                                ).status_code == 204
                wins += 1
            return wins

        with ThreadPoolExecutor(AGENTS) as pool:
            wins = list(pool.map(churn, range(AGENTS)))
        assert worst[0] == 1
        assert sum(wins) >= CHURN_WINS and len(set(fencings)) == len(fencings)
        history = clients[1].get(f"/api/v1/places/{pid}/maps", headers=OP).json()
        assert [h["version"] for h in history] == list(range(1, len(fencings) + 1))
        assert sorted(h["fencing"] for h in history) == sorted(fencings)
    finally:
        for c in clients:
            c.close()


def test_a_command_posted_to_one_server_reaches_a_session_on_the_other(two_servers: list[str]
                                                                       ) -> None:
    from aike_agent.client import AgentSession, PikeClient

    with PikeClient(two_servers[0]) as fleet, PikeClient(two_servers[1], OPERATOR_KEY) as op:
        reg = fleet.register("walker", FLEET_KEY)
        with AgentSession(two_servers[0], reg.id, reg.token) as session:
            session.wait_for(lambda m: m.get("type") == "command")
            op.command(reg.id, "pause")
            msg = session.wait_for(lambda m: m.get("state") == "paused", timeout_s=10)
            assert msg["version"] == 1
            # Map news crosses processes too: fetched through one, written through the other.
            with PikeClient(two_servers[1]) as writer, PikeClient(two_servers[1],
                                                                   reg.token) as reader:
                writer.register("writer", FLEET_KEY)
                place = writer.create_place("annex")
                lease = writer.acquire_lease(place["id"])
                grid = OccupancyGrid.unknown(3, 3)
                writer.post_map(place["id"], grid, lease.fencing)
                assert reader.map(place["id"]).version == 1
                writer.post_map(place["id"], grid, lease.fencing)
            news = session.wait_for(lambda m: m.get("type") == "map_updated", timeout_s=10)
            assert (news["place_id"], news["version"]) == (place["id"], 2)
