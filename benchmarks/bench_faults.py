"""Stop latency per fault: how long after its deadline the robot stood still, measured on the
simulated robot's true motion (its pose at every advance of the simulator's clock).

Each run starts an agent exploring the ``gateway`` world and makes one fault at the first
moment, past ``--after`` seconds of simulated time, that the robot is driving (or, for the
reservation fault, holds a doorway's reservation and drives):

* ``server frozen (SIGSTOP)`` / ``server killed (SIGKILL)``: a real ``pike serve`` process on
  127.0.0.1, the agent on its websocket session and HTTP, its report thread on wall time and
  the simulator at ``--speed`` simulated seconds per wall second; deadline: the last server
  answer's message + ``link_s``;
* ``network dropped``: the app in-process, every request from then on unanswered; deadline as
  above;
* ``lease taken`` / ``reservation taken``: the server's clock jumps past the TTL and another
  agent takes the place's token (the doorway's reservation); deadline: the last confirmation
  + ``lease_s`` (``doorway_s``) - the agent hears at its next renewal and stops before it;
* ``halt`` / ``pause``: the operator's command as the session delivers it; deadline: the
  moment it took effect in the agent.

In-process runs heartbeat on the simulator's clock (every 0.5 s of simulated time, answered
before the simulation goes on), so they do not depend on this machine's speed. The agent's
clock is the simulator's in every run. Reported per fault: the worst, over the seeds, of the
time from the deadline to the last motion (negative: still before it), the distance and turn
after the deadline. Measured, not asserted; results go to docs/FAULTS.md.

    python benchmarks/bench_faults.py [--seeds 3] [--speed 2] [--out docs/FAULTS.md]
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aike_agent.agent import FleetAgent  # noqa: E402
from aike_agent.client import AgentSession, PikeClient  # noqa: E402
from aike_agent.guard import Deadlines  # noqa: E402
from pike_server.app import create_app  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared.machine import describe  # noqa: E402
from shared.rosmap import load_world  # noqa: E402
from tests.server.conftest import FakeClock, free_port  # noqa: E402
from tests.simtime import STOP_WITHIN_S, Freezable, TickingSim, travel_after  # noqa: E402

OP_KEY = "bench-faults-operator-key-0123456789abcdef"
FLEET_KEY = "bench-faults-fleet-key-0123456789abcdefg"
DEADLINES = Deadlines(link_s=2.0, doorway_s=1.5, lease_s=3.0)
BEAT_S = 0.5
TTL_S = 5.0
#: wall-clock bound on one run (a hung run is reported as such, not waited for)
RUN_LIMIT_S = 240.0


@dataclass
class Result:
    fault: str
    seed: int
    deadline: float | None  # simulated seconds
    stop_after_s: float | None  # last motion minus deadline
    dist_m: float
    turn_deg: float
    note: str = ""
    trace: list[tuple[float, Any]] = field(default_factory=list, repr=False)


def _moving(robot: TickingSim) -> bool:
    if len(robot.trace) < 2:
        return False
    (_, p), (_, q) = robot.trace[-2], robot.trace[-1]
    return (p.x, p.y) != (q.x, q.y)


def _measure(fault: str, seed: int, robot: TickingSim, deadline: float | None,
             note: str = "") -> Result:
    if deadline is None:
        return Result(fault, seed, None, None, 0.0, 0.0, note or "fault not reached")
    trace = list(robot.trace)
    dist, turn, _ = travel_after(trace, deadline)
    _, _, last = travel_after(trace, -math.inf)  # the last change of the true pose
    return Result(fault, seed, deadline, last - deadline, dist, math.degrees(turn), note)


def _wait(pred: Callable[[], bool], limit_s: float) -> bool:
    end = time.monotonic() + limit_s
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def _run_in_thread(agent: FleetAgent) -> threading.Thread:
    t = threading.Thread(target=agent.run, args=("explore",), daemon=True)
    t.start()
    return t


# --- in-process faults -------------------------------------------------------------------------
#: fault -> (kind, what the agent holds, how another agent takes one, the deadline for it)
TAKEN: dict[str, Callable[[FleetAgent, PikeClient], tuple[str, set[int], Callable[[int], object],
                                                       float]]] = {
    "lease taken": lambda a, o: ("place", a.held_leases, o.acquire_lease, DEADLINES.lease_s),
    "reservation taken": lambda a, o: (
        "gateway", a.held_reservations, o.reserve_gateway, DEADLINES.doorway_s),
}


def in_process(fault: str, seed: int, tmp: Path, at_s: float | None = None) -> Result:
    """One in-process run; the fault at the first moment in motion past 20 s, or, with
    ``at_s``, at that simulated moment (``none``: no fault, the run halted there)."""
    clock = FakeClock()
    settings = Settings(data_dir=tmp, operator_key=OP_KEY, fleet_key=FLEET_KEY, dev=True,
                        lease_ttl_s=TTL_S, reservation_ttl_s=TTL_S)
    app = create_app(settings, clock=clock)
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=seed)
    with Freezable(app) as http:
        client = PikeClient("http://testserver", http=http)
        reg = client.register("mover", FLEET_KEY)
        other = PikeClient("http://testserver", http=http)
        other.register("other", FLEET_KEY)
        agent = FleetAgent(client, reg.id, "mover", robot, clock=lambda: robot.clock_s,
                           deadlines=DEADLINES, max_steps=40, seed=seed)
        made: dict[str, float] = {}
        last = [-math.inf]

        def tick(now: float) -> None:
            if at_s is not None and not made and now >= at_s:
                if fault == "none":
                    agent.control.set("halted")
                else:
                    http.frozen = True
                made["at"] = now
            elif at_s is None and not made and now >= 20.0 and _moving(robot):
                if fault == "network dropped":
                    http.frozen = True
                    made["at"] = now
                elif fault in TAKEN:
                    kind, held, take, limit = TAKEN[fault](agent, other)
                    if held:
                        rid = min(held)
                        made["deadline"] = (agent.control.confirmed_at(kind, rid) or now) + limit
                        clock.advance(TTL_S + 0.1)  # past the TTL: another agent takes it
                        take(rid)
                        made["at"] = now
                elif fault in ("halt", "pause"):
                    state = "halted" if fault == "halt" else "paused"
                    agent.on_message({"type": "command", "command": fault, "state": state})
                    made["at"] = made["deadline"] = now
            if now - last[0] >= BEAT_S:
                last[0] = now
                agent.heartbeat()

        robot.on_tick = tick
        t = _run_in_thread(agent)
        # the run ends by itself (halt, a lost right) or is held still (no answers, pause)
        _wait(lambda: not t.is_alive() or (bool(made) and agent.control.holding is not None),
              RUN_LIMIT_S)
        agent.control.set("halted")
        http.frozen = False
        t.join(60)
        if "at" in made and "deadline" not in made:
            heard = agent.control.heard_at
            made["deadline"] = (heard if heard is not None else made["at"]) + DEADLINES.link_s
    app.state.pike.engine.dispose()
    result = _measure(fault, seed, robot, made.get("deadline"))
    result.trace = list(robot.trace)
    return result


def longest_drive(trace: list[tuple[float, Any]], after_s: float) -> tuple[float, float] | None:
    """The longest stretch past ``after_s`` in which the robot drives (its position changes
    at every sample): its start and length (None: it never drives)."""
    best: tuple[float, float] | None = None
    start = None
    for (_, p), (t, q) in zip(trace, trace[1:], strict=False):
        if t < after_s:
            continue
        if (p.x, p.y) != (q.x, q.y):
            start = t if start is None else start
            if best is None or t - start > best[1]:
                best = (start, t - start)
        else:
            start = None
    return best


#: the shortest drive the mid-drive row aims at (its deadline falls in the drive's middle)
MIN_DRIVE_S = 0.6


def deadline_mid_drive(seed: int, tmp: Path) -> Result:
    """The same run twice (in-process, on simulated time: the second repeats the first up to
    the silence, nearly always): once to find the longest drive, again with the server
    silent from just before it, so that the deadline falls in the middle of the drive.
    Whether it did is checked on the second run's trace and noted."""
    name = "network dropped, deadline mid-drive"
    for sub in ("probe", "run"):
        (tmp / sub).mkdir()
    probe = in_process("none", seed, tmp / "probe", at_s=400.0)
    drive = longest_drive(probe.trace, 20.0)
    if drive is None or drive[1] < MIN_DRIVE_S:
        return Result(name, seed, None, None, 0.0, 0.0,
                      f"no drive of {MIN_DRIVE_S:g} s found")
    start = drive[0] + drive[1] / 2 - 0.75  # so that start + 0.75 is the drive's middle
    # the last answer is to the beat at or before the silence, at most BEAT_S earlier
    silent_at = start + 0.75 - DEADLINES.link_s + BEAT_S / 2
    r = in_process("network dropped", seed, tmp / "run", at_s=silent_at)
    r.fault = name
    if r.deadline is not None:
        before = [t for t, _ in r.trace if t <= r.deadline]
        moving = travel_after([x for x in r.trace if x[0] <= r.deadline],
                              r.deadline - 0.1)[0] > 0 and bool(before)
        r.note = "driving at the deadline" if moving else "not driving at the deadline"
    return r


# --- a real server process -------------------------------------------------------------------
@contextmanager
def pike_serve(data_dir: Path, database_url: str | None = None,
               env: dict[str, str] | None = None, wrap: tuple[str, ...] = ()
               ) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """A real ``pike serve`` on 127.0.0.1 (on ``database_url``, default the SQLite file in
    ``data_dir``; ``env`` added to its environment; its command line after ``wrap``, such
    as ``faketime +30s``)."""
    port = free_port()
    full = {**os.environ, "PIKE_DATA_DIR": str(data_dir), "PIKE_OPERATOR_KEY": OP_KEY,
            "PIKE_FLEET_KEY": FLEET_KEY, **(env or {})}
    script = Path(sys.executable).parent / "pike"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "pike_server.cli"]
    db = ["--database-url", database_url] if database_url else []
    proc = subprocess.Popen([*wrap, *cmd, "serve", *db, "--port", str(port),
                             "--log-level", "warning"],
                            env=full, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        ok = _wait(lambda: _healthy(url) or proc.poll() is not None, 300)
        if not ok or proc.poll() is not None:
            raise RuntimeError("pike serve did not start")
        yield url, proc
    finally:
        with _quiet():
            os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
        proc.wait(10)


@contextmanager
def _quiet() -> Iterator[None]:
    try:
        yield
    except OSError:
        pass


def _healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/healthz", timeout=1).status_code == 200
    except httpx.TransportError:
        return False


def real_server(fault: str, seed: int, tmp: Path, speed: float) -> Result:
    world = load_world("gateway")
    robot = TickingSim(world, world.default_start, seed=seed)
    robot.speed = speed
    with pike_serve(tmp) as (url, proc):
        client = PikeClient(url, timeout=httpx.Timeout(2.0, connect=1.0))
        reg = client.register("mover", FLEET_KEY)
        agent = FleetAgent(client, reg.id, "mover", robot, clock=lambda: robot.clock_s,
                           deadlines=DEADLINES, state_period_s=BEAT_S / speed, max_steps=40,
                           seed=seed)
        agent.session = AgentSession(url, reg.id, reg.token, on_message=agent.on_message,
                                     open_timeout_s=1.0).start()
        made: dict[str, float] = {}

        def tick(now: float) -> None:
            if not made and now >= 20.0 and _moving(robot):
                os.kill(proc.pid, signal.SIGSTOP if "SIGSTOP" in fault else signal.SIGKILL)
                made["at"] = now

        robot.on_tick = tick
        agent.start()
        t = _run_in_thread(agent)
        _wait(lambda: not t.is_alive() or (bool(made) and agent.control.holding is not None),
              RUN_LIMIT_S)
        agent.control.set("halted")
        t.join(60)
        agent.stop()
        agent.session.stop()
        client.close()
        heard = agent.control.heard_at
        deadline = None if "at" not in made or heard is None else heard + DEADLINES.link_s
    return _measure(fault, seed, robot, deadline)


FAULTS_IN_PROCESS = ("network dropped", "network dropped, deadline mid-drive", "lease taken",
                     "reservation taken", "halt", "pause")
FAULTS_REAL = ("server frozen (SIGSTOP)", "server killed (SIGKILL)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--speed", type=float, default=2.0,
                    help="simulated seconds per wall second with a real server")
    ap.add_argument("--out", default="docs/FAULTS.md")
    ap.add_argument("--only", help="run only the faults whose name contains this")
    ap.add_argument("--skew-rounds", type=int, default=40,
                    help="rounds of the two-server race with one 30 s ahead (0: skip it)")
    args = ap.parse_args()
    results: list[Result] = []
    started = time.monotonic()
    for fault in (*FAULTS_REAL, *FAULTS_IN_PROCESS):
        if args.only and args.only not in fault:
            continue
        for seed in range(1, args.seeds + 1):
            with tempfile.TemporaryDirectory() as d:
                try:
                    if fault in FAULTS_REAL:
                        r = real_server(fault, seed, Path(d), args.speed)
                    elif "mid-drive" in fault:
                        r = deadline_mid_drive(seed, Path(d))
                    else:
                        r = in_process(fault, seed, Path(d))
                except RuntimeError as exc:  # the server did not start: say so, go on
                    r = Result(fault, seed, None, None, 0.0, 0.0, str(exc))
            results.append(r)
            print(r, flush=True)  # noqa: T201 - benchmark progress
    skew = []
    if args.skew_rounds > 0:
        from bench_faults_skew import run as skew_run

        skew = [skew_run("database", args.skew_rounds),
                skew_run("process", max(1, args.skew_rounds // 4), lapse_rounds=0)]
        print(skew, flush=True)  # noqa: T201 - benchmark progress
    from bench_hostile_map import cases

    hostile = cases()
    print(hostile, flush=True)  # noqa: T201 - benchmark progress
    write(results, skew, hostile, args, time.monotonic() - started)


def must_show(results: list[Result], skew: list[Any], hostile: list[dict[str, Any]]
              ) -> list[str]:
    """The issue's three must-show numbers in one table."""
    from bench_faults_skew import SKEW_S
    from bench_hostile_map import GOAL_MB, GOAL_S, within_goals

    got = [r for r in results if r.stop_after_s is not None]
    faults = sorted({r.fault for r in got})
    lines = ["| must show | measured | goal | met |", "|---|---|---|---|"]
    if got:
        worst = max(r.stop_after_s for r in got if r.stop_after_s is not None)
        ok = worst <= STOP_WITHIN_S
        lines.append(f"| stop latency per fault (worst of {len(faults)} faults, {len(got)} "
                     f"runs) | {worst:+.3f} s after its deadline | at most {STOP_WITHIN_S} s "
                     f"after, each | {'yes' if ok else 'NO'} |")
    right = [x for x in skew if x.clock_source == "database"]
    if right:
        x = right[0]
        ok = x.double_holders == 0 and all(h >= 0 for h in x.handout_after_s)
        lines.append(f"| double holders, one of two servers on one Postgres {SKEW_S} s ahead "
                     f"({x.skew_by}) | {x.double_holders} in {x.claims} claims | 0 | "
                     f"{'yes' if ok else 'NO'} |")
    if hostile:
        slow = max(hostile, key=lambda r: r["all_s"])
        big = max(hostile, key=lambda r: r["peak_mb"])
        ok = all(within_goals(r) for r in hostile)
        lines.append(f"| hostile upload: GET /map (merge and three renderings), worst case | "
                     f"{slow['all_s']:.3f} s ({slow['case']}), {big['peak_mb']:.1f} MB "
                     f"({big['case']}) | under {GOAL_S:g} s, under {GOAL_MB:g} MB | "
                     f"{'yes' if ok else 'NO'} |")
    return lines


def write(results: list[Result], skew: list[Any], hostile: list[dict[str, Any]],
          args: argparse.Namespace, wall_s: float) -> None:
    from bench_faults_skew import LEASE_TTL_S, RESERVATION_TTL_S
    from bench_faults_skew import table as skew_table
    from bench_hostile_map import table as hostile_table

    cmd = (f"python benchmarks/bench_faults.py --seeds {args.seeds} --speed {args.speed:g} "
           f"--skew-rounds {args.skew_rounds}")
    lines = [
        "# Faults: stop latency, a skewed clock, hostile uploads",
        "",
        *must_show(results, skew, hostile),
        "",
        "## Stop latency per fault",
        "",
        "How long after its deadline the simulated robot's true pose last changed, per fault,",
        f"the worst of {args.seeds} seeds (negative: it stood still before the deadline). The",
        f"requirement: at most {STOP_WITHIN_S} s after the deadline. Deadlines: link "
        f"{DEADLINES.link_s:g} s, doorway {DEADLINES.doorway_s:g} s, token "
        f"{DEADLINES.lease_s:g} s (simulated time; `aike run --link-deadline` etc.).",
        "",
        "| fault | deadline after | runs | stopped after the deadline (s, worst) | "
        "travel after it (m, worst) | turn after it (deg, worst) | within 0.5 s |",
        "|---|---|---|---|---|---|---|",
    ]
    basis = {
        "server frozen (SIGSTOP)": "last answer + link",
        "server killed (SIGKILL)": "last answer + link",
        "network dropped": "last answer + link",
        "network dropped, deadline mid-drive": "last answer + link",
        "lease taken": "last renewal + token",
        "reservation taken": "last renewal + doorway",
        "halt": "the command",
        "pause": "the command",
    }
    for fault in (*FAULTS_REAL, *FAULTS_IN_PROCESS):
        rows = [r for r in results if r.fault == fault]
        got = [r for r in rows if r.stop_after_s is not None]
        if not rows:
            continue
        if not got:
            lines.append(f"| {fault} | {basis[fault]} | 0 of {len(rows)} reached the fault "
                         f"| - | - | - | - |")
            continue
        worst = max(r.stop_after_s for r in got if r.stop_after_s is not None)
        ok = all((r.stop_after_s or 0.0) <= STOP_WITHIN_S for r in got)
        lines.append(
            f"| {fault} | {basis[fault]} | {len(got)} of {len(rows)} | {worst:+.3f} | "
            f"{max(r.dist_m for r in got):.3f} | {max(r.turn_deg for r in got):.1f} | "
            f"{'yes' if ok else 'NO'} |")
    notes = [f"{r.fault}, seed {r.seed}: {r.note}" for r in results if r.note]
    if notes:
        lines += ["", "Notes: " + "; ".join(notes) + "."]
    lines += [
        "",
        "In the rows above the fault comes at a moment of driving, so the deadline falls some",
        "seconds later, often while the robot senses between moves: the guard then refuses",
        "its next motion. The mid-drive row times the silence so that the deadline falls in",
        "the middle of a drive: there the simulator's per-centimetre check stops it.",
        "",
    ]
    if skew:
        lines += [
            "## A server whose clock is 30 s ahead",
            "",
            "Two real `pike serve` processes on one fresh Postgres database; the second's clock",
            f"30 s ahead. Token {LEASE_TTL_S:g} s, reservation {RESERVATION_TTL_S:g} s: the "
            "skew is past both. Each round one agent takes",
            "a place's token and a doorway's reservation through the server whose clock is",
            "right, then the other agents claim both at once through the one ahead",
            "(`benchmarks/bench_faults_skew.py`). The control judges by each process's clock.",
            "",
            *skew_table(skew),
            "",
        ]
    lines += [
        "## Hostile uploads: the building map",
        "",
        "From `benchmarks/bench_hostile_map.py` (cases in its docstring; docs/HOSTILE_MAP.md),",
        "medians of 5 fresh merges; memory the peak traced allocation of one more.",
        "",
        *hostile_table(hostile),
        "",
        f"Measured by `{cmd}` on: {describe()}, "
        f"{datetime.now(UTC):%Y-%m-%d}; {wall_s / 60:.1f} min in all; load average "
        f"{os.getloadavg()[0]:.1f} when it ended.",
        "",
    ]
    Path(args.out).write_text("\n".join(lines))


if __name__ == "__main__":
    main()
