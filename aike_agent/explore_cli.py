"""``aike explore`` (DESIGN.md contract) and ``aike bench``: offline exploration of one place."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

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
    p.add_argument(
        "--progress",
        default="auto",
        choices=["auto", "bar", "lines", "none"],
        help="progress on stderr: step, elapsed and expected time (auto: a bar on a terminal, "
        f"a line every {PROGRESS_EVERY_S:g} s otherwise, none with --json)",
    )
    p.add_argument(
        "--progress-every",
        type=float,
        default=PROGRESS_EVERY_S,
        metavar="S",
        help=f"plain progress: at most one line every S seconds ({PROGRESS_EVERY_S:g}; 0: every "
        "step)",
    )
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
    if not args.progress_every >= 0:  # also refuses nan
        raise UsageError(f"--progress-every must be 0 or more seconds, got {args.progress_every}")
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
    ended = False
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
        ended = True
    except WorldError as exc:
        raise UsageError(str(exc)) from None
    except RobotError as exc:
        sys.stderr.write(f"aike explore: robot fault: {exc} (the robot was stopped)\n")
        return 1
    finally:
        if progress:
            progress.close(ended)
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


#: The plain progress (stderr not a terminal, e.g. a log file): one line at the first step,
#: then at most one every PROGRESS_EVERY_S seconds of wall time (a Pioneer's step takes longer,
#: so it gets a line a step), and a line when the run ends (or the last step's, on a fault).
PROGRESS_EVERY_S = 10.0

#: The wall clock the progress reads (seconds; a test puts its own clock here).
_clock: Callable[[], float] = time.monotonic


def _hms(seconds: float) -> str:
    """``H:MM:SS`` of a duration."""
    s = max(0, int(round(seconds)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _secs(seconds: float) -> str:
    """A step's mean wall time in seconds, to about two figures."""
    if seconds >= 10:
        return f"{seconds:.0f}"
    return f"{seconds:.1f}" if seconds >= 1 else f"{seconds:.2f}"


class _Progress:
    """How far an exploration is and how long it has left, for every robot (the built-in
    simulator, a Pioneer, its emulator): the step of the budget, the wall time elapsed and the
    time expected to the end of the budget, from the mean wall time of a step so far.

    The budget is an upper bound on the run: the explorer stops earlier when the place is done.
    With ``--max-steps`` it is that number; without it the explorer's automatic budget is a
    safety net (AUTO_BASE_STEPS plus AUTO_STEPS_PER_M2 per m^2 of the place mapped, at most
    AUTO_MAX_STEPS, ``Explorer.budget``) that the progress cannot see grow, so the time to
    AUTO_MAX_STEPS is what it gives, and says it is an upper bound.

    ``mode`` "bar": a rich progress line on a terminal; "lines": plain lines on ``stream``."""

    def __init__(
        self,
        max_steps: int | None,
        mode: str = "lines",
        stream: TextIO | None = None,
        clock: Callable[[], float] | None = None,
        every_s: float = PROGRESS_EVERY_S,
    ) -> None:
        from aike_agent.explorer import AUTO_MAX_STEPS

        self.max_steps = max_steps
        self.budget = max_steps if max_steps is not None else AUTO_MAX_STEPS
        self.mode = mode
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock if clock is not None else _clock
        self.every_s = every_s
        self.t0 = self.clock()
        self._t_first: float | None = None  # when step 0 (the first scan) was recorded
        self._last: tuple[int, float, str] | None = None  # step, time, action
        self._said: int | None = None  # the last step a line was written for
        self._said_at = -math.inf
        self._bar: Any = None
        if mode == "bar":
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
            from rich.table import Column

            self._bar = Progress(
                BarColumn(bar_width=12, table_column=Column(no_wrap=True, width=12)),
                MofNCompleteColumn(table_column=Column(no_wrap=True, min_width=9)),
                TextColumn(
                    "{task.fields[info]}",
                    table_column=Column(no_wrap=True, overflow="ellipsis", ratio=1),
                ),
                console=Console(file=self.stream),
                transient=True,
            )
            self._task = self._bar.add_task("explore", total=max_steps, info="")
            self._bar.start()

    # --- the numbers -----------------------------------------------------------------------
    def estimate(self, step: int, now: float) -> tuple[float, float | None, float | None]:
        """(elapsed, mean wall seconds a step, expected seconds to the end of the budget) at
        ``step`` (None before the first step)."""
        elapsed = now - self.t0
        if step <= 0 or self._t_first is None:
            return elapsed, None, None
        per_step = (now - self._t_first) / step
        return elapsed, per_step, per_step * max(0, self.budget - step)

    def _of(self) -> str:
        return f"of at most {self.budget}" + ("" if self.max_steps is not None else " (safety net)")

    def text(self, step: int, now: float, action: str = "") -> str:
        """One progress line (without the command's name)."""
        elapsed, per_step, left = self.estimate(step, now)
        out = f"step {step} {self._of()}, elapsed {_hms(elapsed)}"
        if per_step is None or left is None:
            return out + (" (the first scan)" if step == 0 else "")
        out += (
            f", {_secs(per_step)} s a step, expected at most {_hms(left)} more "
            f"({_hms(elapsed + left)} in all)"
        )
        return out + (f", last {action}" if action else "")

    def preamble(self) -> str:
        """What the budget means, said once."""
        if self.max_steps is not None:
            return (
                f"budget {self.max_steps} steps (--max-steps); the run ends sooner when the "
                "place is done, so expected times are upper bounds"
            )
        from aike_agent.explorer import AUTO_BASE_STEPS, AUTO_STEPS_PER_M2

        return (
            f"the step budget is a safety net ({AUTO_BASE_STEPS} steps plus "
            f"{AUTO_STEPS_PER_M2:g} a m^2 of the place mapped, at most {self.budget}); the run "
            f"ends when the place is done, usually long before, so expected times (to "
            f"{self.budget} steps) are upper bounds"
        )

    # --- the explorer's callback -------------------------------------------------------------
    def step(self, rec: Any) -> None:
        now = self.clock()
        if rec.step == 0 or self._t_first is None:
            self._t_first = now
        self._last = (rec.step, now, rec.action)
        if self._bar is not None:
            # most needed first: a narrow terminal cuts the end
            _, per_step, left = self.estimate(rec.step, now)
            info = f"elapsed {_hms(now - self.t0)}"
            if per_step is not None and left is not None:
                info += f"  at most {_hms(left)} left  {_secs(per_step)} s/step"
            if rec.accuracy is not None:
                info += f"  accuracy {rec.accuracy:.3f}"
            info += f"  simulated {rec.sim_time_s / 60:.1f} min  {rec.action}"
            self._bar.update(self._task, completed=rec.step, info=info)
            return
        if self._said is None:
            self._write(self.preamble())
        if self._said is None or now - self._said_at >= self.every_s:
            self._say(rec.step, now, rec.action)

    def _say(self, step: int, now: float, action: str) -> None:
        self._write(self.text(step, now, action))
        self._said, self._said_at = step, now

    def _write(self, line: str) -> None:
        self.stream.write(f"aike explore: {line}\n")
        self.stream.flush()

    def close(self, ended: bool = False) -> None:
        """Stop the bar, or end the lines: with ``ended`` (the run finished) on how long it
        took, else (a fault) on the last step reached."""
        if self._bar is not None:
            self._bar.stop()
        elif self._last is not None and ended:
            step, now, _ = self._last
            _, per_step, _ = self.estimate(step, now)
            each = "" if per_step is None else f" ({_secs(per_step)} s a step)"
            self._write(f"ended at step {step}, elapsed {_hms(now - self.t0)}{each}")
        elif self._last is not None and self._said != self._last[0]:
            self._say(*self._last)


def _progress(args: argparse.Namespace) -> _Progress | None:
    """``--progress auto``: a bar when stderr is a terminal and not --json, plain lines when
    it is not a terminal and not --json (a log shows the run is alive), nothing with --json
    (``--progress lines`` or ``bar`` asks for one anyway: it goes to stderr, stdout stays
    the JSON object)."""
    mode = args.progress
    if mode == "auto":
        mode = "none" if args.json else ("bar" if sys.stderr.isatty() else "lines")
    if mode == "none":
        return None
    return _Progress(args.max_steps, mode, every_s=args.progress_every)


def cmd_bench(args: argparse.Namespace) -> int:
    """``aike bench paper``: Section 5 reproduced; writes RESULTS.md."""
    from aike_agent.bench import bench_paper

    bench_paper(Path(args.out), seeds=1 if args.quick else args.seeds, quick=args.quick)
    return 0
