"""Navigation to a named place (issue 5): seeded trials on the built-in office.

Agents explore the office first (the library: places, maps, linked gateways). Each trial
then puts a new simulated robot at a random pose in a mapped place, facing north, and runs
``navigate --goal PLACE`` for a random other mapped place: it localises by matching what it
maps around itself against the library, plans over the place graph and crosses gateway by
gateway. A trial succeeds when the robot's true pose ends inside the goal's room.

Tuning apart from judging (issue 16). ``DEV`` is the development set: the trials on which
the agent's constants were chosen (the doorway feel's run lengths and slip in
``aike_agent/doorway.py``, the tries per gateway in ``aike_agent/modes/explore.py``, the
margin and share within which another place is a look-alike, ``LOCALISE_MARGIN`` and
``LOCALISE_SHARE`` in ``aike_agent/pose.py``): a library one agent mapped with seed 0,
trials drawn with seed 0.
``HELD_OUT`` sets were never looked at while tuning: libraries mapped by three agents (robot
seeds 10-12 and 20-22), trials drawn with other seeds (robots and agents seeded apart from
the development set's). Change a constant on ``DEV`` only; judge it on ``HELD_OUT``.
``tests/test_navigation.py`` runs ``DEV`` (``build_library`` and ``run_trials`` with their
default seeds).

Usage: python benchmarks/bench_navigation.py [--trials 10] [--sets dev,held-out-a,...]
                                             [--jobs 1] [--out docs/NAVIGATION.md]
(``--jobs N`` runs up to N sets at once, each in its own process with its own server.)
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from datetime import date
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


@dataclass(frozen=True)
class TrialSet:
    """A library (``library_agents`` agents, robot seeds from ``library_seed``) and the seed
    that draws the trials' starts and goals (robots and agents seeded from it too)."""

    name: str
    library_agents: int
    library_seed: int
    trial_seed: int


#: The development set: the constants were tuned on these trials.
DEV = TrialSet("dev", library_agents=1, library_seed=0, trial_seed=0)
#: Held out: never used for tuning.
HELD_OUT = (
    TrialSet("held-out-a", library_agents=3, library_seed=10, trial_seed=1),
    TrialSet("held-out-b", library_agents=3, library_seed=20, trial_seed=2),
)
SETS = {s.name: s for s in (DEV, *HELD_OUT)}


def build_library(
    url: str, fleet_key: str, agents: int = 1, seed: int = 0
) -> tuple[float, float]:
    """``agents`` agents (robot seeds ``seed``, ``seed + 1``, ...) explore the office through
    the server at ``url``; returns where the start place's frame lies in the world."""
    fleet = DemoFleet(url, fleet_key, "office", agents, seed=seed).start()
    fleet.join(600.0)
    fleet.stop()
    for a in fleet.agents:
        taken_away(url, a.agent_id, a.client.token)
    return fleet.frame_origin


def taken_away(url: str, agent_id: int, token: str | None) -> None:
    """The robot is taken out of the building (the trials' worlds hold none of the robots
    before them): its agent reports that it stands in no place, so no later robot plans
    round, or leaves out the echoes of, a robot that is not there."""
    with PikeClient(url, token) as client:
        client.put_state(agent_id, "idle")


def run_trials(
    url: str,
    op_key: str,
    fleet_key: str,
    trials: int,
    frame_origin: tuple[float, float],
    handlers: dict[str, Callable[[FleetAgent, int], None]] | None = None,
    trial_seed: int = 0,
) -> list[Row]:
    """Seeded trials: each puts a new robot at a random pose in a random mapped place and
    navigates to another; reached when the true pose ends in the goal's room. The trials of
    ``trial_seed`` 0 are the development set's."""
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
    rng = np.random.default_rng(trial_seed)
    seeds = 1000 * trial_seed  # the robots' and agents' seeds: apart for each trial seed
    rows: list[Row] = []
    clear = ndimage.distance_transform_edt(~world.occupied) * world.resolution_m
    pids = sorted(place_room)
    if len(pids) < 2:  # the library's exploration failed: every trial fails, none can start
        why = f"no trial: the library holds {len(pids)} place(s)"
        return [(k, "-", "-", why, False) for k in range(trials)]
    for k in range(trials):
        here, goal = rng.choice(pids, size=2, replace=False)
        cand = np.argwhere((labels == place_room[here]) & (clear >= 0.5))
        r, c = cand[rng.integers(len(cand))]
        start = (world.origin[0] + (c + 0.5) * world.resolution_m,
                 world.origin[1] + (r + 0.5) * world.resolution_m)
        robot = SimRobot(world, start, seed=seeds + 100 + k)
        client = PikeClient(url)
        reg = client.register(f"nav-{k}", fleet_key)
        agent = FleetAgent(client, reg.id, f"nav-{k}", robot, seed=seeds + k, handlers=handlers)
        agent.start()
        try:
            outcome = agent.run("navigate", names[int(goal)])
        except Exception as exc:  # noqa: BLE001 - a failed trial is a result
            outcome = f"error: {exc}"
        finally:
            agent.stop()
            client.close()
            taken_away(url, reg.id, reg.token)
        t = robot.true_pose
        ok = room(t.x, t.y) == place_room[int(goal)]
        rows.append((k, names[int(here)], names[int(goal)], outcome, ok))
        print(rows[-1])
    return rows


def run_set(ts: TrialSet, trials: int) -> tuple[list[Row], int]:
    """Build ``ts``'s library on a fresh server and run its trials; the rows and how many
    places the library holds."""
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(data_dir=Path(d), operator_key=OP, fleet_key=FLEET, dev=True)
        srv = ServerThread(create_app(settings)).start()
        try:
            origin = build_library(srv.url, FLEET, ts.library_agents, ts.library_seed)
            op = PikeClient(srv.url, OP)
            try:
                places = len(op.places())
            finally:
                op.close()
            print(ts.name, "library:", places, "places")
            rows = run_trials(srv.url, OP, FLEET, trials, origin, trial_seed=ts.trial_seed)
            return rows, places
        finally:
            srv.stop()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--sets", default=",".join(SETS), help="comma-separated: " + ", ".join(SETS))
    ap.add_argument("--jobs", type=int, default=1, help="sets run at once (processes)")
    ap.add_argument("--out", default="docs/NAVIGATION.md")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    chosen = [SETS[n] for n in args.sets.split(",")]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(min(args.jobs, len(chosen))) as pool:
            outs = pool.starmap(run_set, [(ts, args.trials) for ts in chosen])
    else:
        outs = [run_set(ts, args.trials) for ts in chosen]
    results = list(zip(chosen, outs, strict=True))
    lines = [
        "# Navigation to a named place",
        "",
        f"Measured by `python benchmarks/bench_navigation.py --trials {args.trials} "
        f"--sets {args.sets} --jobs {args.jobs}` on: {describe()}, {date.today()}.",
        "The office explored first (the library); then each trial starts a new robot at a "
        "random pose in a mapped place and navigates to another. Success: the true pose ends "
        "in the goal's room. `dev` is the development set the agent's constants were tuned on "
        "(a library one agent mapped with seed 0); the `held-out` sets were never used for "
        "tuning (libraries mapped by three agents, robot seeds 10-12 and 20-22, trials drawn "
        "with other seeds). The sets are named in `benchmarks/bench_navigation.py`.",
        "",
        "| set | library | places in library | reached | ended `done` elsewhere |",
        "|---|---|---|---|---|",
    ]
    for ts, (rows, places) in results:
        wins = sum(1 for r in rows if r[4])
        false_arrivals = sum(1 for r in rows if r[3] == "done" and not r[4])
        lines.append(
            f"| {ts.name} | {ts.library_agents} agent(s), seed {ts.library_seed} | "
            f"{places} of 7 | **{wins} of {len(rows)}** | {false_arrivals} |"
        )
    lines += ["", "A trial that ends `done` in another room: the agent took a look-alike room "
              "for the one it believed it was in. The agent answers where it is only when one "
              "place fits (every place within `LOCALISE_MARGIN` of the best match, or holding "
              "`LOCALISE_SHARE` of its score, is a look-alike); otherwise it crosses a "
              "look-alike's doorway and matches the place entered against those the "
              "look-alikes lead to by the place graph (`aike_agent/modes/navigate.py`)."]
    for ts, (rows, _) in results:
        lines += [
            "",
            f"## {ts.name}",
            "",
            "| trial | from | goal | outcome | reached |",
            "|---|---|---|---|---|",
        ]
        lines += [f"| {k} | {a} | {b} | {o[:60]} | {'yes' if ok else 'no'} |"
                  for k, a, b, o, ok in rows]
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
