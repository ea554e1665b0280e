"""``aike explore`` (DESIGN.md contract) and ``aike bench``: offline exploration of one place."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from aike_agent.errors import UsageError
from aike_agent.strategies import STRATEGIES


def register(sub: Any) -> None:
    """Add ``explore`` and ``bench`` to the ``aike`` parser."""
    p = sub.add_parser("explore", help="explore one place offline and write its map")
    p.add_argument(
        "--world", help="built-in name (gateway, l-place, complex, office) or a .yaml/.pgm/.png"
    )
    p.add_argument("--start", help="true start X,Y in the world's frame (metres); faces north")
    p.add_argument("--strategy", default="paper", help=f"one of {', '.join(STRATEGIES)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", default="realistic", choices=["realistic", "none"])
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="step budget (default: a safety net growing with the place's mapped area)",
    )
    p.add_argument(
        "--resolution",
        type=float,
        default=None,
        help="metres per pixel of a .pgm/.png world (0.05)",
    )
    p.add_argument("--out", default="out", help="output directory (default ./out)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--robot", default="sim", help="sim, or pioneer:DEVICE_OR_URL")
    p.set_defaults(func=cmd_explore)

    b = sub.add_parser("bench", help="reproduce the paper's experiments")
    b.add_argument("suite", choices=["paper"])
    b.add_argument("--out", default="docs", help="where RESULTS.md and the plots go")
    b.add_argument("--seeds", type=int, default=3)
    b.add_argument("--quick", action="store_true", help="one seed and start per place")
    b.set_defaults(func=cmd_bench)


def parse_xy(text: str, what: str) -> tuple[float, float]:
    """``X,Y`` in metres (``what`` names the option in the error)."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{what}: give X,Y in metres, not {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"{what}: give X,Y in metres, not {text!r}")
    return x, y


def parse_start(text: str | None) -> tuple[float, float] | None:
    """``--start X,Y`` in metres, or None."""
    return None if text is None else parse_xy(text, "--start")


def cmd_explore(args: argparse.Namespace) -> int:
    """Run one exploration and write map.pgm/.yaml/.png, acquisition.png and trace.json."""
    from aike_agent.mapping.cleanup import centroid
    from aike_agent.robot.base import RobotError
    from aike_agent.trial import run_trial
    from shared.render import render_acquisition_png, render_map_png
    from shared.rosmap import load_world, write_ros_map
    from shared.world import World, WorldError

    if args.strategy not in STRATEGIES:
        raise UsageError(f"unknown strategy {args.strategy!r}; choose from {', '.join(STRATEGIES)}")
    if args.max_steps is not None and args.max_steps < 0:
        raise UsageError("--max-steps must be at least 0")
    if args.resolution is not None and not (args.resolution > 0 and math.isfinite(args.resolution)):
        raise UsageError(f"--resolution must be a positive number of metres, got {args.resolution}")
    start = parse_start(args.start)
    world: World | None = None
    try:
        if args.world is not None:
            world = load_world(args.world, args.resolution)
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    robot = None
    if args.robot == "sim":
        if world is None:
            raise UsageError("--world is required with --robot sim")
        if start is None:
            start = world.default_start
        if start is None:
            start = world.open_spot()
            sys.stderr.write(f"aike explore: {args.world} names no start; starting at "
                             f"{start[0]:g},{start[1]:g} (give --start X,Y to choose)\n")
        if not world.is_free(*start):
            raise UsageError(f"start ({start[0]:g}, {start[1]:g}) is inside a wall or off the map")
    elif args.robot.startswith("pioneer:"):
        from aike_agent.robot.pioneer import PioneerRobot

        url = args.robot.split(":", 1)[1]
        if not url:
            raise UsageError("--robot pioneer: needs a device or URL, e.g. pioneer:/dev/ttyUSB0")
        try:
            robot = PioneerRobot.connect(url)
        except Exception as exc:  # noqa: BLE001 - any connection failure is one line for the user
            raise UsageError(f"cannot connect to the Pioneer at {url}: {exc}") from None
        if world is not None and start is None:
            start = world.default_start
    else:
        raise UsageError(f"--robot must be sim or pioneer:DEVICE_OR_URL, got {args.robot!r}")

    progress = _progress(args)
    try:
        trial = run_trial(
            world,
            start,
            args.strategy,
            args.seed,
            args.noise,
            args.max_steps,
            robot=robot,
            on_step=progress.step if progress else None,
        )
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    except RobotError as exc:
        sys.stderr.write(f"aike explore: robot fault: {exc} (the robot was stopped)\n")
        return 1
    finally:
        if progress:
            progress.close()
        if robot is not None:
            robot.close()
    res = trial.result
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        cx, cy = centroid(res.grid)
        write_ros_map(res.grid, out, "map", extra={"centroid": [round(cx, 3), round(cy, 3)]})
        gws = [g.as_dict() | {"horizontal": g.horizontal} for g in res.gateways]
        render_map_png(
            res.grid, out / "map.png", path_xy=res.path, gateways=gws, start_xy=(0.0, 0.0)
        )
        series = [
            (r.step, r.accuracy if r.accuracy is not None else r.coverage or 0.0) for r in res.trace
        ]
        render_acquisition_png(
            {args.strategy: series},
            out / "acquisition.png",
            title=f"{args.world or args.robot}: accuracy against steps",
        )
        (out / "trace.json").write_text(json.dumps([r.__dict__ for r in res.trace], indent=1))
    except OSError as exc:
        raise UsageError(f"cannot write to {out}: {exc}") from None
    summary = {
        "world": args.world,
        "strategy": args.strategy,
        "seed": args.seed,
        # the simulator's noise model; a Pioneer (or its emulator) brings its own
        "noise": args.noise if args.robot == "sim" else None,
        "start": list(start) if start else None,
        "steps": res.steps,
        "distance_m": round(res.distance_m, 3),
        "sim_time_s": round(res.sim_time_s, 1),
        "wall_time_s": round(trial.wall_time_s, 3),
        "accuracy": None if trial.accuracy is None else round(trial.accuracy, 4),
        "coverage": None if trial.coverage is None else round(trial.coverage, 4),
        "gateways": [
            {k: v for k, v in g.as_dict().items() if k != "axis"} for g in res.gateways
        ],
        "stop_reason": res.stop_reason,
        "out": str(out),
    }
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        from rich.console import Console

        c = Console()
        acc = "n/a" if trial.accuracy is None else f"{trial.accuracy:.3f}"
        c.print(
            f"[bold]{args.world}[/] {args.strategy}: {res.steps} steps, {res.distance_m:.1f} m, "
            f"simulated {res.sim_time_s / 60:.1f} min, accuracy {acc}, "
            f"{len(res.gateways)} gateway(s)"
        )
        c.print(
            f"maps and pictures in [cyan]{out}/[/] "
            "(map.yaml, map.pgm, map.png, acquisition.png, trace.json)"
        )
    return 0


class _Progress:
    """A progress line on a terminal only: step of the budget, accuracy when the world is
    known, simulated time, the last move."""

    def __init__(self, total: int | None) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self._p = Progress(
            TextColumn("exploring"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            transient=True,
        )
        self._task = self._p.add_task("explore", total=total, info="")
        self._p.start()

    def step(self, rec: Any) -> None:
        acc = "" if rec.accuracy is None else f"accuracy {rec.accuracy:.3f}  "
        info = f"{acc}simulated {rec.sim_time_s / 60:.1f} min  {rec.action}"
        self._p.update(self._task, completed=rec.step, info=info)

    def close(self) -> None:
        self._p.stop()


def _progress(args: argparse.Namespace) -> _Progress | None:
    if args.json or not sys.stderr.isatty():
        return None
    return _Progress(args.max_steps)


def cmd_bench(args: argparse.Namespace) -> int:
    """``aike bench paper``: Section 5 reproduced; writes RESULTS.md."""
    from aike_agent.bench import bench_paper

    bench_paper(Path(args.out), seeds=1 if args.quick else args.seeds, quick=args.quick)
    return 0
