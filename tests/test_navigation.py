"""Navigation (issue 5): one agent explores the office into a library of places; then ten
seeded trials each put a new robot at a random pose in a mapped place and navigate to another
by name. Checked from the simulator's truth: the robot ends in the goal's room. A place flag
calls its handler before the agent leaves that place. The trials are those of
``benchmarks/bench_navigation.py`` (docs/NAVIGATION.md)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import pytest

from aike_agent.client import PikeClient
from pike_server.app import create_app
from pike_server.demo import ServerThread
from pike_server.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
OP_KEY = "op-key-for-navigation-tests-0123456789"
FLEET_KEY = "fleet-key-for-navigation-tests-012345"


def _bench() -> Any:
    spec = importlib.util.spec_from_file_location(
        "bench_navigation", ROOT / "benchmarks" / "bench_navigation.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_navigation"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(3600)  # a hang bound for a long simulation, not a speed goal
def test_nine_of_ten_seeded_trials_reach_the_named_place(tmp_path: Path) -> None:
    bench = _bench()
    settings = Settings(data_dir=tmp_path, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True)
    srv = ServerThread(create_app(settings)).start()
    try:
        # the start place carries a flag: whoever leaves it runs the flag's handler first
        op = PikeClient(srv.url, OP_KEY)
        start_id = int(op.create_place("start", flags=["elevator"])["id"])
        op.close()
        origin = bench.build_library(srv.url, FLEET_KEY)
        called: list[tuple[str, int]] = []
        handlers = {"elevator": lambda agent, place_id: called.append((agent.name, place_id))}
        rows = bench.run_trials(srv.url, OP_KEY, FLEET_KEY, 10, origin, handlers=handlers)
    finally:
        srv.stop()
    reached = [r for r in rows if r[4]]
    assert len(reached) >= 9, rows
    # every trial that set out from the start place called the handler there, once per
    # departure; no other place has the flag
    left_start = {f"nav-{k}" for k, here, _goal, _outcome, _ok in rows if here == "start"}
    assert left_start, rows
    assert {name for name, _ in called} >= left_start
    assert {pid for _, pid in called} == {start_id}
