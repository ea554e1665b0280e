"""A real Chromium (Debian's ``/usr/bin/chromium``) driven by Playwright against a real uvicorn
on 127.0.0.1. Without Chromium or Playwright the browser tests skip, saying which is missing
(CI installs Chromium). Every request the page makes is checked: none may leave 127.0.0.1.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from tests.browser.chromium import chromium_missing, launch_chromium
from tests.server.conftest import (
    DEPENDENCY_WARNINGS,
    FLEET,
    OP,
    OPERATOR_KEY,
    AgentCred,
    FakeClock,
    ThreadServer,
    make_settings,
)

#: Waits for the page (event waits, not sleeps): generous for a loaded 2-core machine.
WAIT_MS = 60_000


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in item.path.parents:
            for spec in DEPENDENCY_WARNINGS:
                item.add_marker(pytest.mark.filterwarnings(spec))


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    # module scope: Playwright's sync API keeps an event loop running (on a greenlet) in the
    # main thread while it is open; left open for the session, it broke later tests that run
    # asyncio themselves or compile code (schemathesis, the in-flight limit test)
    missing = chromium_missing()
    if missing is not None:
        pytest.skip(f"{missing}; CI installs both")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = launch_chromium(pw)
        yield b
        b.close()


@dataclass
class Watch:
    """What the page did: console errors, requests, websockets, requests stopped off-host."""

    host: str
    console_errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)
    sockets: list[Any] = field(default_factory=list)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ThreadServer]:
    from pike_server.app import create_app

    app = create_app(make_settings(f"sqlite:///{tmp_path / 'pike.sqlite3'}", tmp_path / "data"),
                     clock=FakeClock())
    srv = ThreadServer(app).start()
    yield srv
    srv.stop()
    app.state.pike.engine.dispose()


@pytest.fixture
def api(server: ThreadServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url + "/api/v1", timeout=60.0) as c:
        yield c


def register(api: httpx.Client, name: str) -> AgentCred:
    r = api.post("/agents", json={"name": name}, headers=FLEET)
    assert r.status_code == 201, r.text
    d = r.json()
    return AgentCred(d["id"], d["name"], d["token"])


@pytest.fixture
def page(browser: Any, server: ThreadServer) -> Iterator[tuple[Any, Watch]]:
    from playwright.sync_api import expect

    expect.set_options(timeout=WAIT_MS)
    watch = Watch(host=urlsplit(server.url).netloc)
    context = browser.new_context(viewport={"width": 1280, "height": 800})

    def gate(route: Any) -> None:
        if urlsplit(route.request.url).netloc == watch.host or route.request.url.startswith(
                ("data:", "blob:")):
            route.continue_()
        else:
            watch.blocked.append(route.request.url)
            route.abort()

    context.route("**/*", gate)
    p = context.new_page()
    p.set_default_timeout(WAIT_MS)
    p.on("console", lambda m: watch.console_errors.append(m.text) if m.type == "error" else None)
    p.on("pageerror", lambda e: watch.console_errors.append(f"page error: {e}"))
    p.on("request", lambda r: watch.requests.append(r.url))
    p.on("websocket", lambda ws: watch.sockets.append(ws))
    yield p, watch
    context.close()


def log_in(p: Any, url: str, key: str = OPERATOR_KEY) -> None:
    """Open the dashboard and give it ``key``."""
    if p.url != url + "/":
        p.goto(url + "/")
    p.fill("#key", key)
    p.click("#login button")


__all__ = ["OP", "OPERATOR_KEY", "Watch", "log_in", "register"]
