"""How well the localiser (aike_agent/localise.py) knows where the robot is: pose error against
the simulator's truth, beside dead reckoning alone.

Places: the built-in worlds (gateway, l-place, complex, office) and rooms of real plans (the
IPA room-segmentation maps in ``../shared/maps/ipa`` or ``$AIKE_IPA_DIR``, each cropped to one
room: its pixels free, everything else wall, doorways closed). Each place's map is its truth
rasterised onto the library's 10 cm lattice (``map_of_world``): the error measured is the
localiser's, not the mapper's.

- **Tracking**: from the place's start (known, as at the dock or after a crossing), a seeded
  random walk of LEGS legs (a turn, then 0.4 to 1.2 m where the world leaves room), a
  full-turn scan after each; after every scan the estimate's error and dead reckoning's
  (the start plus the odometry) are recorded. Realistic noise (2 % distance scale, 1 degree
  per turn, sonar noise, dropouts, multipath).
- **Global**: woken at the place's start with a uniform prior over every place of the library
  (all the places above); a scan, then up to three moves that ``propose_move`` picks while the
  answer is ambiguous. Recorded: the place named, confident or not, the pose error.

Usage: python benchmarks/bench_localise.py [--quick] [--seeds 2] [--out docs/LOCALISE.md]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from aike_agent.localise import Localiser, SonarMap, map_of_world  # noqa: E402
from aike_agent.pose import (  # noqa: E402  (what the agent's calls use, for the report)
    LOCALISE_MARGIN,
    LOCALISE_SHARE,
    RECOVER_MAX_STD_M,
    RECOVER_PARTICLES,
    RECOVER_SIGMA_M,
    RECOVER_SIGMA_RAD,
    RELOCALISE_WINDOW_M,
)
from aike_agent.robot.base import Pose, scan_full_turn  # noqa: E402
from aike_agent.robot.sim import SimRobot  # noqa: E402
from shared.machine import describe as machine  # noqa: E402
from shared.rosmap import load_world  # noqa: E402
from shared.world import World  # noqa: E402

BUILT_IN = ("gateway", "l-place", "complex", "office")
#: Real plans and how many of their rooms (the largest ordinary rooms, up to ROOM_MAX_M2).
IPA_PLANS = ("office_c", "lab_a_scan")
ROOM_MAX_M2 = 45.0
LEGS = 15
GLOBAL_MOVES = 3


@dataclass
class Place:
    name: str
    world: World
    start: tuple[float, float]
    smap: SonarMap = field(init=False)

    def __post_init__(self) -> None:
        self.smap = SonarMap(map_of_world(self.world))


def ipa_room(plan_name: str) -> Place | None:
    """The largest ordinary room of a real plan under ROOM_MAX_M2, cropped to itself."""
    import bench_realmaps as rm

    try:
        plan = rm.load_plan(plan_name)
    except (OSError, ValueError) as exc:
        print(f"skipping {plan_name}: {exc}", file=sys.stderr)
        return None
    places = [
        p
        for p in rm.places_of(plan, "dev")
        if p.kind in ("room", "large room") and p.area_m2 <= ROOM_MAX_M2
    ]
    if not places:
        return None
    place = max(places, key=lambda p: p.area_m2)
    gt = plan.truth
    room = gt.rooms == place.room
    room = ndimage.binary_dilation(room, iterations=1) & gt.free  # the room's own edge pixels
    rows, cols = np.nonzero(room)
    pad = int(round(0.5 / gt.resolution_m))
    r0, r1 = max(rows.min() - pad, 0), rows.max() + pad + 1
    c0, c1 = max(cols.min() - pad, 0), cols.max() + pad + 1
    occ = ~room[r0:r1, c0:c1]
    origin = (gt.origin[0] + c0 * gt.resolution_m, gt.origin[1] + r0 * gt.resolution_m)
    w = World(occ, gt.resolution_m, origin, name=place.name, default_start=place.start)
    return Place(place.name, w, place.start)


def clear_leg(w: World, p: Pose, rng: np.random.Generator) -> tuple[float, float]:
    """A random turn and a drive of 0.4 to 1.2 m that the world leaves room for."""
    for _ in range(50):
        turn = float(rng.uniform(-math.pi, math.pi))
        dist = float(rng.uniform(0.4, 1.2))
        h = p.theta + turn
        ends = [(p.x + t * math.cos(h), p.y + t * math.sin(h)) for t in (dist / 2, dist + 0.3)]
        if all(w.clearance_ok(x, y, 0.3) for x, y in ends):
            return turn, dist
    return math.pi, 0.0


def heading_error(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@dataclass
class Track:
    place: str
    loc_m: list[float] = field(default_factory=list)
    loc_rad: list[float] = field(default_factory=list)
    dr_m: list[float] = field(default_factory=list)
    dr_rad: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)


def track(place: Place, seed: int, legs: int) -> Track:
    w = place.world
    rng = np.random.default_rng(1000 + seed)
    robot = SimRobot(w, place.start, seed=seed)
    t0 = robot.true_pose
    loc = Localiser({place.name: place.smap}, seed=seed)
    loc.start_at(place.name, t0.x, t0.y, t0.theta, odom=robot.odometry())
    out = Track(place.name)
    for _ in range(legs):
        turn, dist = clear_leg(w, robot.true_pose, rng)
        robot.rotate(turn)
        robot.move(dist)
        rays = scan_full_turn(robot)
        c0 = time.process_time()
        est = loc.update(rays, robot.odometry())
        out.cpu_s.append(time.process_time() - c0)
        t, o = robot.true_pose, robot.odometry()
        out.loc_m.append(math.hypot(est.x - t.x, est.y - t.y))
        out.loc_rad.append(heading_error(est.theta, t.theta))
        out.dr_m.append(math.hypot(t0.x + o.x - t.x, t0.y + o.y - t.y))
        out.dr_rad.append(heading_error(o.theta, t.theta))
    return out


@dataclass
class Wake:
    place: str
    named: str
    confident: bool
    scans: int
    error_m: float
    cpu_s: float


def wake(place: Place, library: Sequence[Place], seed: int) -> Wake:
    robot = SimRobot(place.world, place.start, seed=seed)
    loc = Localiser({p.name: p.smap for p in library}, seed=seed)
    c0 = time.process_time()
    loc.start_global()
    est = loc.update(scan_full_turn(robot), robot.odometry())
    scans = 1
    for _ in range(GLOBAL_MOVES):
        if not est.ambiguous:
            break
        move = loc.propose_move(est)
        if move is None:
            break
        robot.rotate(move.turn_rad)
        robot.move(move.distance_m)
        est = loc.update(scan_full_turn(robot), robot.odometry())
        scans += 1
    t = robot.true_pose
    err = math.hypot(est.x - t.x, est.y - t.y) if est.place == place.name else math.inf
    return Wake(place.name, str(est.place), not est.ambiguous, scans, err, time.process_time() - c0)


def pct(v: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q)) if v else math.nan


def write(out: Path, tracks: list[Track], wakes: list[Wake], seeds: int, wall_s: float) -> None:
    names = list(dict.fromkeys(t.place for t in tracks))
    lines = [
        "# Localisation: pose error against the simulator's truth",
        "",
        "Made by `benchmarks/bench_localise.py` (the numbers below are its output; rerun it to",
        "refresh them). Localiser: `aike_agent/localise.py` (Monte Carlo localisation with the",
        "simulated sonar's cone cast on the map; see its docstring).",
        "",
        f"Machine: {machine()}. Seeds: {seeds}; wall time {wall_s:.0f} s (a shared, loaded",
        "machine: CPU seconds are the fairer cost).",
        "",
        "Each place's map is its truth on the library's 10 cm lattice, so the error is the",
        "localiser's alone. Real-plan rooms are cropped to the room (doorways closed).",
        "",
        f"## Tracking from a known start ({LEGS} legs of 0.4 to 1.2 m, a scan after each)",
        "",
        "Error after every scan (metres; heading in degrees). Dead reckoning = the start plus",
        "the odometry (realistic drift).",
        "",
        "| place | scans | localiser median | p95 | max | heading p95 | dead reckoning median"
        " | p95 | heading p95 | CPU ms / update |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    allloc: list[float] = []
    alldr: list[float] = []
    for n in names:
        ts = [t for t in tracks if t.place == n]
        lm = [e for t in ts for e in t.loc_m]
        lr = [math.degrees(e) for t in ts for e in t.loc_rad]
        dm = [e for t in ts for e in t.dr_m]
        dr = [math.degrees(e) for t in ts for e in t.dr_rad]
        cpu = [c for t in ts for c in t.cpu_s]
        allloc += lm
        alldr += dm
        lines.append(
            f"| {n} | {len(lm)} | {pct(lm, 50):.3f} | {pct(lm, 95):.3f} | {max(lm):.3f} | "
            f"{pct(lr, 95):.1f} | {pct(dm, 50):.3f} | {pct(dm, 95):.3f} | {pct(dr, 95):.1f} | "
            f"{1000 * float(np.mean(cpu)):.0f} |"
        )
    lines.append(
        f"| **all** | {len(allloc)} | **{pct(allloc, 50):.3f}** | **{pct(allloc, 95):.3f}** | "
        f"{max(allloc):.3f} | | {pct(alldr, 50):.3f} | {pct(alldr, 95):.3f} | | |"
    )
    right = sum(1 for w in wakes if w.named == w.place and w.confident)
    wrong = sum(1 for w in wakes if w.named != w.place and w.confident)
    unsure = sum(1 for w in wakes if not w.confident)
    lines += [
        "",
        f"## Woken somewhere unknown (uniform prior over all {len(names)} places)",
        "",
        f"A scan, then up to {GLOBAL_MOVES} moves chosen by `propose_move` while ambiguous.",
        f"Confident and right: {right} of {len(wakes)}; confident and wrong: {wrong};"
        f" still ambiguous (no answer given): {unsure}.",
        "",
        "| place | seed | named | confident | scans | error m | CPU s |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, w in enumerate(wakes):
        lines.append(
            f"| {w.place} | {k % seeds} | {w.named} | {'yes' if w.confident else 'no'} | "
            f"{w.scans} | {w.error_m:.3f} | {w.cpu_s:.1f} |"
        )
    lines += [
        "",
        "## How the agent uses it",
        "",
        "The agent calls this localiser (Monte Carlo localisation) in one place:",
        "`recover` in `aike_agent/pose.py`, when a way through known places fails while",
        "exploring (`aike_agent/modes/explore.py`: most often the belief is off in the room,",
        "a known doorway not where the robot looked). It builds a `Localiser` over that one",
        "place's stored map, starts it at the believed pose with a wide prior",
        f"({RECOVER_SIGMA_M:g} m, {math.degrees(RECOVER_SIGMA_RAD):g} degrees, "
        f"{RECOVER_PARTICLES} particles), updates it",
        "with one full-turn scan, and corrects the robot's pose only when the answer is not",
        f"ambiguous and its spread is at most {RECOVER_MAX_STD_M:g} m; then it tries the way",
        "again.",
        "",
        "The rest of the agent's pose keeping is not this localiser:",
        "",
        "- **`relocalise`** (`aike_agent/pose.py`): a full-turn scan matched against the place",
        f"  map within {RELOCALISE_WINDOW_M:g} m of the belief (walls square to the axes first, "
        "then a",
        "  scan match over small heading errors); a good match corrects the dead reckoning.",
        "  Called around doorways by `aike_agent/crossing.py` and by navigation to check that",
        "  the robot is in the place it believes.",
        "- **Navigation woken somewhere unknown** (`aike_agent/modes/navigate.py`, with",
        "  `localise` in `aike_agent/pose.py`): the place around the robot is mapped and",
        "  matched against every map of the library (`shared/matching.py`, not this",
        f"  localiser's `start_global`); places within {LOCALISE_MARGIN:g} of the best fit (or",
        f"  holding {LOCALISE_SHARE:g} of its score) are look-alikes, told apart by crossing a",
        "  doorway towards the goal; it never acts on a guess.",
        "",
        "## What this does not measure",
        "",
        "- Maps made by the explorer (their walls a few cm off, unknown cells): here the map is",
        "  the truth. The beam model's noise (6 cm + 2 %) leaves room for a mapped wall's error.",
        "- Whole building runs with the agent: the pose error over an agent's exploration (where",
        "  the localiser runs only on recovery, and the scan match above does the rest) is not",
        "  measured here.",
        "- The global answer the agent acts on: the wake-up table above is this localiser's",
        "  `start_global`, which the agent does not call (it uses the library match above).",
        "- Other robots in view (the model has a short-reading term for them, untested here).",
        "",
    ]
    out.write_text("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="one seed, two places, 5 legs")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "LOCALISE.md")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    places = [Place(n, load_world(n), load_world(n).default_start or (1.0, 1.0)) for n in BUILT_IN]
    for plan in IPA_PLANS:
        p = ipa_room(plan)
        if p is not None:
            places.append(p)
    seeds, legs = args.seeds, LEGS
    if args.quick:
        places, seeds, legs = places[:2], 1, 5
    tracks, wakes = [], []
    for p in places:
        for s in range(seeds):
            tr = track(p, s, legs)
            tracks.append(tr)
            print(f"track {p.name} seed {s}: median {pct(tr.loc_m, 50):.3f} m", flush=True)
    for p in places:
        for s in range(seeds):
            wk = wake(p, places, s)
            wakes.append(wk)
            print(f"wake {p.name} seed {s}: {wk.named} confident={wk.confident}", flush=True)
    write(args.out, tracks, wakes, seeds, time.perf_counter() - t0)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
