"""Fixtures for the PIKE server tests: every DB-backed test runs on SQLite and on Postgres.

Postgres comes from ``PIKE_TEST_POSTGRES_URL`` (an SQLAlchemy URL, e.g.
``postgresql+psycopg://postgres@127.0.0.1:5432/postgres``); each test gets a fresh database
``pike_test_<random>``, dropped afterwards. Without the variable the Postgres cases skip.
"""

from __future__ import annotations

import os
import queue
import secrets
import socket
import threading
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import uvicorn
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from pike_server.settings import Settings

#: Warnings from dependencies, not from us; each one named, nothing broader.
DEPENDENCY_WARNINGS = [
    # starlette's TestClient still uses an alias that anyio >= 4.12 deprecates.
    r"ignore:The anyio\.abc\.BlockingPortal alias is deprecated:DeprecationWarning",
    # schemathesis' pytest plugin (loaded for every test) touches a deprecated jsonschema name.
    r"ignore:jsonschema\.exceptions\.RefResolutionError is deprecated:DeprecationWarning",
    # fastapi's telemetry imports opentelemetry._logs, deprecated since opentelemetry 1.46.
    r"ignore:The opentelemetry\._logs module is deprecated:DeprecationWarning",
]

with warnings.catch_warnings():
    for _spec in DEPENDENCY_WARNINGS:
        _, _msg, _cat = _spec.split(":")
        warnings.filterwarnings("ignore", message=_msg, category=DeprecationWarning)
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from pike_server.app import create_app

PG_ENV = "PIKE_TEST_POSTGRES_URL"
OPERATOR_KEY = "test-operator-key-0123456789"
FLEET_KEY = "test-fleet-key-0123456789"
OP = {"Authorization": f"Bearer {OPERATOR_KEY}"}
FLEET = {"Authorization": f"Bearer {FLEET_KEY}"}
#: A wall-clock limit that only ends a hung test (nothing happened at all), never a speed
#: check: far past what a loaded 2-core machine takes to start or stop a uvicorn.
HANG_S = 60.0


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here not in item.path.parents:
            continue  # only this directory's tests
        for spec in DEPENDENCY_WARNINGS:
            item.add_marker(pytest.mark.filterwarnings(spec))


@pytest.fixture(autouse=True)
def _no_pike_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests choose their own settings: drop PIKE_* from the environment (except the test DB)."""
    for name in list(os.environ):
        if name.startswith("PIKE_") and name != PG_ENV:
            monkeypatch.delenv(name)


class FakeClock:
    """A clock the test moves by hand (epoch seconds)."""

    def __init__(self) -> None:
        self.now = time.time()
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self.now

    def advance(self, seconds: float) -> None:
        with self._lock:
            self.now += seconds


@contextmanager
def fresh_postgres() -> Iterator[str]:
    """A new, empty Postgres database for one test; dropped afterwards."""
    admin = os.environ.get(PG_ENV)
    if not admin:
        pytest.skip(f"{PG_ENV} is not set (e.g. postgresql+psycopg://postgres@127.0.0.1/postgres)")
    name = f"pike_test_{secrets.token_hex(6)}"
    engine = create_engine(admin, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        yield make_url(admin).set(database=name).render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


# ``db_url`` (each test on SQLite and on Postgres) is in tests/conftest.py, for every directory.


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


def make_settings(db_url: str, data_dir: Path, **kw: object) -> Settings:
    base: dict[str, object] = {
        "database_url": db_url,
        "data_dir": data_dir,
        "operator_key": OPERATOR_KEY,
        "fleet_key": FLEET_KEY,
        "poll_interval_s": 0.2,
    }
    base.update(kw)
    return Settings(**base)  # type: ignore[arg-type]


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    return make_settings(db_url, tmp_path / "data")


@pytest.fixture
def app(settings: Settings, clock: FakeClock) -> Iterator[FastAPI]:
    app = create_app(settings, clock=clock)
    yield app
    app.state.pike.engine.dispose()


def receive_json(ws: Any) -> Any:
    """``ws.receive_json()`` of a TestClient websocket, bounded by ``HANG_S``: its own receive
    waits forever, so a message that never comes would hang the suite; here it fails the test.
    An error the receive raises (a close, ``WebSocketDisconnect``) is raised here as it was."""
    box: queue.Queue[tuple[bool, Any]] = queue.Queue(1)

    def read() -> None:
        try:
            box.put((True, ws.receive_json()))
        except BaseException as exc:  # handed to the test's thread, raised there
            box.put((False, exc))

    threading.Thread(target=read, daemon=True).start()
    try:
        ok, got = box.get(timeout=HANG_S)
    except queue.Empty:
        raise AssertionError(f"no websocket message in {HANG_S:g} s (a hang bound)") from None
    if not ok:
        raise got
    return got


def next_message(ws: Any, kind: str, limit: int = 20) -> dict[str, Any]:
    """The next message of type ``kind`` on ``ws``, passing over up to ``limit`` others."""
    for _ in range(limit):
        msg = receive_json(ws)
        if msg.get("type") == kind:
            return dict(msg)
    raise AssertionError(f"no {kind} message in {limit}")


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


@dataclass
class AgentCred:
    id: int
    name: str
    token: str

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}


def register(client: TestClient, name: str) -> AgentCred:
    r = client.post("/api/v1/agents", json={"name": name}, headers=FLEET)
    assert r.status_code == 201, r.text
    d = r.json()
    return AgentCred(d["id"], d["name"], d["token"])


def new_place(client: TestClient, name: str, who: dict[str, str] = OP) -> int:
    r = client.post("/api/v1/places", json={"name": name}, headers=who)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ThreadServer:
    """A real uvicorn on 127.0.0.1 in a thread (for the websocket client and the CLI)."""

    def __init__(self, app: FastAPI, port: int | None = None) -> None:
        self.app = app
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> ThreadServer:
        config = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning",
                                lifespan="off", ws="websockets-sansio")
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + HANG_S
        while not self._server.started:
            if time.monotonic() > deadline:
                raise RuntimeError(f"uvicorn did not start in {HANG_S:g} s (a hang bound)")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        assert self._server is not None and self._thread is not None
        self._server.should_exit = True
        self._thread.join(HANG_S)


@pytest.fixture
def live_server(app: FastAPI) -> Iterator[ThreadServer]:
    server = ThreadServer(app).start()
    yield server
    server.stop()
