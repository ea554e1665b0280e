"""What a hostile upload costs the building map (issue 14): time and memory of
``GET /api/v1/map`` after the uploads that once took 40 s and 4.96 GB.

Cases, each on a fresh SQLite library with the server's default settings:

* ``two resolutions``: two tiny maps, at 0.1 m and 0.05 m (once a 500 for everyone);
* ``far apart``: two 20 x 20 maps at 0.01 m, the second linked 100 m east and north of the
  first (as far as a gateway may reach), so the building map spans 100 m square;
* ``chain``: ten such maps, each linked 100 m on from the last: the map would span 1 km
  square; the places past the cell budget are left out, with a warning.

Times are medians of five fresh merges (the server's cache emptied before each), each with
the three renderings after it; memory is the peak Python-traced allocation (tracemalloc:
numpy's arrays included) of one more, traced apart (tracing slows Python down). The goals:
under 1 s and under 200 MB.

Usage: python benchmarks/bench_hostile_map.py [--out docs/HOSTILE_MAP.md]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fastapi.testclient import TestClient  # noqa: E402

# imported here so that its first import (scipy.signal) is not timed nor traced as a merge
import shared.matching  # noqa: E402, F401
from pike_server.app import create_app  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared.grid import FREE, OCCUPIED, OccupancyGrid  # noqa: E402
from shared.machine import describe  # noqa: E402

OP_KEY = "bench-operator-key-0123456789"
FLEET_KEY = "bench-fleet-key-0123456789"
GOAL_S = 1.0
GOAL_MB = 200.0
REPEATS = 5


def _room(res: float, side_m: float) -> OccupancyGrid:
    n = int(round(side_m / res))
    data = np.full((n, n), FREE, dtype=np.float32)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return OccupancyGrid(data, res, (-side_m / 2, -side_m / 2))


def run_case(name: str, grids: list[OccupancyGrid], step_m: float) -> dict[str, object]:
    """Upload ``grids`` as places, each linked ``step_m`` east and north of the one before;
    then time and trace the building map."""
    with tempfile.TemporaryDirectory() as d:
        settings = Settings(database_url=f"sqlite:///{d}/pike.sqlite3", data_dir=Path(d),
                            operator_key=OP_KEY, fleet_key=FLEET_KEY)
        app = create_app(settings)
        op = {"Authorization": f"Bearer {OP_KEY}"}
        with TestClient(app) as c:
            token = c.post("/api/v1/agents", json={"name": "mallory"},
                           headers={"Authorization": f"Bearer {FLEET_KEY}"}).json()["token"]
            me = {"Authorization": f"Bearer {token}"}
            pids: list[int] = []
            for i, g in enumerate(grids):
                pid = c.post("/api/v1/places", json={"name": f"p{i}"}, headers=me).json()["id"]
                f = c.post(f"/api/v1/places/{pid}/lease", headers=me).json()["fencing"]
                r = c.post(f"/api/v1/places/{pid}/maps", json={**g.to_wire(), "fencing": f},
                           headers=me)
                assert r.status_code == 201, r.text
                if pids:
                    half = step_m / 2
                    c.post("/api/v1/gateways", headers=op, json={
                        "place_a": pids[-1], "place_b": pid, "x": half, "y": half,
                        "width": 0.8, "x_b": -half, "y_b": -half})
                pids.append(pid)
            pike = app.state.pike
            times = []
            for _ in range(REPEATS):  # each a fresh merge (the cache emptied) and renderings
                pike.map_cache.reset()
                t0 = time.perf_counter()
                body = c.get("/api/v1/map", headers=op)
                merge_s = time.perf_counter() - t0
                for route in ("/api/v1/map.png", "/api/v1/map.pgm", "/api/v1/map.yaml"):
                    assert c.get(route, headers=op).status_code == 200
                times.append((merge_s, time.perf_counter() - t0))
            # memory apart from time: tracing slows Python down
            pike.map_cache.reset()
            tracemalloc.start()
            assert c.get("/api/v1/map", headers=op).status_code == 200
            for route in ("/api/v1/map.png", "/api/v1/map.pgm", "/api/v1/map.yaml"):
                assert c.get(route, headers=op).status_code == 200
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            merge_s, all_s = (statistics.median(t[k] for t in times) for k in (0, 1))
        app.state.pike.engine.dispose()
    got = body.json()
    return {"case": name, "status": body.status_code, "merge_s": merge_s, "all_s": all_s,
            "peak_mb": peak / 1e6, "cells": got["width"] * got["height"],
            "placed": len(got["places"]), "left_out": len(got["left_out"])}


def cases() -> list[dict[str, object]]:
    """Every case's row (see the module docstring)."""
    tiny = _room(0.01, 0.2)
    return [
        run_case("two resolutions", [_room(0.1, 2.0), _room(0.05, 2.0)], 2.0),
        run_case("far apart", [tiny, tiny], 100.0),
        run_case("chain", [tiny] * 10, 100.0),
    ]


def within_goals(r: dict[str, object]) -> bool:
    return r["all_s"] < GOAL_S and r["peak_mb"] < GOAL_MB  # type: ignore[operator]


def table(rows: list[dict[str, object]]) -> list[str]:
    """The rows as a Markdown table."""
    lines = [
        "| case | GET /map | merge s | merge + renderings s | peak MB | map cells | places "
        "in | left out | within goals |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['status']} | {r['merge_s']:.3f} | {r['all_s']:.3f} | "
            f"{r['peak_mb']:.1f} | {r['cells']} | {r['placed']} | {r['left_out']} | "
            f"{'yes' if within_goals(r) else 'no'} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/HOSTILE_MAP.md"))
    args = ap.parse_args()
    rows = cases()
    lines = [
        "# The building map under hostile uploads",
        "",
        f"From `benchmarks/bench_hostile_map.py` on {describe()} (load average "
        f"{os.getloadavg()[0]:.1f} when it ended). Goals: under {GOAL_S:g} s "
        f"and under {GOAL_MB:g} MB for the merge and its three renderings (medians of "
        f"{REPEATS}).",
        "",
        *table(rows),
    ]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
