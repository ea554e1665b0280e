"""``aike run``: an AIKE agent on the network, driving a simulated or a real Pioneer.

It runs ``--mode``, then every order the operator gives (``pike order NAME ...``), each taken
up without a restart. It exits when a mode ends (done, failed) or on halt, unless ``--stay``:
then it waits for the next order, holding nothing and not moving (a halted agent too: an
order lifts the halt). SIGTERM and Ctrl-C stop the robot and end it at once.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from aike_agent.errors import UsageError
from aike_agent.explore_cli import parse_xy
from aike_agent.guard import Deadlines

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    """Add ``run`` to the ``aike`` parser."""
    p = sub.add_parser("run", help="run an agent against a PIKE server")
    p.add_argument("--server", required=True, help="PIKE URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--name", required=True, help="this agent's name in the fleet")
    p.add_argument("--fleet-key", help="registration key (or PIKE_FLEET_KEY); first start only")
    p.add_argument("--robot", required=True, help="sim:WORLD[@X,Y] or pioneer:DEVICE_OR_URL")
    p.add_argument("--mode", required=True, choices=["explore", "navigate", "refine"])
    p.add_argument("--goal", help="the place to navigate to or refine")
    p.add_argument("--speed", default="max", help="simulated seconds per second, or max")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="each place's step budget (default: a safety net growing with the "
                   "place's mapped area)")
    p.add_argument("--noise", default="realistic", choices=["realistic", "none"])
    p.add_argument("--state-dir", help="where the agent keeps its token (AIKE_STATE_DIR)")
    p.add_argument("--stay", action="store_true",
                   help="after a mode ends (or a halt), wait for the operator's next order")
    defaults = Deadlines()
    for flag, attr, what in (
        ("--link-deadline", "link_s", "any server answer"),
        ("--doorway-deadline", "doorway_s", "a held gateway reservation's renewal"),
        ("--lease-deadline", "lease_s", "a held refinement token's renewal"),
    ):
        p.add_argument(flag, type=float, default=getattr(defaults, attr), metavar="S",
                       help=f"the robot stops when {what} is older than S seconds "
                       f"(default {getattr(defaults, attr):g})")
    p.add_argument(
        "--start-pose",
        metavar="X,Y",
        help="where the robot stands in the start place's frame, facing north (robots set "
        "down at a dock of known layout); without it, a robot that finds the start place "
        "mapped localises in it by matching",
    )
    p.set_defaults(func=cmd_run)


def state_dir(arg: str | None) -> Path:
    """The agent's state directory."""
    if arg:
        return Path(arg)
    if os.environ.get("AIKE_STATE_DIR"):
        return Path(os.environ["AIKE_STATE_DIR"])
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "aike"


def credentials(
    client: Any, server: str, name: str, fleet_key: str | None, directory: Path
) -> tuple[int, str]:
    """The agent's id and token: kept from an earlier start, or registered now (and kept,
    mode 0600)."""
    from shared.errors import NameTaken

    path = directory / f"{name}.json"
    if path.exists():
        try:
            saved = json.loads(path.read_text())
            if saved.get("server") == server and saved.get("name") == name:
                return int(saved["id"]), str(saved["token"])
        except (ValueError, KeyError, OSError) as exc:
            raise UsageError(f"{path}: unreadable agent credentials ({exc})") from None
    if not fleet_key:
        raise UsageError("first start: give --fleet-key or set PIKE_FLEET_KEY to register")
    try:
        reg = client.register(name, fleet_key)
    except NameTaken:
        raise UsageError(
            f"an agent named {name!r} is registered already; run with the state directory "
            f"that holds its token, or choose another name"
        ) from None
    directory.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump({"server": server, "name": name, "id": reg.id, "token": reg.token}, f)
    tmp.replace(path)
    return reg.id, reg.token


def parse_sim_robot(spec: str) -> tuple[str, tuple[float, float] | None]:
    """``WORLD[@X,Y]``."""
    world, _, at = spec.partition("@")
    if not world:
        raise UsageError("--robot sim: needs a world, e.g. sim:office@1,0.8")
    if not at:
        return world, None
    return world, parse_xy(at, f"--robot sim:{spec}: the start")


def cmd_run(args: argparse.Namespace) -> int:
    """Register (first start), open the session, run the mode, release everything on exit."""
    from aike_agent.agent import FleetAgent
    from aike_agent.client import AgentSession, PikeClient
    from aike_agent.robot.base import Robot
    from shared.errors import PikeError
    from shared.rosmap import load_world
    from shared.world import WorldError

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if args.max_steps is not None and args.max_steps < 1:
        raise UsageError("--max-steps must be at least 1")
    start_pose = parse_xy(args.start_pose, "--start-pose") if args.start_pose else None
    robot: Robot
    if args.robot.startswith("sim:"):
        from aike_agent.robot.sim import SimRobot

        name, start = parse_sim_robot(args.robot[4:])
        try:
            world = load_world(name)
            if start is None and world.default_start is None:
                start = world.open_spot()
                log.info("%s names no start: the robot starts at %.2f,%.2f (give @X,Y to "
                         "choose)", name, *start)
            if start is not None and not world.clearance_ok(*start, 0.2):
                raise UsageError(f"start {start[0]:g},{start[1]:g} is in or against a wall "
                                 f"of {name}")
            robot = SimRobot(world, start, noise=args.noise, seed=args.seed)
        except WorldError as exc:
            raise UsageError(str(exc)) from None
        if args.speed != "max":
            try:
                robot.speed = float(args.speed)
            except ValueError:
                raise UsageError(f"--speed must be a number or max, got {args.speed!r}") from None
    elif args.robot.startswith("pioneer:"):
        from aike_agent.robot.pioneer import PioneerRobot

        try:
            robot = PioneerRobot.connect(args.robot.split(":", 1)[1])
        except Exception as exc:  # noqa: BLE001 - a connection failure is one line
            raise UsageError(f"cannot connect to the Pioneer: {exc}") from None
    else:
        raise UsageError("--robot must be sim:WORLD[@X,Y] or pioneer:DEVICE_OR_URL")

    client = PikeClient(args.server)
    fleet_key = args.fleet_key or os.environ.get("PIKE_FLEET_KEY")
    try:
        agent_id, token = credentials(
            client, args.server, args.name, fleet_key, state_dir(args.state_dir)
        )
    except PikeError as exc:
        raise UsageError(f"cannot register with {args.server}: {exc}") from None
    client.token = token
    try:
        deadlines = Deadlines(args.link_deadline, args.doorway_deadline, args.lease_deadline)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    try:
        # orders given before this start are not taken up: the command line is the job
        order_seen = int(client.agent(agent_id).get("order_version") or 0)
    except PikeError as exc:
        raise UsageError(f"cannot reach {args.server}: {exc}") from None
    agent = FleetAgent(
        client, agent_id, args.name, robot, seed=args.seed, start_pose=start_pose,
        deadlines=deadlines, order_seen=order_seen, max_steps=args.max_steps,
    )
    session = AgentSession(args.server, agent_id, token, on_message=agent.on_message)
    agent.session = session
    exiting = threading.Event()

    def _terminate(*_a: object) -> None:
        exiting.set()
        agent.control.set("halted")
        robot.stop()

    signal.signal(signal.SIGTERM, _terminate)
    session.start()
    agent.start()
    try:
        outcome = agent.serve(args.mode, args.goal, stay=args.stay, should_exit=exiting.is_set)
    except KeyboardInterrupt:
        _terminate()
        outcome = "interrupted"
    except (PikeError, ValueError) as exc:
        outcome = f"failed: {exc}"
    finally:
        agent.stop()
        agent.release_all()
        session.stop()
        robot.close()
        client.close()
    sys.stderr.write(f"aike run: {args.name}: {outcome}\n")
    return 0 if outcome in ("done", "halted") else 1
