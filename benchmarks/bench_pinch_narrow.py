"""The exploring pinch's width, chosen on the development plans and judged on the held-out ones
(issue 9).

While it explores under issue 9's rule, the robot keeps out of passages that are a pinch and
narrower than ``aike_agent.mapping.gateways.PINCH_NARROW_MAX_M`` (a doorway it has not yet
mapped well enough to find the gateway). This runs ``bench_realmaps.py``'s sample of real
places (both halves) with strategy ``aike`` for each width of ``--widths``, seeds 0 to
``--seeds`` - 1, exactly as that benchmark explores them, and tabulates per half: mean
accuracy, lowest, runs stopped by the budget, gateway precision / recall / F1. The width is
chosen by the development half's mean accuracy; the held-out half judges it.

Measured, never asserted. Usage:

    python benchmarks/bench_pinch_narrow.py [--widths 0.8,0.9,1.0,1.1] [--seeds 2] [--jobs 2]
        [--out docs/PINCH_NARROW.md]
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_realmaps as rm  # noqa: E402

from aike_agent.mapping import gateways  # noqa: E402
from shared.machine import describe as machine  # noqa: E402


def _run(task: tuple[rm.Place, str, int]) -> rm.RunResult:
    return rm._run_task(task, None)  # the explorer's own budget, as bench_realmaps runs it


def sweep(widths: Sequence[float], seeds: int, jobs: int) -> dict[float, list[rm.RunResult]]:
    """Every place of ``bench_realmaps.py``'s sample and seed explored at each width (the
    constant set in the workers, which fork after it is set)."""
    plans, chosen, _ = rm.choose_places(rm.PER_KIND)
    rm._PLANS.update(plans)
    tasks = [(p, "aike", s) for p in chosen for s in range(seeds)]
    out: dict[float, list[rm.RunResult]] = {}
    for w in widths:
        gateways.PINCH_NARROW_MAX_M = w
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(jobs, mp_context=ctx) as ex:
            out[w] = list(ex.map(_run, tasks))
        print(f"width {w}: {len(out[w])} runs", flush=True)
    return out


def rows(results: dict[float, list[rm.RunResult]], chosen: float) -> list[str]:
    lines = [
        "| width m | half | runs | mean accuracy | lowest | budget stops | gateway P / R / F1 |",
        "|---|---|---|---|---|---|---|",
    ]
    for half in ("dev", "held-out"):
        for w, runs in results.items():
            rs = [r for r in runs if r.place.half == half]
            p, rc, f, _ = rm.f1([r.gateways for r in rs])
            mark = " (chosen)" if w == chosen else ""
            lines.append(
                f"| {w:.2f}{mark} | {half} | {len(rs)} | "
                f"{statistics.mean(r.accuracy for r in rs):.3f} | "
                f"{min(r.accuracy for r in rs):.3f} | "
                f"{sum(r.stop_reason == 'max_steps' for r in rs)} | {p:.2f} / {rc:.2f} / {f:.2f} |"
            )
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--widths", default="0.8,0.9,1.0,1.1")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="docs/PINCH_NARROW.md")
    args = ap.parse_args(argv)
    if not rm.data_dir().is_dir():
        sys.exit(f"bench_pinch_narrow: no plans at {rm.data_dir()} (set AIKE_IPA_DIR)")
    widths = [float(w) for w in args.widths.split(",") if w]
    t0 = time.perf_counter()
    kept = gateways.PINCH_NARROW_MAX_M
    results = sweep(widths, args.seeds, args.jobs)
    gateways.PINCH_NARROW_MAX_M = kept

    def dev_mean(w: float) -> float:
        return statistics.mean(r.accuracy for r in results[w] if r.place.half == "dev")

    best = max(widths, key=dev_mean)
    text = [
        "# The exploring pinch's width (issue 9)",
        "",
        f"Measured by `python benchmarks/bench_pinch_narrow.py --widths {args.widths} "
        f"--seeds {args.seeds} --jobs {args.jobs}` on: {machine()}; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, at commit {rm._commit()}; "
        f"{(time.perf_counter() - t0) / 60:.0f} min in all.",
        "",
        "`bench_realmaps.py`'s sample of real places, strategy `aike`, seeds "
        f"0-{args.seeds - 1}, each width of `gateways.PINCH_NARROW_MAX_M` (the passages the "
        "robot keeps out of while exploring: a pinch narrower than this). Chosen by the "
        "development half's mean accuracy; the held-out half was not looked at to choose.",
        "",
        *rows(results, best),
        "",
        f"Best on the development half: **{best:.2f} m** (the code's value: {kept:.2f} m).",
        "",
    ]
    Path(args.out).write_text("\n".join(text))
    print("\n".join(text))


if __name__ == "__main__":
    main()
