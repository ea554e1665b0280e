"""The recorded AMRISim room explored through the emulator's amrisim flavour at AMRISim's time
scales 1, 4 and 10, against the built-in simulator on the same room: accuracy of each (the
target: within 0.05 of the built-in simulator's), distance, simulated and wall time.

Usage: python benchmarks/bench_amrisim.py [--steps 0] [--scales 1,4,10] [--sip-interval 0.1]
                                          [--jobs 1] [--out docs/AMRISIM.md]

``--steps 0`` (the default) explores until the explorer calls the place done (its own step
budget), as a user's ``aike explore`` does: the place's map is what is compared. A fixed step
count compares partial maps, and those depend on the path: the explorer's direction choices
are ties on its 0.1 m lattice that the robot's start decides to a fraction of a millimetre
(the built-in simulator's own path changes with a 0.1 mm offset of its odometry), so two
correct robots may take different paths for a while. ``--jobs`` runs the time scales side by
side (each run mostly waits for SIPs).

The room and its start come from ``../shared/reference/amrisim`` (or ``$AIKE_AMRISIM_DIR``),
used from there. Each run is a fresh process, as a user runs them: ``aike pioneer-sim
--flavour amrisim --model pion1x`` and ``aike explore --robot pioneer:socket://...``. Neither
side has noise, so the two see the same room from the same start.

At time scale S, AMRISim sends a SIP every 100 ms of wall time, each covering 0.1 x S s of
simulated motion. ``--sip-interval`` shortens the wall time between SIPs while keeping what each
SIP covers (the time scale passed to the emulator is 0.1 x S / interval): what the driver sees
(simulated time and latency per SIP) is the same, the run is just quicker. The document says
which interval was used.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.machine import describe as machine  # noqa: E402

START = "4.78,3.72"
TARGET = 0.05


def recordings() -> Path:
    env = os.environ.get("AIKE_AMRISIM_DIR")
    return Path(env) if env else ROOT / ".." / "shared" / "reference" / "amrisim"


def aike(*args: str, timeout: float) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "aike_agent.cli", *args], capture_output=True, text=True,
        timeout=timeout, check=False, cwd=ROOT,
    )
    if out.returncode != 0:
        raise SystemExit(f"aike {' '.join(args[:1])} failed: {out.stderr.strip()[-400:]}")
    return dict(json.loads(out.stdout))


def commit() -> str:
    """The short hash of the code measured (with ``+`` when the working tree differs)."""
    def git(*a: str) -> str:
        out = subprocess.run(["git", *a], capture_output=True, text=True, cwd=ROOT, check=False)
        return out.stdout.strip()

    head = git("rev-parse", "--short", "HEAD")
    if not head:  # an exported tree (git archive): the caller says what it was
        return os.environ.get("AIKE_BENCH_COMMIT", "unknown")
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", "aike_agent", "shared")
    return head + ("+" if dirty else "")


def first_moves(room: str, offset_m: float, steps: int = 4) -> list[str]:
    """The built-in simulator's first moves in the room with its odometry ``offset_m`` east of
    the truth (no noise otherwise): how much the explorer's path depends on a fraction of a
    millimetre."""
    from aike_agent.robot.base import Pose
    from aike_agent.robot.sim import SimRobot
    from aike_agent.trial import run_trial
    from shared.rosmap import load_world

    class Offset(SimRobot):
        def odometry(self) -> Pose:
            o = super().odometry()
            return Pose(o.x + offset_m, o.y, o.theta)

    world = load_world(room, None)
    start = tuple(float(v) for v in START.split(","))
    robot = Offset(world, start, noise="none")
    trial = run_trial(world, start, "paper", 0, "none", steps, robot=robot)
    return [rec.action for rec in trial.result.trace[1:]]


def budget(steps: int) -> list[str]:
    """``--max-steps`` for a fixed count; nothing (the explorer's own budget) for 0."""
    return ["--max-steps", str(steps)] if steps > 0 else []


def through_emulator(room: str, scale: float, interval: float, steps: int) -> dict:
    emu_scale = 0.1 * scale / interval
    sim = subprocess.Popen(
        [sys.executable, "-m", "aike_agent.cli", "pioneer-sim", "--world", room, "--start",
         START, "--port", "0", "--flavour", "amrisim", "--model", "pion1x", "--noise", "none",
         "--time-scale", f"{emu_scale:g}", "--sip-interval", f"{interval:g}"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT,
    )
    try:
        url = None
        assert sim.stdout is not None
        for line in sim.stdout:
            if line.startswith("listening "):
                url = line.split()[1]
                break
        if url is None:
            raise SystemExit("aike pioneer-sim did not start")
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = aike("explore", "--world", room, "--start", START, "--robot", f"pioneer:{url}",
                       *budget(steps), "--json", "--out", d, timeout=14400.0)
            res["wall_s"] = time.perf_counter() - t0
        return res
    finally:
        sim.terminate()
        sim.wait(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=0, help="0: until the place is done")
    ap.add_argument("--scales", default="1,4,10")
    ap.add_argument("--sip-interval", type=float, default=0.1,
                    help="wall seconds between SIPs (AMRISim: 0.1)")
    ap.add_argument("--jobs", type=int, default=1, help="time scales run side by side")
    ap.add_argument("--out", default=str(ROOT / "docs" / "AMRISIM.md"))
    args = ap.parse_args()
    d = recordings()
    room = str(d / "room.yaml")
    if not Path(room).is_file():
        raise SystemExit(f"the AMRISim recordings are not at {d} (set AIKE_AMRISIM_DIR)")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        base = aike("explore", "--world", room, "--start", START, "--noise", "none",
                    *budget(args.steps), "--json", "--out", tmp, timeout=3600.0)
        base["wall_s"] = time.perf_counter() - t0
    moves = {off: first_moves(room, off) for off in (0.0, 1e-4)}
    scales = [float(v) for v in args.scales.split(",")]
    with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
        futures = [
            pool.submit(through_emulator, room, s, args.sip_interval, args.steps) for s in scales
        ]
        rows = []
        for s, fut in zip(scales, futures, strict=True):
            res = fut.result()
            rows.append((s, res))
            print(f"x{s:g}: accuracy {res['accuracy']} (built-in {base['accuracy']}), "
                  f"{res['steps']} steps, {res['wall_s']:.0f} s", flush=True)
    real_s = lambda r: r["wall_s"] * 0.1 / args.sip_interval  # noqa: E731
    steps = (f"{args.steps} exploration steps" if args.steps > 0 else
             "explored until the explorer called the place done (its own step budget)")
    lines = [
        "# AMRISim's room through the emulator (amrisim flavour) at 1x, 4x and 10x",
        "",
        f"Produced by `python benchmarks/bench_amrisim.py --steps {args.steps} --scales "
        f"{args.scales} --sip-interval {args.sip_interval:g} --jobs {args.jobs}` on "
        f"{dt.date.today().isoformat()} at commit {commit()}; machine: {machine()}.",
        "",
        f"The recorded room (`room.yaml` of the AMRISim recordings), start ({START}) facing "
        f"north, {steps}, no noise on either side. Through the "
        "emulator: `aike pioneer-sim --flavour amrisim --model pion1x` (command latency, no "
        "ramps, one ray per sonar with side sonars at 130 mm, 3500 mm no echo) and "
        "`aike explore --robot pioneer:socket://...` (a fresh process each). The target: "
        f"accuracy within {TARGET} of the built-in simulator's.",
        "",
        f"SIPs came every {args.sip_interval * 1000:g} ms of wall time"
        + (" (AMRISim's own rate)." if args.sip_interval >= 0.1 else
           f", not AMRISim's 100 ms: each still covered 0.1 x scale s of simulated motion, so "
           f"the driver saw what it sees at AMRISim's rate, {0.1 / args.sip_interval:g} times "
           "sooner. The last column is the wall time at AMRISim's own rate (SIPs times 0.1 s)."),
        "",
        "| run | accuracy | within target | coverage | steps | distance m | simulated s | "
        "wall s | wall s at 100 ms SIPs | per step |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| built-in simulator | {base['accuracy']:.4f} | - | {base['coverage']:.4f} | "
        f"{base['steps']} | {base['distance_m']:.2f} | {base['sim_time_s']:.0f} | "
        f"{base['wall_s']:.1f} | - | - |",
    ]
    for s, r in rows:
        diff = abs(r["accuracy"] - base["accuracy"])
        ok = "yes" if diff <= TARGET else f"**no** ({diff:.3f})"
        lines.append(
            f"| emulator, AMRISim x{s:g} | {r['accuracy']:.4f} | {ok} | {r['coverage']:.4f} | "
            f"{r['steps']} | {r['distance_m']:.2f} | {r['sim_time_s']:.0f} | "
            f"{r['wall_s']:.0f} | {real_s(r):.0f} | {real_s(r) / max(1, r['steps']):.0f} s |"
        )
    worst = max(abs(r["accuracy"] - base["accuracy"]) for _, r in rows)
    verdict = (
        f"Every run is within {TARGET} of the built-in simulator's accuracy (the largest "
        f"difference: {worst:.4f})." if worst <= TARGET else
        f"Not every run is within {TARGET} of the built-in simulator's accuracy (the largest "
        f"difference: {worst:.4f})."
    )
    lines += [
        "",
        verdict + (f" The {len(rows)} runs went side by side (`--jobs {args.jobs}`): each "
                   "mostly waits for SIPs." if args.jobs > 1 else ""),
        "",
        "Simulated time is the driver's clock: SIPs times the simulated seconds per SIP it "
        "measured. The driver waits on SIPs (a command shows two or three SIPs later at 1x, "
        "one at 4x and 10x, and every sense waits for a fresh SIP), so a faster simulator "
        "mostly saves the motion time, not the waiting: a step costs about the same number of "
        "SIPs at any scale, and the last column, the wall time of a step at AMRISim's 10 SIPs "
        "a second, is what a step takes there whatever its time scale.",
        "",
        "Paths differ between the runs: the explorer's direction choices are ties on its "
        "0.1 m lattice, and the robot starts on a cell boundary, so a fraction of a "
        "millimetre or a degree decides them: the built-in simulator's first four moves are "
        f"{', '.join(moves[0.0])}, and with its odometry 0.1 mm east of the truth "
        f"{', '.join(moves[1e-4])}. The driver ends each turn within 1 "
        "degree and each move within 5 mm of the reported pose, so its path soon differs "
        "from the built-in simulator's, and a map part way through (a fixed step count) "
        "differs with the path. That is why the place is explored to the end here. How many "
        "steps it takes also differs with the path and the sonar model (the emulator's one "
        "ray per sonar against the built-in simulator's cone); this benchmark does not say "
        "which matters more.",
        "",
    ]
    Path(args.out).write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
