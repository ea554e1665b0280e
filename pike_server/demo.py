"""``pike demo``: the server on SQLite and N simulated agents exploring one shared world.

Also the in-process pieces the end-to-end tests use: ``ServerThread`` (a real uvicorn on
127.0.0.1 in a thread) and ``DemoFleet`` (agents, each in its own thread, sharing one
``SharedWorld`` so they see each other).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shlex
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import uvicorn
from fastapi import FastAPI

from pike_server.cli import CliError, err, out, register_subcommand

log = logging.getLogger(__name__)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class ServerThread:
    """uvicorn serving ``app`` on ``host:port`` in a daemon thread."""

    def __init__(self, app: FastAPI, host: str = "127.0.0.1", port: int | None = None) -> None:
        self.app = app
        self.host = host
        self.port = port or free_port(host)
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> ServerThread:
        config = uvicorn.Config(
            self.app,
            host=self.host,
            port=self.port,
            log_level="warning",
            ws="websockets-sansio",
            lifespan="on",
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, daemon=True, name="pike-http")
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError(f"the server did not start on {self.url}")
            time.sleep(0.05)
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(10.0)


@dataclass
class DemoFleet:
    """Simulated agents sharing one world, run in threads against a PIKE server."""

    url: str
    fleet_key: str
    world_name: str = "office"
    count: int = 3
    speed: float | None = None
    noise: str = "realistic"
    max_steps: int | None = None  # each place's step budget (None: the explorer's automatic one)
    seed: int = 0
    stagger_s: float = 0.5
    dock: tuple[float, float] | None = None  # the first robot's start (default: the world's)
    agents: list[Any] = field(default_factory=list)
    outcomes: dict[str, str] = field(default_factory=dict)
    starts: dict[str, tuple[float, float]] = field(default_factory=dict)
    _threads: list[threading.Thread] = field(default_factory=list)

    def start(self) -> DemoFleet:
        """Register the agents and start them exploring."""
        from aike_agent.agent import FleetAgent
        from aike_agent.client import AgentSession, PikeClient
        from aike_agent.robot.shared_world import SharedWorld
        from shared.rosmap import load_world

        world = load_world(self.world_name)
        self.shared = SharedWorld(world)
        for k, start in enumerate(demo_starts(world, self.count, self.dock)):
            name = f"aike-{k + 1}"
            self.starts[name] = start
            robot = self.shared.add(name, start, noise=self.noise, seed=k + self.seed)
            robot.speed = self.speed
            client = PikeClient(self.url)
            reg = client.register(name, self.fleet_key)
            # the robots are set down together: each knows where it stands relative to the
            # first (the dock's layout), so the start place's frame is the first one's start
            first = self.frame_origin
            agent = FleetAgent(
                client,
                reg.id,
                name,
                robot,
                max_steps=self.max_steps,
                seed=k,
                start_pose=(start[0] - first[0], start[1] - first[1]),
            )
            agent.session = AgentSession(
                self.url, reg.id, reg.token, on_message=agent.on_message
            ).start()
            agent.start()
            self.agents.append(agent)
            t = threading.Thread(target=self._run, args=(agent,), daemon=True, name=name)
            self._threads.append(t)
        for k, t in enumerate(self._threads):
            t.start()
            if k == 0:
                time.sleep(self.stagger_s)  # robots are switched on one after the other
        return self

    @property
    def frame_origin(self) -> tuple[float, float]:
        """Where the start place's frame lies in the world: the first robot's start."""
        return self.starts["aike-1"]

    def _run(self, agent: Any) -> None:
        try:
            self.outcomes[agent.name] = agent.run("explore")
        except Exception as exc:  # noqa: BLE001 - one agent failing must not stop the demo
            # one line for the operator; the traceback only when debugging
            log.error("%s failed: %s: %s", agent.name, type(exc).__name__, exc)
            log.debug("%s failed", agent.name, exc_info=True)
            self.outcomes[agent.name] = f"failed: {exc}"

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for every agent to finish; False when some still run after the timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for t in self._threads:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            t.join(left)
        return not any(t.is_alive() for t in self._threads)

    def stop(self) -> None:
        """Halt every agent, wait for them, close their sessions."""
        for a in self.agents:
            a.control.set("halted")
        if not self.join(STOP_WAIT_S):
            log.warning("some agents did not stop within %.0f s of the halt", STOP_WAIT_S)
        for a in self.agents:
            a.stop()
            if a.session is not None:
                a.session.stop()
            a.client.close()


def demo_starts(
    world: Any, count: int, dock: tuple[float, float] | None = None
) -> list[tuple[float, float]]:
    """``dock`` (default: the world's start, else an open spot of it) for the first robot;
    the others stand close behind it, as robots
    dropped off together do: on the side away from the bulk of the place, so the first one
    maps the place without them in its way, and in the part it maps first, so they can then
    recognise where they are in its map.

    Where nothing is behind it (a dock in a room's corner), they stand where they do not box
    the first robot in: each spot keeps at least ``KEEP_SHARE`` of the floor around the dock
    (``WINDOW_M``) within the first robot's reach, the others' bodies in the way
    (``_Floor.kept``). Two of them beside a robot in a corner otherwise close it in with the
    walls, and its exploration ends after a step or two."""
    from scipy import ndimage

    from aike_agent.pose import START_NEAR_M

    first = dock or world.default_start or world.open_spot()
    if not world.clearance_ok(*first, DOCK_CLEAR_M):
        raise CliError(f"the dock {first[0]:g},{first[1]:g} is not {DOCK_CLEAR_M:g} m clear "
                       f"of walls in {world.name}", 2)
    res = world.resolution_m
    clear = ndimage.distance_transform_edt(~world.occupied) * res
    labels, _ = ndimage.label(clear >= 0.55)  # doorways (< 1.1 m) split places apart
    r, c = world.cell_of(*first)
    place = labels == labels[r, c]
    # standing room: clear of walls, in (or just beside) the first robot's place
    near_place = ndimage.binary_dilation(place, iterations=int(round(0.2 / res)))
    rows, cols = np.nonzero(near_place & (clear >= STAND_CLEAR_M))
    xs = world.origin[0] + (cols + 0.5) * res
    ys = world.origin[1] + (rows + 0.5) * res
    prow, pcol = np.nonzero(place)
    bulk = (
        world.origin[0] + (pcol.mean() + 0.5) * res - first[0],
        world.origin[1] + (prow.mean() + 0.5) * res - first[1],
    )
    behind = (xs - first[0]) * bulk[0] + (ys - first[1]) * bulk[1] <= 0
    dist = np.hypot(xs - first[0], ys - first[1])
    order = [k for k in np.argsort(dist - 100.0 * behind) if dist[k] <= START_NEAR_M]
    floor = _Floor(world, clear, first)
    starts = [first]
    while len(starts) < count:
        best: tuple[float, tuple[float, float]] | None = None
        for k in order:
            x, y = float(xs[k]), float(ys[k])
            if any(math.hypot(x - sx, y - sy) < STAND_APART_M for sx, sy in starts):
                continue
            kept = floor.kept(starts[1:] + [(x, y)])
            if best is None or kept > best[0]:
                best = (kept, (round(x, 2), round(y, 2)))
            if kept >= KEEP_SHARE:
                break
        if best is None:
            break  # no standing room left near the dock
        starts.append(best[1])
    return starts


class _Floor:
    """The floor around the dock that the first robot can drive on (the planner's clearance
    from walls), and how much of it it still reaches with other robots standing about."""

    def __init__(self, world: Any, clear: np.ndarray, first: tuple[float, float]) -> None:
        from aike_agent.mapping.planning import CLEARANCE_M

        res = world.resolution_m
        r, c = world.cell_of(*first)
        half = int(round(WINDOW_M / res))
        self.r0, self.c0 = max(r - half, 0), max(c - half, 0)
        win = clear[self.r0 : r + half + 1, self.c0 : c + half + 1]
        self.drivable = win >= CLEARANCE_M
        self.res, self.origin = res, world.origin
        self.rr, self.cc = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
        # where the first robot sets off from: its own floor, as far as it turns in place
        self.home = np.hypot(self.rr - (r - self.r0), self.cc - (c - self.c0)) * res <= TURN_M

    def kept(self, others: list[tuple[float, float]]) -> float:
        """The share of the floor the first robot reaches from its own (``TURN_M`` about the
        dock) with ``others`` standing, each a disc of ``SEEN_ROBOT_M`` its map walls off; the
        discs are left out of the count."""
        from scipy import ndimage

        blocked = np.zeros_like(self.drivable)
        for x, y in others:
            orow = (y - self.origin[1]) / self.res - 0.5 - self.r0
            ocol = (x - self.origin[0]) / self.res - 0.5 - self.c0
            blocked |= np.hypot(self.rr - orow, self.cc - ocol) * self.res < SEEN_ROBOT_M
        open_ = self.drivable & ~blocked
        labels, _ = ndimage.label(open_)
        starts = np.unique(labels[self.home & open_])
        reach = np.isin(labels, starts[starts > 0])
        return float(reach.sum()) / max(int(open_.sum()), 1)


#: Where the demo's robots stand: clear of walls by this, and this far apart.
STAND_CLEAR_M = 0.45
STAND_APART_M = 0.6
#: ...and keep at least this share of the floor within WINDOW_M (m) of the dock within the
#: first robot's reach.
KEEP_SHARE = 0.5
WINDOW_M = 6.0
#: The first robot's own floor at the dock: where it turns in place, its body's width.
TURN_M = 0.45
#: What another robot walls off in the first one's map, for its centre: the robot's body,
#: the planner's clearance from walls (0.3 m), and the spread of a sonar's 15-degree half
#: cone at a metre (a sonar draws its nearest echo on its axis, so a robot reads as a wall
#: wider than itself).
SEEN_ROBOT_M = 0.8
#: How long the demo waits for halted agents to release what they hold before it closes them.
STOP_WAIT_S = 30.0
#: How often the demo's main thread looks for a stop signal or the fleet's end, in seconds.
POLL_S = 0.5
#: The first robot (0.45 m across) needs this much room at the dock.
DOCK_CLEAR_M = 0.3


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", default="office", help="built-in name or map file (office)")
    p.add_argument("--start", help="the dock X,Y in the world's frame (metres): the first "
                   "robot's start, facing north; the others stand behind it")
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--speed", default="20", help="simulated seconds per second, or max")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="each place's step budget (default: a safety net growing with the "
                   "place's mapped area)")
    p.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in the data dir)")
    p.add_argument("--data-dir", help="PIKE data directory (PIKE_DATA_DIR)")


def _demo(args: argparse.Namespace) -> int:
    from pike_server.settings import Settings
    from shared.rosmap import load_world
    from shared.world import WorldError

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    if not 1 <= args.agents <= 10:
        raise CliError("--agents must be 1 to 10", 2)
    speed: float | None
    if args.speed == "max":
        speed = None
    else:
        try:
            speed = float(args.speed)
        except ValueError:
            raise CliError(f"--speed must be a number or max, got {args.speed!r}", 2) from None
        if not (speed > 0 and math.isfinite(speed)):
            raise CliError("--speed must be positive", 2)
    if args.max_steps is not None and args.max_steps < 1:
        raise CliError("--max-steps must be at least 1", 2)
    dock = _parse_dock(args.start)
    try:
        world = load_world(args.world)
    except WorldError as exc:
        raise CliError(str(exc), 2) from None
    overrides: dict[str, Any] = {}
    if args.database_url:
        overrides["database_url"] = args.database_url
    scratch: Path | None = None
    if args.data_dir:
        overrides["data_dir"] = Path(args.data_dir)
    elif not os.environ.get("PIKE_DATA_DIR") and not os.environ.get("PIKE_DATABASE_URL"):
        # a demo starts from an empty library unless told where to keep one; it is removed
        # when the demo ends (the operator is told so)
        scratch = Path(tempfile.mkdtemp(prefix="pike-demo-"))
        overrides["data_dir"] = scratch
    try:
        return _run_demo(args, speed, world, dock, Settings(**overrides), scratch)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def _parse_dock(text: str | None) -> tuple[float, float] | None:
    from aike_agent.explore_cli import UsageError, parse_xy

    if text is None:
        return None
    try:
        return parse_xy(text, "--start")
    except UsageError as exc:
        raise CliError(str(exc), 2) from None


def _run_demo(args: argparse.Namespace, speed: float | None, world: Any,
              dock: tuple[float, float] | None, settings: Any, scratch: Path | None) -> int:
    from pike_server.app import create_app

    app = create_app(settings)
    server = ServerThread(app, args.host, args.port)
    try:
        server.start()
    except (RuntimeError, OSError) as exc:
        raise CliError(f"cannot serve on {args.host}:{args.port}: {exc}") from None
    try:
        starts = demo_starts(world, args.agents, dock)
    except CliError:
        server.stop()
        raise
    # Ctrl-C and SIGTERM only set an event that the main thread polls: a signal that the
    # kernel hands to another thread (the agents', the server's) still ends the demo within
    # one poll, and no KeyboardInterrupt lands in the middle of printing or of a shutdown.
    stopping = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():  # signals reach only it
        previous = {sig: signal.signal(sig, lambda *_a: stopping.set())
                    for sig in (signal.SIGINT, signal.SIGTERM)}
    fleet = DemoFleet(server.url, fleet_key_of(settings), args.world, args.agents, speed,
                      max_steps=args.max_steps, dock=starts[0])
    try:
        fleet.start()
        for line in demo_banner(server.url, settings, args, starts[0], dock is None, scratch):
            out.print(line, markup=False, highlight=False, soft_wrap=True)
        while not stopping.is_set() and not fleet.join(POLL_S):
            pass
        if not stopping.is_set():
            out.print(f"exploration finished: {outcome_summary(fleet.outcomes)}; Ctrl-C stops "
                      "the server", markup=False, highlight=False, soft_wrap=True)
            while not stopping.wait(POLL_S):
                pass
        err.print("stopping ...")
    finally:
        fleet.stop()
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def fleet_key_of(settings: Any) -> str:
    """The fleet key the demo's agents register with."""
    from pike_server.settings import resolve_keys

    return resolve_keys(settings)[1]


def pike_command() -> str:
    """How to run ``pike`` from a shell: its name when that is on the PATH and the same
    program, else its full path (in a venv that is not activated)."""
    here = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    if here is None or here.name != "pike" or not here.exists():
        here = Path(sys.executable).with_name("pike")
    found = shutil.which("pike")
    if found and here.exists() and Path(found).resolve() == here.resolve():
        return "pike"
    return shlex.quote(str(here))


def demo_banner(url: str, settings: Any, args: argparse.Namespace, first: tuple[float, float],
                picked: bool, scratch: Path | None) -> list[str]:
    """What the demo prints: where to look and commands that work when pasted."""
    pike = pike_command()
    env = [f"PIKE_URL={shlex.quote(url)}"]
    # the operator key stays in the data directory (mode 0600); pike reads it from there
    env.append(f"PIKE_DATA_DIR={shlex.quote(str(settings.data_dir))}")
    where = "picked: the clearest spot of the largest open region" if picked else "--start"
    lines = [
        f"PIKE demo: {args.agents} agents exploring {args.world}, docked at "
        f"{first[0]:g},{first[1]:g} ({where})",
        f"  dashboard  {url}/   (operator key: in {settings.data_dir / 'keys.json'})",
        f"  API        {url}/api/v1   docs {url}/docs",
        "  in another shell:",
        f"    export {' '.join(env)}",
        f"    {pike} agents",
        f"    {pike} places",
        f"    {pike} pause --all   /   {pike} resume --all",
    ]
    if scratch is not None:
        lines.append(f"  the map library lives in {scratch} and is deleted when the demo ends "
                     "(--data-dir DIR keeps it)")
    lines.append("  Ctrl-C stops everything")
    return lines


def outcome_summary(outcomes: dict[str, str]) -> str:
    """``aike-1 done, aike-2 halted`` (in agent order)."""
    return ", ".join(f"{name} {outcome}" for name, outcome in sorted(outcomes.items())) or "-"


register_subcommand("demo", "the server and simulated agents exploring a world", _configure, _demo)
