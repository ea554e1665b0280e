"""Navigation to a named place (issue 5): seeded trials on the built-in office.

One agent explores the office first (the library: places, maps, linked gateways). Each trial
then puts a new simulated robot at a random pose in a mapped place, facing north, and runs
``navigate --goal PLACE`` for a random other mapped place: it localises by matching what it
maps around itself against the library, plans over the place graph and crosses gateway by
gateway. A trial succeeds when the robot's true pose ends inside the goal's room.

Usage: python benchmarks/bench_navigation.py [--trials 10] [--out docs/NAVIGATION.md]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aike_agent.agent import FleetAgent  # noqa: E402
from aike_agent.client import PikeClient  # noqa: E402
from aike_agent.robot.sim import SimRobot  # noqa: E402
from pike_server.app import create_app  # noqa: E402
from pike_server.demo import DemoFleet, ServerThread  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared.machine import describe  # noqa: E402
from shared.rosmap import load_world, room_labels, world_doors  # noqa: E402

OP = "op-key-for-the-navigation-benchmark-0001"
FLEET = "fleet-key-for-the-navigation-benchmark-1"


#: One trial's result: (trial, from place, goal place, outcome, reached the goal's room).
Row = tuple[int, str, str, str, bool]


def build_library(url: str, fleet_key: str) -> tuple[float, float]:
    """One agent explores the office through the server at ``url``; returns where the start
    place's frame lies in the world."""
    fleet = DemoFleet(url, fleet_key, "office", 1).start()
    fleet.join(600.0)
    fleet.stop()
    return fleet.frame_origin


def run_trials(
    url: str,
    op_key: str,
    fleet_key: str,
    trials: int,
    frame_origin: tuple[float, float],
    handlers: dict[str, Callable[[FleetAgent, int], None]] | None = None,
) -> list[Row]:
    """Seeded trials: each puts a new robot at a random pose in a random mapped place and
    navigates to another; reached when the true pose ends in the goal's room."""
    world = load_world("office")
    labels = room_labels(world, world_doors("office"))

    def room(x: float, y: float) -> int:
        r, c = world.cell_of(x, y)
        return int(labels[r, c])

    op = PikeClient(url, op_key)
    try:
        building = op._json("GET", "/map")  # noqa: SLF001
        sx, sy = frame_origin
        # where each place's frame origin lies in the world: its room
        place_room = {p["place_id"]: room(p["x"] + sx, p["y"] + sy) for p in building["places"]}
        names = {p["id"]: p["name"] for p in op.places()}
    finally:
        op.close()
    rng = np.random.default_rng(0)
    rows: list[Row] = []
    clear = ndimage.distance_transform_edt(~world.occupied) * world.resolution_m
    for k in range(trials):
        pids = sorted(place_room)
        here, goal = rng.choice(pids, size=2, replace=False)
        cand = np.argwhere((labels == place_room[here]) & (clear >= 0.5))
        r, c = cand[rng.integers(len(cand))]
        start = (world.origin[0] + (c + 0.5) * world.resolution_m,
                 world.origin[1] + (r + 0.5) * world.resolution_m)
        robot = SimRobot(world, start, seed=100 + k)
        client = PikeClient(url)
        reg = client.register(f"nav-{k}", fleet_key)
        agent = FleetAgent(client, reg.id, f"nav-{k}", robot, seed=k, handlers=handlers)
        agent.start()
        try:
            outcome = agent.run("navigate", names[int(goal)])
        except Exception as exc:  # noqa: BLE001 - a failed trial is a result
            outcome = f"error: {exc}"
        finally:
            agent.stop()
            client.close()
        t = robot.true_pose
        ok = room(t.x, t.y) == place_room[int(goal)]
        rows.append((k, names[int(here)], names[int(goal)], outcome, ok))
        print(rows[-1])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--out", default="docs/NAVIGATION.md")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(data_dir=Path(d), operator_key=OP, fleet_key=FLEET, dev=True)
        srv = ServerThread(create_app(settings)).start()
        try:
            origin = build_library(srv.url, FLEET)
            rows = run_trials(srv.url, OP, FLEET, args.trials, origin)
        finally:
            srv.stop()
    wins = sum(1 for r in rows if r[4])
    false_arrivals = sum(1 for r in rows if r[3] == "done" and not r[4])
    lines = [
        "# Navigation to a named place",
        "",
        f"Measured by `python benchmarks/bench_navigation.py --trials {args.trials}` on: "
        f"{describe()}.",
        "The office explored first by one agent; then each trial starts a new robot at a random "
        "pose in a mapped place and navigates to another. Success: the true pose ends in the "
        "goal's room.",
        "",
        f"**{wins} of {len(rows)} trials reached the goal.** "
        f"{false_arrivals} ended `done` in another room than the goal's: the agent took a "
        "look-alike room for the one it believed it was in.",
        "",
        "| trial | from | goal | outcome | reached |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {k} | {a} | {b} | {o[:60]} | {'yes' if ok else 'no'} |"
              for k, a, b, o, ok in rows]
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
