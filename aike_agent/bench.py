"""``aike bench paper``: the paper's Section 5 experiments, reproduced and measured.

Each of the three places is explored from several start positions and seeds by ``aike``, its
``random`` baseline and Yamauchi's ``frontier``; the table sits beside the paper's figures, with
acquisition plots (Figures 9, 11, 13) and the consistency of the centred maps of one place
from different starts. Writes ``RESULTS.md`` and pictures into the output folder.
"""

from __future__ import annotations

import datetime as dt
import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from aike_agent.mapping.cleanup import recentre
from aike_agent.trial import Trial, run_trial
from shared.grid import UNKNOWN, OccupancyGrid
from shared.machine import describe as machine
from shared.render import render_acquisition_png, render_map_png
from shared.rosmap import load_world
from shared.world import World

PLACES = ("gateway", "l-place", "complex")
#: ``paper`` is the paper's own rule (Section 4; AIKE in its tables), ``aike`` the default today
#: (issue 9: gateways up to 3 m, the place explored to its end).
STRATEGIES = ("paper", "aike", "random", "frontier")
#: The paper's trials (Section 5): accuracy, steps, minutes.
PAPER = {
    "gateway": "AIKE 89.0 % / 16 steps / 31 min; 86.9 % / 15 / 33 min; random 84.4 % / 20 / 46 min",
    "l-place": "AIKE 84.1 % / 35 steps / 90 min; 89.7 % / 38 / 101 min",
    "complex": "AIKE 89.2 % / 41 steps / 97 min; 90.0 % / 35 / 82 min",
}


@dataclass
class Run:
    place: str
    start: tuple[float, float]
    strategy: str
    seed: int
    trial: Trial


def starts_for(world: World, count: int) -> list[tuple[float, float]]:
    """The world's default start and further starts spread over the place (0.6 m clear)."""
    starts = [world.default_start] if world.default_start else []
    res = world.resolution_m
    clear = ndimage.distance_transform_edt(~world.occupied) * res
    rows, cols = np.nonzero(clear >= 0.6)
    pts = np.column_stack(
        [world.origin[0] + (cols + 0.5) * res, world.origin[1] + (rows + 0.5) * res]
    )
    # keep points in the start's place: the free component of the default start
    labels, _ = ndimage.label(clear >= 0.6)
    if starts:
        r, c = world.cell_of(*starts[0])
        pts = pts[labels[rows, cols] == labels[r, c]]
    while len(starts) < count and len(pts):
        # farthest point from the starts chosen so far
        d = (
            np.min([np.hypot(pts[:, 0] - sx, pts[:, 1] - sy) for sx, sy in starts], axis=0)
            if starts
            else np.zeros(len(pts))
        )
        best = pts[int(np.argmax(d))]
        starts.append((round(float(best[0]) * 20) / 20, round(float(best[1]) * 20) / 20))
    return [s for s in starts if s is not None]


def consistency(grids: list[OccupancyGrid]) -> float:
    """Mean pairwise agreement of re-centred maps of one place (cells known in either map,
    at the best shift within two cells)."""
    if len(grids) < 2:
        return float("nan")
    centred = [recentre(g) for g in grids]
    scores = []
    for i in range(len(centred)):
        for j in range(i + 1, len(centred)):
            scores.append(_agreement(centred[i], centred[j]))
    return float(np.mean(scores))


def _agreement(a: OccupancyGrid, b: OccupancyGrid, search: int = 2) -> float:
    res = a.resolution_m
    x0 = min(a.origin[0], b.origin[0]) - search * res
    y0 = min(a.origin[1], b.origin[1]) - search * res
    x1 = max(a.origin[0] + a.cols * res, b.origin[0] + b.cols * res) + search * res
    y1 = max(a.origin[1] + a.rows * res, b.origin[1] + b.rows * res) + search * res
    shape = (int(np.ceil((y1 - y0) / res)) + 1, int(np.ceil((x1 - x0) / res)) + 1)

    def place(g: OccupancyGrid) -> np.ndarray:
        out = np.full(shape, UNKNOWN, dtype=np.float32)
        r = int(round((g.origin[1] - y0) / res))
        c = int(round((g.origin[0] - x0) / res))
        out[r : r + g.rows, c : c + g.cols] = g.data
        return out

    pa, pb = place(a), place(b)
    best = 0.0
    for dr in range(-search, search + 1):
        for dc in range(-search, search + 1):
            sb = np.roll(np.roll(pb, dr, axis=0), dc, axis=1)
            known = (pa != UNKNOWN) | (sb != UNKNOWN)
            if known.any():
                best = max(best, float(((pa == sb) & known).sum() / known.sum()))
    return best


def bench_paper(out: Path, seeds: int = 3, quick: bool = False, n_starts: int = 3) -> list[Run]:
    """Run the experiments and write ``out/RESULTS.md`` plus pictures under ``out/img``."""
    img = out / "img"
    img.mkdir(parents=True, exist_ok=True)
    runs: list[Run] = []
    n_starts = 1 if quick else n_starts
    for place in PLACES:
        world = load_world(place)
        for start in starts_for(world, n_starts):
            for seed in range(seeds):
                aike = run_trial(world, start, "paper", seed)
                runs.append(Run(place, start, "paper", seed, aike))
                fresh = run_trial(world, start, "aike", seed, max_steps=None)
                runs.append(Run(place, start, "aike", seed, fresh))
                # the random baseline gets a quarter more steps than AIKE took, as in the paper
                budget = max(1, int(round(aike.result.steps * 1.25)))
                runs.append(
                    Run(
                        place,
                        start,
                        "random",
                        seed,
                        run_trial(world, start, "random", seed, max_steps=budget),
                    )
                )
                runs.append(
                    Run(place, start, "frontier", seed, run_trial(world, start, "frontier", seed))
                )
    _write(out, runs, seeds)
    return runs


def _acc_at(trial: Trial, step: int) -> float:
    """Accuracy of the trial's map after ``step`` steps (its last, if it stopped earlier)."""
    best = 0.0
    for rec in trial.trace:
        if rec.step <= step and rec.accuracy is not None:
            best = rec.accuracy
    return best


def _write(out: Path, runs: list[Run], seeds: int) -> None:
    lines = [
        "# Reproducing the paper's Section 5",
        "",
        f"Produced by `aike bench paper` on {dt.date.today().isoformat()}; machine: {machine()}.",
        f"Realistic noise (range 1 % + 1 cm, specular misses past 25 deg, multipath, dropouts, "
        f"2 % distance and 1 deg/turn odometry drift); {seeds} seed(s) per start.",
        "Accuracy is the paper's metric (Section 5.2) on the final cleaned map at the best-fit "
        "translation; *acc @ AIKE steps* is each strategy's accuracy after as many steps as AIKE "
        "took from the same start and seed (accuracy per step); time is simulated robot time.",
        "AIKE is `paper`, the paper's own rule (doorways 0.5-1.1 m, 150 steps at most); `aike` is "
        "today's default (issue 9: openings up to 3 m are gateways, the place explored to its "
        "end, the robot stays on its side of each gateway).",
        "",
        "| place | strategy | runs | accuracy (mean ± sd) | min | steps | acc @ AIKE steps "
        "| sim time (min) | paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for place in PLACES:
        for strat in STRATEGIES:
            rs = [r for r in runs if r.place == place and r.strategy == strat]
            if not rs:
                continue
            accs = [r.trial.accuracy or 0.0 for r in rs]
            steps = [r.trial.result.steps for r in rs]
            at = []
            for r in rs:
                ref = next(
                    a
                    for a in runs
                    if a.place == place
                    and a.strategy == "paper"
                    and a.start == r.start
                    and a.seed == r.seed
                )
                at.append(_acc_at(r.trial, ref.trial.result.steps))
            sd = statistics.pstdev(accs) if len(accs) > 1 else 0.0
            paper = PAPER[place] if strat == "paper" else ""
            lines.append(
                f"| {place} | {strat} | {len(rs)} | {np.mean(accs):.3f} ± {sd:.3f} "
                f"| {min(accs):.3f} | "
                f"{np.mean(steps):.1f} | {np.mean(at):.3f} | "
                f"{np.mean([r.trial.result.sim_time_s for r in rs]) / 60:.1f} | {paper} |"
            )
    lines += [
        "",
        "## Consistency of centred maps from different starts",
        "",
        "Mean pairwise agreement of AIKE's re-centred maps of one place (seed 0, every start).",
        "",
        "| place | starts | agreement |",
        "|---|---|---|",
    ]
    for place in PLACES:
        grids = [
            r.trial.result.grid
            for r in runs
            if r.place == place and r.strategy == "paper" and r.seed == 0
        ]
        lines.append(f"| {place} | {len(grids)} | {consistency(grids):.3f} |")
    lines += [
        "",
        "## Acquisition (accuracy against steps; compare the paper's Figures 9, 11, 13)",
        "",
    ]
    for place in PLACES:
        series = {}
        for strat in STRATEGIES:
            rs = [r for r in runs if r.place == place and r.strategy == strat and r.seed == 0]
            for k, r in enumerate(rs[:2]):
                series[f"{strat} start {k + 1}"] = [
                    (rec.step, rec.accuracy or 0.0) for rec in r.trial.trace
                ]
        render_acquisition_png(
            series,
            out / "img" / f"acquisition-{place}.png",
            title=f"{place}: accuracy against steps",
        )
        first = next(r for r in runs if r.place == place and r.strategy == "paper" and r.seed == 0)
        res = first.trial.result
        render_map_png(
            res.grid,
            out / "img" / f"map-{place}.png",
            path_xy=res.path,
            gateways=[g.as_dict() | {"horizontal": g.horizontal} for g in res.gateways],
            start_xy=(0.0, 0.0),
        )
        lines.append(
            f"![{place} acquisition](img/acquisition-{place}.png) "
            f"![{place} map](img/map-{place}.png)"
        )
        lines.append("")
    (out / "RESULTS.md").write_text("\n".join(lines) + "\n")
