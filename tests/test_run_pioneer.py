"""``aike run`` on the Pioneer driver (issue 16: only the offline ``aike explore`` used it).

The vendor protocol's emulator (``aike pioneer-sim``, the built-in ``gateway`` place) in a
subprocess, a PIKE server on SQLite in a thread, and ``aike run --robot pioneer:URL`` as a
user runs it on a robot laptop: it registers with the fleet key, maps the start place through
the driver (two steps), uploads the map and ends ``done``. Checked on the server's side."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from aike_agent.client import PikeClient
from pike_server.app import create_app
from pike_server.demo import ServerThread
from pike_server.settings import Settings
from shared.grid import FREE, OCCUPIED
from tests.pioneer_sim import AIKE, pioneer_sim

OP_KEY = "op-key-for-the-run-pioneer-test-0123456"
FLEET_KEY = "fleet-key-for-the-run-pioneer-test-0123"


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServerThread]:
    settings = Settings(data_dir=tmp_path / "server", operator_key=OP_KEY, fleet_key=FLEET_KEY,
                        dev=True)
    srv = ServerThread(create_app(settings)).start()
    yield srv
    srv.stop()


@pytest.fixture
def emulator() -> Iterator[str]:
    """``aike pioneer-sim`` serving the gateway place: its URL."""
    with pioneer_sim("gateway") as url:
        yield url


def test_aike_run_explores_through_the_pioneer_driver(
    server: ServerThread, emulator: str, tmp_path: Path
) -> None:
    done = subprocess.run(
        [*AIKE, "run", "--server", server.url, "--name", "pioneer-one", "--fleet-key", FLEET_KEY,
         "--robot", f"pioneer:{emulator}", "--mode", "explore", "--max-steps", "2",
         "--state-dir", str(tmp_path / "state")],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stderr.strip().splitlines()[-1] == "aike run: pioneer-one: done"
    op = PikeClient(server.url, OP_KEY)
    try:
        (agent,) = op.agents()
        assert agent["name"] == "pioneer-one"
        (place,) = op.places()
        (info,) = op.maps(place["id"])
        assert info["author_id"] == agent["id"]
        grid = op.map(place["id"]).grid
        # the driver's sonars drew walls and floor: a map, not an empty grid
        assert int(np.sum(grid.data == FREE)) > 100 and int(np.sum(grid.data == OCCUPIED)) > 20
        # the robot moved through the driver: it reported itself off the start
        assert agent["place_id"] == place["id"]
        assert np.hypot(agent["x"], agent["y"]) > 0.2, agent
    finally:
        op.close()
    # the token was kept for the next start (mode 0600)
    kept = list((tmp_path / "state").rglob("*"))
    assert any(p.is_file() and (p.stat().st_mode & 0o777) == 0o600 for p in kept), kept
