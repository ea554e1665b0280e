"""``aike pioneer-sim`` (an emulated Pioneer on TCP / a pty) and ``aike pioneer probe``."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from types import FrameType
from typing import Any

from aike_agent.errors import UsageError


def register(sub: Any) -> None:  # argparse's _SubParsersAction is private
    """Add the Pioneer subcommands to the ``aike`` parser."""
    from aike_agent.robot.pioneer.protocol import TABLES

    s = sub.add_parser(
        "pioneer-sim",
        help="serve an emulated Pioneer (the robot's side of the serial protocol)",
        description="A simulated Pioneer that speaks PSOS/P2OS over TCP (and a pty), so "
        "`aike explore --robot pioneer:socket://127.0.0.1:8101` runs the real driver.",
    )
    s.add_argument("--world", required=True, help="built-in name or a .yaml/.pgm/.png map")
    s.add_argument("--start", help="true start X,Y in the world's frame (metres); faces north")
    s.add_argument("--resolution", type=float, default=None, help="metres per pixel of an image")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8101, help="TCP port (0: any free one)")
    s.add_argument("--no-tcp", action="store_true", help="serve only the pty")
    s.add_argument("--pty", action="store_true", help="also serve a pseudo-terminal")
    s.add_argument("--model", default="pion1m", choices=sorted(TABLES), help="SYNC2 subclass")
    s.add_argument(
        "--flavour", default="psos", choices=["psos", "mobilesim", "amrisim"],
        help="psos: a real Pioneer 1's firmware; mobilesim: MobileSim; amrisim: AMRISim as "
        "recorded (latency, ray sonar, 3500 mm no echo, CLOSE ends the link)",
    )
    s.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per second")
    s.add_argument(
        "--sip-interval", type=float, default=None, metavar="S",
        help="wall seconds between SIPs (amrisim: 0.1, each SIP covering 0.1 x time scale "
        "simulated seconds, as AMRISim does; others: 0.1 / time scale)",
    )
    s.add_argument("--noise", default="realistic", choices=["realistic", "none"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--watchdog", type=float, default=2.0, help="seconds without a command")
    f = s.add_argument_group("fault injection")
    f.add_argument("--drop-bytes", type=float, default=0.0, metavar="P",
                   help="lose each sent byte with probability P")
    f.add_argument("--corrupt-checksums", type=float, default=0.0, metavar="P",
                   help="send each SIP with a bad checksum with probability P")
    f.add_argument("--garbage", type=float, default=0.0, metavar="P",
                   help="send random bytes before a SIP with probability P")
    f.add_argument("--stall-after", type=float, default=None, metavar="S",
                   help="block the wheels after S simulated seconds")
    f.add_argument("--mute-after", type=float, default=None, metavar="S",
                   help="stop answering after S simulated seconds")
    f.add_argument("--disconnect-after", type=float, default=None, metavar="S",
                   help="drop the link after S simulated seconds")
    s.set_defaults(func=cmd_pioneer_sim)

    pio = sub.add_parser("pioneer", help="tools for a Pioneer on a serial port or TCP")
    psub = pio.add_subparsers(dest="pioneer_command", required=True)
    pr = psub.add_parser(
        "probe", help="connect and print the robot's identity, battery, pose and sonars"
    )
    pr.add_argument("device", metavar="DEVICE_OR_URL",
                    help="/dev/ttyUSB0, socket://HOST:PORT (MobileSim, aike pioneer-sim), ...")
    pr.add_argument("--cycles", type=int, default=5, help="sonar cycles to print (default 5)")
    pr.add_argument("--baud", type=int, default=9600)
    pr.add_argument("--json", action="store_true", help="print one JSON object instead")
    pr.set_defaults(func=cmd_pioneer_probe)


def _fraction(value: float, flag: str) -> float:
    if not 0.0 <= value <= 1.0:
        raise UsageError(f"{flag} must be a probability between 0 and 1, got {value}")
    return value


def _sigterm_as_interrupt() -> None:
    """Let SIGTERM unwind like Ctrl-C, so ``finally`` blocks stop and close the robot."""

    def handler(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


def cmd_pioneer_sim(args: argparse.Namespace) -> int:
    """Serve an emulated Pioneer until Ctrl-C, SIGTERM or SIM_EXIT."""
    from aike_agent.explore_cli import parse_start
    from aike_agent.robot.pioneer.emulator import Faults, PioneerEmulator
    from aike_agent.robot.sim import SimRobot
    from shared.rosmap import load_world
    from shared.world import WorldError

    if not (args.time_scale > 0 and math.isfinite(args.time_scale)):
        raise UsageError(f"--time-scale must be a positive number, got {args.time_scale}")
    if args.sip_interval is not None and not (
        args.sip_interval > 0 and math.isfinite(args.sip_interval)
    ):
        raise UsageError(f"--sip-interval must be a positive number, got {args.sip_interval}")
    if args.no_tcp and not args.pty:
        raise UsageError("--no-tcp needs --pty: there would be nothing to serve")
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be 0..65535, got {args.port}")
    faults = Faults(
        drop_byte_p=_fraction(args.drop_bytes, "--drop-bytes"),
        corrupt_p=_fraction(args.corrupt_checksums, "--corrupt-checksums"),
        garbage_p=_fraction(args.garbage, "--garbage"),
    )
    start = parse_start(args.start)
    try:
        world = load_world(args.world, args.resolution)
        sim = SimRobot(world, start, noise=args.noise, seed=args.seed)
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    emu = PioneerEmulator(
        sim, model=args.model, flavour=args.flavour, time_scale=args.time_scale,
        watchdog_s=args.watchdog, faults=faults, seed=args.seed, sip_wall_s=args.sip_interval,
    )
    try:
        emu.start(port=None if args.no_tcp else args.port, host=args.host, pty=args.pty)
    except OSError as exc:
        why = exc.strerror or exc
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {why}") from None
    timers = _fault_timers(args, emu)
    _sigterm_as_interrupt()
    out = sys.stdout
    p = sim.true_pose
    out.write(
        f"aike pioneer-sim: a {args.model} ({args.flavour}) in {world.name} at "
        f"({p.x:.2f}, {p.y:.2f}), time x{args.time_scale:g}, a SIP every "
        f"{emu.sip_wall_s * 1000:g} ms covering {emu.sip_period_s * 1000:g} ms\n"
    )
    if emu.tcp_port is not None:
        out.write(f"listening {emu.url}\n")
    if emu.pty_path is not None:
        out.write(f"pty {emu.pty_path}\n")
    out.flush()
    try:
        while not emu.exit_requested.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for t in timers:
            t.cancel()
        emu.stop()
    return 0


def _fault_timers(args: argparse.Namespace, emu: Any) -> list[threading.Timer]:
    actions = [
        (args.stall_after, lambda: setattr(emu.faults, "stall", True)),
        (args.mute_after, lambda: setattr(emu.faults, "mute", True)),
        (args.disconnect_after, emu.disconnect),
    ]
    timers = []
    for after, action in actions:
        if after is None:
            continue
        if after < 0:
            raise UsageError("fault times must be at least 0 seconds")
        t = threading.Timer(after / args.time_scale, action)
        t.daemon = True
        t.start()
        timers.append(t)
    return timers


def cmd_pioneer_probe(args: argparse.Namespace) -> int:
    """Connect, print identity, battery, pose and a few sonar cycles, then STOP and CLOSE."""
    from rich.console import Console
    from rich.table import Table

    from aike_agent.robot.base import RobotError
    from aike_agent.robot.pioneer import PioneerConfig, PioneerRobot

    if not 1 <= args.cycles <= 1000:
        raise UsageError(f"--cycles must be 1..1000, got {args.cycles}")
    _sigterm_as_interrupt()
    try:
        robot = PioneerRobot.connect(args.device, PioneerConfig(baudrate=args.baud))
    except RobotError as exc:
        sys.stderr.write(f"aike pioneer probe: {exc}\n")
        return 1
    cycles: list[dict[str, Any]] = []
    try:
        with robot:
            info = robot.info
            for k in range(args.cycles):
                readings = robot.sense()
                pose = robot.odometry()
                cycles.append({
                    "cycle": k + 1,
                    "time_s": round(robot.clock_s, 2),
                    "x": round(pose.x, 3), "y": round(pose.y, 3),
                    "theta_deg": round(math.degrees(pose.theta), 1),
                    "stalled": robot.stalled,
                    "sonar_m": [None if r.range_m is None else round(r.range_m, 3)
                                for r in readings],
                })
            stats = robot.stats
            battery = robot.battery_v
    except RobotError as exc:
        sys.stderr.write(f"aike pioneer probe: {exc}\n")
        return 1
    summary = {
        "device": args.device, "name": info.name, "class": info.robot_class,
        "subclass": info.subclass, "units": robot.table.name, "mobilesim": robot.mobilesim,
        "simulator": robot.simulator, "no_echo_mm": robot.no_echo_mm,
        "battery_v": battery, "cycles": cycles, "stats": stats,
    }
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
        return 0
    c = Console()
    c.print(
        f"[bold]{info.name}[/] class [cyan]{info.robot_class}[/] subclass "
        f"[cyan]{info.subclass}[/] ({robot.table.name} units"
        f"{', ' + robot.simulator if robot.simulator else ''}) on {args.device}"
    )
    c.print(f"battery {battery:.1f} V" if battery is not None else "battery unknown")
    poses = Table(title="odometry")
    for col in ("cycle", "t s", "x m", "y m", "θ °", "stalled"):
        poses.add_column(col, justify="right")
    for row in cycles:
        poses.add_row(
            str(row["cycle"]), f"{row['time_s']:.1f}", f"{row['x']:.3f}", f"{row['y']:.3f}",
            f"{row['theta_deg']:.1f}", "yes" if row["stalled"] else "",
        )
    c.print(poses)
    sonars = Table(title="sonar ranges, m (- no echo)")
    sonars.add_column("sonar", justify="right")
    sonars.add_column("aim °", justify="right")
    for row in cycles:
        sonars.add_column(f"#{row['cycle']}", justify="right")
    for i, spec in enumerate(robot.sonars):
        ranges = [row["sonar_m"][i] for row in cycles]
        sonars.add_row(
            str(spec.index), f"{math.degrees(spec.heading_rad):.0f}",
            *("-" if r is None else f"{r:.2f}" for r in ranges),
        )
    c.print(sonars)
    c.print(
        f"{stats['sips']} SIPs, {stats['bad_checksum']} bad checksums, "
        f"{stats['bad_count']} impossible counts, {stats['garbage_bytes']} garbage bytes"
    )
    return 0


__all__ = ["register"]
