"""Navigation to a named place (issues 5 and 10): seeded trials on the built-in office and
on real floor plans.

Agents explore the building first (the library: places, maps, linked gateways). Each trial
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
``REAL`` runs the same trials in real buildings (issue 10): the library one agent maps of a
real plan (``../shared/maps/ipa``, ``$AIKE_IPA_DIR``), the rooms from its ground truth as
``bench_realmaps.py`` reads it; ``real-dev`` a building of ``bench_realmaps.DEV_BUILDINGS``,
``real-held-out`` one of ``HELD_OUT_BUILDINGS``, set down at its hub (``bench_building.py``'s
``hub_dock``). Nothing was tuned on either.

Usage: python benchmarks/bench_navigation.py [--trials 10] [--sets dev,held-out-a,...,real-dev]
                                             [--jobs 1] [--out docs/NAVIGATION.md]
(``--jobs N`` runs up to N sets at once, each in its own process with its own server.)
"""

from __future__ import annotations

import argparse
import functools
import logging
import multiprocessing
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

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
    #: "office", or a real plan of the IPA maps by name
    world: str = "office"
    #: where the library's fleet is set down: None for ``pike demo``'s own pick, "hub"
    dock: str | None = None


#: The development set: the constants were tuned on these trials.
DEV = TrialSet("dev", library_agents=1, library_seed=0, trial_seed=0)
#: Held out: never used for tuning.
HELD_OUT = (
    TrialSet("held-out-a", library_agents=3, library_seed=10, trial_seed=1),
    TrialSet("held-out-b", library_agents=3, library_seed=20, trial_seed=2),
)
#: Real buildings (issue 10), never used for tuning: one agent maps the library.
REAL = (
    TrialSet("real-dev", library_agents=1, library_seed=0, trial_seed=3,
             world="Freiburg101_scan"),
    TrialSet("real-held-out", library_agents=1, library_seed=0, trial_seed=4,
             world="lab_b_scan", dock="hub"),
)
SETS = {s.name: s for s in (DEV, *HELD_OUT, *REAL)}


@dataclass
class Rooms:
    """A building's true rooms on a grid whose row 0 is the bottom row: a label per cell (0:
    none, a wall or a doorway) and each free cell's distance to the nearest wall."""

    labels: np.ndarray
    clear_m: np.ndarray
    origin: tuple[float, float]
    resolution_m: float
    count: int

    def room(self, x: float, y: float) -> int:
        r = int(np.floor((y - self.origin[1]) / self.resolution_m))
        c = int(np.floor((x - self.origin[0]) / self.resolution_m))
        rows, cols = self.labels.shape
        return int(self.labels[r, c]) if 0 <= r < rows and 0 <= c < cols else 0

    def room_near(self, x: float, y: float, within_m: float = 1.0) -> int:
        """The room at (x, y); on no room's cell (a place's frame origin in its doorway, where
        the robot stood as it began mapping the place), the room holding most of the cells
        within ``within_m`` (0: none)."""
        here = self.room(x, y)
        if here:
            return here
        r = int(np.floor((y - self.origin[1]) / self.resolution_m))
        c = int(np.floor((x - self.origin[0]) / self.resolution_m))
        k = int(round(within_m / self.resolution_m))
        rows, cols = self.labels.shape
        r0, r1, c0, c1 = max(r - k, 0), min(r + k + 1, rows), max(c - k, 0), min(c + k + 1, cols)
        if r0 >= r1 or c0 >= c1:
            return 0
        yy, xx = np.mgrid[r0:r1, c0:c1]
        near = self.labels[r0:r1, c0:c1][(yy - r) ** 2 + (xx - c) ** 2 <= k * k]
        near = near[near > 0]
        return int(np.bincount(near).argmax()) if len(near) else 0

    def starts(self, label: int) -> np.ndarray:
        """The cells (row, col) of room ``label`` at least 0.5 m from its walls."""
        return np.argwhere((self.labels == label) & (self.clear_m >= 0.5)) if label else \
            np.zeros((0, 2), dtype=int)


@functools.cache
def _plan(world_name: str) -> Any:
    """A real plan, read once per process."""
    from bench_realmaps import load_plan

    return load_plan(world_name)


@functools.cache
def building_truth(world_name: str) -> tuple[Any, Rooms, str]:
    """The simulated world, its true rooms, and what ``DemoFleet`` is given for it (worked
    out once per process: the library, the trials and the report share it)."""
    if world_name == "office":
        world = load_world("office")
        labels = room_labels(world, world_doors("office"))
        clear = ndimage.distance_transform_edt(~world.occupied) * world.resolution_m
        rooms = Rooms(labels, clear, world.origin, world.resolution_m, int(labels.max()))
        return world, rooms, "office"
    from bench_realmaps import data_dir

    plan = _plan(world_name)
    gt = plan.truth
    clear = ndimage.distance_transform_edt(gt.free) * gt.resolution_m
    rooms = Rooms(gt.rooms, clear, gt.origin, gt.resolution_m, len(gt.room_ids))
    return plan.world, rooms, str(data_dir() / f"{world_name}.yaml")


def build_library(
    url: str, fleet_key: str, agents: int = 1, seed: int = 0, world: str = "office",
    dock: str | None = None,
) -> tuple[float, float]:
    """``agents`` agents (robot seeds ``seed``, ``seed + 1``, ...) explore ``world`` through
    the server at ``url``; returns where the start place's frame lies in the world."""
    where = building_truth(world)[2]
    at = None
    if dock == "hub":
        from bench_building import hub_dock

        at = hub_dock(_plan(world))
    fleet = DemoFleet(url, fleet_key, where, agents, seed=seed, dock=at).start()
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
    world_name: str = "office",
) -> list[Row]:
    """Seeded trials: each puts a new robot at a random pose in a random mapped place and
    navigates to another; reached when the true pose ends in the goal's room. The trials of
    ``trial_seed`` 0 are the development set's."""
    world, rooms, _ = building_truth(world_name)
    room = rooms.room
    op = PikeClient(url, op_key)
    try:
        building = op._json("GET", "/map")  # noqa: SLF001
        sx, sy = frame_origin
        # where each place's frame origin lies in the world: its room
        place_room = {p["place_id"]: rooms.room_near(p["x"] + sx, p["y"] + sy)
                      for p in building["places"]}
        names = {p["id"]: p["name"] for p in op.places()}
    finally:
        op.close()
    rng = np.random.default_rng(trial_seed)
    seeds = 1000 * trial_seed  # the robots' and agents' seeds: apart for each trial seed
    rows: list[Row] = []
    # a place whose frame origin lies in no true room (a doorway) has no room to start in
    pids = sorted(p for p, lab in place_room.items() if len(rooms.starts(lab)))
    if len(pids) < 2:  # the library's exploration failed: every trial fails, none can start
        why = f"no trial: the library holds {len(pids)} place(s) in a true room"
        return [(k, "-", "-", why, False) for k in range(trials)]
    for k in range(trials):
        here, goal = rng.choice(pids, size=2, replace=False)
        cand = rooms.starts(place_room[here])
        r, c = cand[rng.integers(len(cand))]
        start = (rooms.origin[0] + (c + 0.5) * rooms.resolution_m,
                 rooms.origin[1] + (r + 0.5) * rooms.resolution_m)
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


def run_set(ts: TrialSet, trials: int) -> tuple[list[Row], int, int]:
    """Build ``ts``'s library on a fresh server and run its trials; the rows, how many
    places the library holds, and how many true rooms the building has."""
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(data_dir=Path(d), operator_key=OP, fleet_key=FLEET, dev=True)
        srv = ServerThread(create_app(settings)).start()
        try:
            origin = build_library(srv.url, FLEET, ts.library_agents, ts.library_seed,
                                   ts.world, ts.dock)
            op = PikeClient(srv.url, OP)
            try:
                places = len(op.places())
            finally:
                op.close()
            print(ts.name, "library:", places, "places")
            rows = run_trials(srv.url, OP, FLEET, trials, origin, trial_seed=ts.trial_seed,
                              world_name=ts.world)
            return rows, places, building_truth(ts.world)[1].count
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
    from bench_realmaps import _commit

    lines = [
        "# Navigation to a named place",
        "",
        f"Measured by `python benchmarks/bench_navigation.py --trials {args.trials} "
        f"--sets {args.sets} --jobs {args.jobs}` at commit {_commit()} on: {describe()}, "
        f"{date.today()}.",
        "The building explored first (the library); then each trial starts a new robot at a "
        "random pose in a mapped place and navigates to another. Success: the true pose ends "
        "in the goal's room. `dev` is the development set the agent's constants were tuned on "
        "(a library one agent mapped of the office with seed 0); the `held-out` sets were "
        "never used for tuning (libraries of the office mapped by three agents, robot seeds "
        "10-12 and 20-22, trials drawn with other seeds). The `real` sets are real floor "
        "plans (issue 10; the rooms from the plan's ground truth, as `bench_realmaps.py` "
        "reads it), never used for tuning either: `real-dev` a building of the development "
        "half, `real-held-out` one of the held-out half, each mapped by one agent. The sets "
        "are named in `benchmarks/bench_navigation.py`.",
        "",
        "| set | building | library | places in library (true rooms) | reached | "
        "ended `done` elsewhere |",
        "|---|---|---|---|---|---|",
    ]
    for ts, (rows, places, true_rooms) in results:
        wins = sum(1 for r in rows if r[4])
        false_arrivals = sum(1 for r in rows if r[3] == "done" and not r[4])
        dock = f", {ts.dock} dock" if ts.dock else ""
        lines.append(
            f"| {ts.name} | {ts.world} | {ts.library_agents} agent(s), seed {ts.library_seed}"
            f"{dock} | {places} ({true_rooms}) | "
            f"**{wins} of {len(rows)}** | {false_arrivals} |"
        )
    lines += ["", "A trial that ends `done` in another room: the agent took a look-alike room "
              "for the one it believed it was in. The agent answers where it is only when one "
              "place fits (every place within `LOCALISE_MARGIN` of the best match, or holding "
              "`LOCALISE_SHARE` of its score, is a look-alike); otherwise it crosses a "
              "look-alike's doorway and matches the place entered against those the "
              "look-alikes lead to by the place graph (`aike_agent/modes/navigate.py`)."]
    for ts, (rows, _, _) in results:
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
