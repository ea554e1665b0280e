"""``aike explore`` on floor plans it has never seen, scored from the files it writes.

Rooms of L, T, U and rectangular shapes (some with free-standing obstacles, one doorway of
0.6-1.05 m to a corridor, ROS YAML+PGM at 0.05 m/px; made by ``tests/floorplans.py``), explored
through the CLI as a new user would; accuracy (the paper's metric) is computed from
``map.pgm`` + ``map.yaml`` alone against the plan.

Usage: python benchmarks/bench_generalise.py [--seeds 6] [--out docs/GENERALISE.md]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aike_agent.bench import machine  # noqa: E402
from shared.accuracy import accuracy  # noqa: E402
from shared.rosmap import read_ros_map  # noqa: E402
from tests.floorplans import make_floorplan  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--out", default="docs/GENERALISE.md")
    args = ap.parse_args()
    rows = []
    for kind in ("rect", "L", "T", "U"):
        for seed in range(args.seeds):
            with tempfile.TemporaryDirectory() as d:
                yaml_path, start, truth = make_floorplan(kind, seed, d)
                out = Path(d) / "out"
                res = subprocess.run(
                    [sys.executable, "-m", "aike_agent.cli", "explore", "--world", str(yaml_path),
                     f"--start={start[0]},{start[1]}", "--json", "--out", str(out)],
                    capture_output=True, text=True, check=True,
                )
                summary = json.loads(res.stdout)
                acc, cov = accuracy(read_ros_map(out / "map.yaml"), truth, start)
            rows.append((kind, seed, acc, cov, summary["steps"], summary["wall_time_s"]))
            print(rows[-1])
    accs = [r[2] for r in rows]
    lines = [
        "# Unseen floor plans",
        "",
        f"Measured by `python benchmarks/bench_generalise.py --seeds {args.seeds}` on: "
        f"{machine()}.",
        "Strategy `aike`, realistic noise, seed 0; accuracy from `map.pgm` + `map.yaml` only.",
        "",
        f"**Mean accuracy {statistics.mean(accs):.3f}, lowest {min(accs):.3f}** over "
        f"{len(rows)} rooms.",
        "",
        "| room | seed | accuracy | coverage | steps | wall s |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {k} | {s} | {a:.3f} | {c:.3f} | {n} | {w:.2f} |" for k, s, a, c, n, w in rows]
    Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
