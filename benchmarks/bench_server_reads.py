"""PIKE server reads at scale: the building map from its cache, paged lists, memory.

On one ``pike serve`` process (SQLite, or Postgres with ``--postgres-url``), with ``--agents``
agents and ``--places`` places of ``--versions`` map versions each (rooms of 4 m in a
lattice, each linked to its east and north neighbour, every version of a room a little more
of it known), measured over HTTP with the lean generator (``benchmarks/loadgen.py``):

1. the first ``GET /api/v1/map`` (a merge from scratch of every place's newest version);
2. ``GET /api/v1/map`` closed loop with nothing new (the cache's answer);
3. a new version posted, then ``GET /api/v1/map`` (the cache updated by that version), over
   ``--rounds`` rounds, each answer checked to hold the new version (timed to the body's last
   byte; the check's JSON parse is not timed);
4. ``GET /api/v1/map`` closed loop while an agent posts a new version every second;
5. every agent, and every place, read page by page (``?limit=``), checked complete and without
   repeats;
6. the server's memory from ``/metrics`` (``process_resident_memory_bytes``,
   ``pike_map_cache_bytes``).

``bench_server.py`` calls ``run`` and writes the figures into ``docs/SERVER_BENCH.md``; run on
its own it prints them. Measured, never asserted (except that each answer is right).

    python benchmarks/bench_server_reads.py [--agents 1000 --places 200 --versions 20]
    python benchmarks/bench_server_reads.py --only-after-new-version   # rows 1 and 3 only
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import statistics
import sys
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import create_engine, insert

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server import (  # noqa: E402
    OPERATOR_KEY,
    _port,
    metric_samples,
    pike_serve,
    postgres_db,
    proc_cpu_s,
    register,
)
from loadgen import Run, drive, http_conns, http_exchange, new_loop_policy, request_bytes  # noqa: E402

from pike_server.models import MapVersion  # noqa: E402
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid  # noqa: E402

OP = {"Authorization": f"Bearer {OPERATOR_KEY}"}
RES = 0.1
ROOM_M = 4.0
#: rooms per row of the lattice
ROW = 20
#: readers of the closed-loop map rows
READERS = 4
#: the issue's target for GET /api/v1/map at 200 places
MAP_P99_TARGET_MS = 100.0


def room_version(pid: int, k: int, of: int) -> OccupancyGrid:
    """Room ``pid``'s version ``k`` of ``of``: walls with a doorway in each, and the first
    (k + 1) / of of its rows known (a room mapped a little further each version)."""
    n = int(round(ROOM_M / RES)) + 2
    d = np.full((n, n), FREE, dtype=np.float32)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = OCCUPIED
    mid = n // 2
    d[mid - 2:mid + 2, 0] = d[mid - 2:mid + 2, -1] = FREE
    d[0, mid - 2:mid + 2] = d[-1, mid - 2:mid + 2] = FREE
    rng = random.Random(pid * 1000 + k)
    d[rng.randrange(2, n - 2), rng.randrange(2, n - 2)] = OCCUPIED  # a chair
    known = max(mid + 3, int(np.ceil(n * (k + 1) / of)))
    d[known:, :] = UNKNOWN
    half = n * RES / 2
    return OccupancyGrid(d, RES, (-half, -half))


def seed(url: str, database_url: str, n_agents: int, n_places: int, n_versions: int
         ) -> tuple[list[tuple[int, str]], list[int]]:
    """Agents and places through the API; the versions straight into the database (what the
    reads see is the same; posting 4 000 versions through leases would only take longer)."""
    agents = register(url, n_agents)
    pids: list[int] = []
    with httpx.Client(base_url=url, timeout=60, headers=OP) as c:
        for i in range(n_places):
            r = c.post("/api/v1/places", json={"name": f"room-{i}"})
            r.raise_for_status()
            pids.append(int(r.json()["id"]))
        engine = create_engine(database_url)
        author = agents[0][0]
        with engine.begin() as conn:
            for k in range(n_versions):
                rows = []
                for pid in pids:
                    g = room_version(pid, k, n_versions)
                    rows.append({"place_id": pid, "version": k + 1, "resolution": RES,
                                 "origin_x": g.origin[0], "origin_y": g.origin[1], "yaw": 0.0,
                                 "width": g.cols, "height": g.rows,
                                 "cells": zlib.compress(g.to_int8().tobytes(), 6),
                                 "author_id": author, "fencing": 0, "created_at": time.time()})
                conn.execute(insert(MapVersion), rows)
        engine.dispose()
        half = ROOM_M / 2 + RES
        for i, pid in enumerate(pids):
            for j, dx, dy in ((i - 1, 1, 0), (i - ROW, 0, 1)):
                if j < 0 or (dx and i % ROW == 0):
                    continue
                r = c.post("/api/v1/gateways", json={
                    "place_a": pids[j], "place_b": pid, "x": dx * half, "y": dy * half,
                    "width": 0.8, "x_b": -dx * half, "y_b": -dy * half})
                r.raise_for_status()
    return agents, pids


def _ms(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    return {"n": len(s), "p50_ms": round(1000 * s[len(s) // 2], 1),
            "p99_ms": round(1000 * s[min(len(s) - 1, int(0.99 * len(s)))], 1),
            "max_ms": round(1000 * s[-1], 1), "mean_ms": round(1000 * statistics.fmean(s), 1)}


def _per(cpu_s: float, n: int) -> float:
    return round(1000 * cpu_s / max(1, n), 2)


def post_version(c: httpx.Client, agent: tuple[int, str], pid: int, k: int) -> int:
    """A new version of place ``pid`` by ``agent`` (lease, post, release): its number."""
    me = {"Authorization": f"Bearer {agent[1]}"}
    lease = c.post(f"/api/v1/places/{pid}/lease", headers=me)
    lease.raise_for_status()
    g = room_version(pid, 10_000 + k, 10_000 + k + 1)
    r = c.post(f"/api/v1/places/{pid}/maps", headers=me,
               json={**g.to_wire(), "fencing": lease.json()["fencing"]})
    r.raise_for_status()
    c.delete(f"/api/v1/places/{pid}/lease", headers=me)
    return int(r.json()["version"])


def after_new_versions(url: str, agent: tuple[int, str], pids: list[int], rounds: int
                       ) -> tuple[list[float], int]:
    """Each round a new version of a random place, then the map read and checked to hold it:
    the read's latencies, and how many answers lacked the new version (0 when right).

    Timed: from sending the GET to its body's last byte (``httpx`` reads the whole body
    before ``get`` returns), what the server is judged on; parsing the JSON to check the
    answer comes after the time is taken."""
    rng = random.Random(7)
    lat, wrong = [], 0
    with httpx.Client(base_url=url, timeout=120) as c:
        for k in range(rounds):
            pid = rng.choice(pids)
            version = post_version(c, agent, pid, k)
            t0 = time.perf_counter()
            r = c.get("/api/v1/map", headers=OP)
            lat.append(time.perf_counter() - t0)
            r.raise_for_status()
            body = r.json()
            got = {p["place_id"]: p["version"] for p in body["places"]}
            wrong += got.get(pid) != version
    return lat, wrong


async def map_readers(url: str, seconds: float, label: str) -> Run:
    conns = await http_conns("127.0.0.1", _port(url), READERS)
    req = request_bytes("GET", "/api/v1/map", "127.0.0.1", OP)
    try:
        return await drive(label, READERS, http_exchange(conns, [req] * READERS), seconds,
                           None)
    finally:
        for c in conns:
            c.close()


async def readers_with_writer(url: str, agent: tuple[int, str], pids: list[int],
                              seconds: float) -> tuple[Run, int]:
    """Closed-loop map readers while the agent posts a new version every second."""
    stop = asyncio.Event()

    def write_loop() -> int:
        n = 0
        with httpx.Client(base_url=url, timeout=120) as c:
            while not stop.is_set():
                post_version(c, agent, pids[n % len(pids)], 1000 + n)
                n += 1
                time.sleep(1.0)
        return n

    writer = asyncio.get_running_loop().run_in_executor(None, write_loop)
    run = await map_readers(url, seconds, "map reads, a new version a second")
    stop.set()
    return run, await writer


def page_through(url: str, path: str, limit: int, headers: dict[str, str]
                 ) -> tuple[list[float], list[int]]:
    """Every item of a list route, page by page: each page's latency, every id in order."""
    lat, ids = [], []
    nxt: str | None = f"{path}?limit={limit}"
    with httpx.Client(base_url=url, timeout=60, headers=headers) as c:
        while nxt:
            t0 = time.perf_counter()
            r = c.get(nxt)
            lat.append(time.perf_counter() - t0)
            r.raise_for_status()
            ids += [int(x["id"]) for x in r.json()]
            after = r.headers.get("X-Next-After")
            nxt = f"{path}?limit={limit}&after={after}" if after else None
    return lat, ids


def scrape(url: str) -> dict[str, float]:
    """The server's unlabelled metrics now, by name."""
    return {smp.name: float(smp.value) for smp in metric_samples(url) if not smp.labels}


def run(backend: str, database_url: str, n_agents: int, n_places: int, n_versions: int,
        seconds: float, rounds: int, only_after: bool = False) -> dict[str, Any]:
    """Every measurement above on one server over ``database_url`` (with ``only_after``, only
    1 and 3: the first map and the reads after a new version)."""
    out: dict[str, Any] = {"backend": backend, "agents": n_agents, "places": n_places,
                           "versions": n_versions}
    env = {"PIKE_RATE_PLACES_PER_MIN": "100000", "PIKE_RATE_MAP_VERSIONS_PER_MIN": "100000"}
    with tempfile.TemporaryDirectory() as tmp, \
            pike_serve(database_url, Path(tmp), extra_env=env) as servers:
        (url, pid), = servers
        t0 = time.perf_counter()
        agents, pids = seed(url, database_url, n_agents, n_places, n_versions)
        out["seed_s"] = round(time.perf_counter() - t0, 1)
        cpu0 = proc_cpu_s(pid)
        t0 = time.perf_counter()
        first = httpx.get(f"{url}/api/v1/map", headers=OP, timeout=600)
        first.raise_for_status()
        out["first_map_s"] = round(time.perf_counter() - t0, 2)
        out["first_map_server_cpu_s"] = round(proc_cpu_s(pid) - cpu0, 2)
        body = first.json()
        out["map_cells"] = body["width"] * body["height"]
        out["map_bytes"] = len(first.content)
        out["map_places"] = len(body["places"])

        def after() -> dict[str, Any]:
            cpu0 = proc_cpu_s(pid)
            lat, wrong = after_new_versions(url, agents[1], pids, rounds)
            # the post (lease, version, release) and the read after it
            return {**_ms(lat), "answers_without_it": wrong,
                    "server_cpu_ms_per_round": _per(proc_cpu_s(pid) - cpu0, rounds)}

        if only_after:
            out["after_new_version"] = after()
            print(json.dumps(out), flush=True)
            return out
        cpu0 = proc_cpu_s(pid)
        cached = asyncio.run(map_readers(url, seconds, "map reads, nothing new"))
        out["cached"] = {**cached.summary(),
                         "server_cpu_ms_per_read": _per(proc_cpu_s(pid) - cpu0, cached.done)}
        out["after_new_version"] = after()
        cpu0 = proc_cpu_s(pid)
        mixed, written = asyncio.run(readers_with_writer(url, agents[2], pids, seconds))
        out["mixed"] = {**mixed.summary(), "versions_posted": written,
                        "server_cpu_pct": round(100 * (proc_cpu_s(pid) - cpu0)
                                                / (mixed.seconds + 0.5), 1)}
        for what, path, limit, headers in (("agents", "/api/v1/agents", 100, OP),
                                           ("places", "/api/v1/places", 50, OP)):
            lat, ids = page_through(url, path, limit, headers)
            out[f"pages_{what}"] = {**_ms(lat), "items": len(ids), "unique": len(set(ids)),
                                    "limit": limit}
        metrics = scrape(url)
        out["memory"] = {k: metrics.get(k) for k in (
            "process_resident_memory_bytes", "pike_map_cache_bytes", "pike_map_cache_max_bytes",
            "pike_state_store_agents")}
    print(json.dumps(out), flush=True)
    return out


def report_lines(r: dict[str, Any]) -> list[str]:
    """The markdown section for one ``run``'s figures."""
    mib = 1024 * 1024
    mem = r["memory"]
    c, a, m = r["cached"], r["after_new_version"], r["mixed"]
    worst = max(c["p99_ms"], a["p99_ms"], m["p99_ms"])
    return [
        f"### {r['backend']}: {r['agents']} agents, {r['places']} places × {r['versions']} "
        "versions",
        "",
        f"The building map: {r['map_places']} places laid, {r['map_cells']} cells, "
        f"{r['map_bytes'] / mib:.2f} MiB of JSON. The first read merges every place's newest "
        f"version from scratch: {r['first_map_s']:.2f} s ({r['first_map_server_cpu_s']:.2f} "
        "s of server CPU). Before the cache every read after any change paid such a merge, "
        "and every read loaded every version's cells.",
        "",
        "| GET /api/v1/map | reads | ok/s | p50 ms | p99 ms | max ms | server CPU |",
        "|---|---:|---:|---:|---:|---:|---|",
        f"| nothing new, {READERS} readers closed loop | {c['done']} | {c['ok_per_s']:.0f} | "
        f"{c['p50_ms']:.1f} | {c['p99_ms']:.1f} | - | {c['server_cpu_ms_per_read']:.1f} ms "
        "a read |",
        f"| the first read after a new version (one at a time) | {a['n']} | - | "
        f"{a['p50_ms']:.1f} | {a['p99_ms']:.1f} | {a['max_ms']:.1f} | "
        f"{a['server_cpu_ms_per_round']:.0f} ms a round (lease, post, release, read) |",
        f"| {READERS} readers while a version a second lands ({m['versions_posted']} posted) | "
        f"{m['done']} | {m['ok_per_s']:.0f} | {m['p50_ms']:.1f} | {m['p99_ms']:.1f} | - | "
        f"{m['server_cpu_pct']:.0f} % of a core |",
        "",
        "Server CPU is the process's own CPU time (/proc) over the row: what the work costs "
        "whatever share of the machine the process got; the latencies are what the loaded "
        "machine gave.",
        "",
        f"Every read after a new version held it ({a['answers_without_it']} of {a['n']} "
        f"did not). Target p99 < {MAP_P99_TARGET_MS:.0f} ms: "
        + ("met" if worst < MAP_P99_TARGET_MS else f"not met (worst row {worst:.0f} ms)")
        + ".",
        "",
        "| list, page by page | page size | pages | items (unique) | p50 ms | p99 ms |",
        "|---|---:|---:|---:|---:|---:|",
        *(f"| GET {path} | {p['limit']} | {p['n']} | {p['items']} ({p['unique']}) | "
          f"{p['p50_ms']:.1f} | {p['p99_ms']:.1f} |"
          for path, p in (("/api/v1/agents", r["pages_agents"]),
                          ("/api/v1/places", r["pages_places"]))),
        "",
        f"Memory after the runs (`/metrics`): the server process's resident set "
        f"{(mem['process_resident_memory_bytes'] or 0) / mib:.0f} MiB; the building map's "
        f"cache {(mem['pike_map_cache_bytes'] or 0) / mib:.1f} MiB of its "
        f"{(mem['pike_map_cache_max_bytes'] or 0) / mib:.0f} MiB budget "
        "(`PIKE_MAP_CACHE_MAX_BYTES`); states held in memory: "
        f"{mem['pike_state_store_agents']:.0f} agents (one entry an agent at most).",
        "",
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--places", type=int, default=200)
    parser.add_argument("--versions", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rounds", type=int, default=100)
    parser.add_argument("--postgres-url", default=None)
    parser.add_argument("--only-after-new-version", action="store_true",
                        help="only the first map and the reads after a new version (rows 1 "
                             "and 3): their figures as JSON, no report")
    args = parser.parse_args()
    new_loop_policy()
    shape = (args.agents, args.places, args.versions, args.seconds, args.rounds)
    only = args.only_after_new_version
    if args.postgres_url:
        with postgres_db(args.postgres_url) as url:
            r = run("postgres", url, *shape, only_after=only)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            r = run("sqlite", f"sqlite:///{tmp}/reads.sqlite3", *shape, only_after=only)
    if not only:
        print("\n".join(report_lines(r)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
