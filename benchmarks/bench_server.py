"""PIKE server load benchmark with a lean generator (``benchmarks/loadgen.py``).

In one run, on one machine:

1. the generator's own ceiling: as many requests as it can against a responder that does
   nothing (``loadgen.py --serve-bare``), so the rows below measure the server, not the client;
2. per backend (SQLite; Postgres with ``--postgres-url`` / ``PIKE_TEST_POSTGRES_URL``), one
   ``pike serve`` process: the no-op route's maximum rate, the state route's maximum rate
   (both closed loop), then N agents × 10 Hz over HTTP and over the websocket session (paced,
   latency from the schedule);
3. on Postgres, two ``pike serve`` processes: the state route's maximum rate through both, and
   how long an update posted to one takes to reach an operator's feed on the other;
4. reads at scale per backend (``bench_server_reads.py``): ``GET /api/v1/map`` from its cache
   with nothing new and after new versions, paged lists, the server's memory.

Everything it writes to ``docs/SERVER_BENCH.md`` is computed by this run (machine, load,
ratios, the command). Measured, never asserted.

    python benchmarks/bench_server.py [--seconds 5] [--agents 100] [--postgres-url URL]
        [--reads-agents 1000 --places 200 --versions 20 --rounds 100 | --no-reads] [--note TEXT]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import websockets
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

sys.path.insert(0, str(Path(__file__).resolve().parent))
from loadgen import (  # noqa: E402
    Run,
    drive,
    http_conns,
    http_exchange,
    new_loop_policy,
    request_bytes,
    ws_exchange,
)

from pike_server.services import TOUCH_INTERVAL_S  # noqa: E402
from pike_server.settings import mask_url  # noqa: E402
from shared.machine import describe  # noqa: E402

RATE_HZ = 10.0
TARGET_PER_S = 1000.0
OPERATOR_KEY = "bench-operator-key-0123456789"
FLEET_KEY = "bench-fleet-key-0123456789"
#: connections of a closed-loop (maximum rate) row
CLOSED_CONNS = 32
HERE = Path(__file__).resolve().parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _flush_interval_s() -> float:
    """The servers' default shortest gap between two state flushes (``pike_server.settings``)."""
    from pike_server.settings import Settings

    return float(Settings.model_fields["state_flush_interval_s"].default)


@contextmanager
def postgres_db(admin_url: str) -> Iterator[str]:
    name = f"pike_bench_{secrets.token_hex(4)}"
    engine = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


def _wait_up(url: str, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 90
    while True:
        if proc.poll() is not None:
            raise RuntimeError("pike serve exited")
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("pike serve did not start")
        time.sleep(0.1)


@contextmanager
def pike_serve(database_url: str, data_dir: Path, count: int = 1,
               extra_env: dict[str, str] | None = None) -> Iterator[list[tuple[str, int]]]:
    """``count`` ``pike serve`` processes on one database: [(url, pid)]."""
    env = {**os.environ, "PIKE_DATA_DIR": str(data_dir), "PIKE_OPERATOR_KEY": OPERATOR_KEY,
           "PIKE_FLEET_KEY": FLEET_KEY, "PIKE_AGENT_TIMEOUT_S": "600",
           # the benchmark registers its agents at once: past the default registration limit
           "PIKE_RATE_REGISTRATIONS_PER_MIN": "100000", **(extra_env or {})}
    script = Path(sys.executable).parent / "pike"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "pike_server.cli"]
    procs: list[subprocess.Popen[bytes]] = []
    out: list[tuple[str, int]] = []
    try:
        for _ in range(count):
            port = free_port()
            p = subprocess.Popen(
                [*cmd, "serve", "--database-url", database_url, "--port", str(port),
                 "--log-level", "warning"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            procs.append(p)
            out.append((f"http://127.0.0.1:{port}", p.pid))
            _wait_up(out[-1][0], p)
        yield out
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()


@contextmanager
def bare_responder() -> Iterator[tuple[int, int]]:
    port = free_port()
    p = subprocess.Popen([sys.executable, str(HERE / "loadgen.py"), "--serve-bare", str(port)])
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("bare responder did not start") from None
                time.sleep(0.05)
        yield port, p.pid
    finally:
        p.terminate()
        p.wait(10)


def register(url: str, n: int) -> list[tuple[int, str]]:
    """n agents, each heard from once (so the server knows them)."""
    agents = []
    with httpx.Client(base_url=url, timeout=30) as c:
        for i in range(n):
            r = c.post("/api/v1/agents", json={"name": f"bench{i}"},
                       headers={"Authorization": f"Bearer {FLEET_KEY}"})
            r.raise_for_status()
            agents.append((int(r.json()["id"]), str(r.json()["token"])))
    return agents


def _state_body(k: int) -> dict[str, Any]:
    return {"mode": "exploring", "x": 0.01 * k, "y": 1.0, "theta": 0.0}


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


async def _warm(urls: list[str], agents: list[tuple[int, str]]) -> None:
    """Each agent reports once through each server (its first report meets the database)."""
    for url in urls:
        conns = await http_conns("127.0.0.1", _port(url), 1)
        for aid, token in agents:
            await conns[0].send(_put_state(aid, token, 0))
        conns[0].close()


def _put_state(aid: int, token: str, k: int) -> bytes:
    return request_bytes("PUT", f"/api/v1/agents/{aid}/state", "127.0.0.1",
                         {"Authorization": f"Bearer {token}"},
                         json.dumps(_state_body(k)).encode())


async def closed_http(label: str, targets: list[tuple[str, bytes]], seconds: float) -> Run:
    """Closed loop: one connection per (url, request)."""
    conns = []
    for url, _ in targets:
        conns += await http_conns("127.0.0.1", _port(url), 1)
    try:
        return await drive(label, len(conns), http_exchange(conns, [r for _, r in targets]),
                           seconds, None)
    finally:
        for c in conns:
            c.close()


async def paced_http(label: str, url: str, agents: list[tuple[int, str]], seconds: float
                     ) -> Run:
    conns = await http_conns("127.0.0.1", _port(url), len(agents))
    try:
        reqs = [_put_state(aid, tok, 1) for aid, tok in agents]
        return await drive(label, len(agents), http_exchange(conns, reqs), seconds, RATE_HZ)
    finally:
        for c in conns:
            c.close()


async def ws_run(label: str, url: str, agents: list[tuple[int, str]], seconds: float,
                 rate_hz: float | None) -> Run:
    base = url.replace("http://", "ws://")
    sockets = []
    try:
        for aid, tok in agents:
            ws = await websockets.connect(f"{base}/api/v1/agents/{aid}/session",
                                          additional_headers={"Authorization": f"Bearer {tok}"},
                                          max_queue=None)
            sockets.append(ws)
        return await drive(label, len(agents),
                           ws_exchange(sockets, [_state_body(1) for _ in agents]),
                           seconds, rate_hz)
    finally:
        for ws in sockets:
            await ws.close()


async def cross_process(url_a: str, url_b: str, agent: tuple[int, str], samples: int
                        ) -> list[float]:
    """Seconds from an update's answer on A to its event on B's operator feed."""
    base_b = url_b.replace("http://", "ws://")
    conn = (await http_conns("127.0.0.1", _port(url_a), 1))[0]
    out: list[float] = []
    async with websockets.connect(f"{base_b}/api/v1/events", max_queue=None,
                                  additional_headers={"Authorization": f"Bearer {OPERATOR_KEY}"}
                                  ) as feed:
        await feed.recv()  # the snapshot
        aid, tok = agent
        for k in range(samples):
            x = 1000.0 + k
            body = json.dumps({"mode": "exploring", "x": x, "y": 0.0, "theta": 0.0}).encode()
            req = request_bytes("PUT", f"/api/v1/agents/{aid}/state", "127.0.0.1",
                                {"Authorization": f"Bearer {tok}"}, body)
            await conn.send(req)
            t0 = time.perf_counter()
            while True:
                msg = json.loads(await asyncio.wait_for(feed.recv(), 10))
                if msg.get("type") == "agent" and msg["agent"]["id"] == aid \
                        and msg["agent"]["x"] == x:
                    out.append(time.perf_counter() - t0)
                    break
            await asyncio.sleep(0.03)
    conn.close()
    return out


def metric_samples(url: str) -> list[Any]:
    """Every sample the server's ``/metrics`` shows now (name, labels, value)."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"{url}/metrics", timeout=30,
                     headers={"Authorization": f"Bearer {OPERATOR_KEY}"}).text
    return [smp for fam in text_string_to_metric_families(text) for smp in fam.samples]


def gc_state(url: str) -> dict[str, float]:
    """The server's full (generation 2) collections so far from its ``/metrics``: how many,
    their total pause, how many paused over 50 ms, the longest."""
    out = {"count": 0.0, "sum_s": 0.0, "upto_50ms": 0.0, "longest_s": 0.0}
    for smp in metric_samples(url):
        if smp.labels.get("generation") != "2":
            continue
        if smp.name == "pike_gc_pause_seconds_count":
            out["count"] = smp.value
        elif smp.name == "pike_gc_pause_seconds_sum":
            out["sum_s"] = smp.value
        elif smp.name == "pike_gc_pause_seconds_bucket" and smp.labels["le"] == "0.05":
            out["upto_50ms"] = smp.value
        elif smp.name == "pike_gc_pause_longest_seconds":
            out["longest_s"] = smp.value
    return out


def gc_delta(before: list[dict[str, float]], after: list[dict[str, float]]) -> dict[str, Any]:
    """What the servers' full collections did over a row (summed over the processes); the
    longest is known only when it set a new record in the row, else it is at most the
    record before it (``longest_ms_at_most``)."""
    n = sum(a["count"] - b["count"] for b, a in zip(before, after, strict=True))
    over = sum((a["count"] - a["upto_50ms"]) - (b["count"] - b["upto_50ms"])
               for b, a in zip(before, after, strict=True))
    new = [a["longest_s"] for b, a in zip(before, after, strict=True)
           if a["longest_s"] > b["longest_s"]]
    return {"gen2_collections": int(n),
            "gen2_pause_ms": round(1000 * sum(a["sum_s"] - b["sum_s"]
                                              for b, a in zip(before, after, strict=True)), 1),
            "gen2_over_50ms": int(over),
            "gen2_longest_ms": round(1000 * max(new), 1) if new else None,
            "gen2_longest_ms_at_most": round(1000 * max(b["longest_s"] for b in before), 1)}


async def rejoin_burst(url: str, agents: list[tuple[int, str]]) -> list[float]:
    """Every agent at once sends one report, each on its own connection: each one's latency
    (seconds). Run after a silence longer than ``TOUCH_INTERVAL_S``, after which the server
    checks each agent's token in the database again: a fleet back from a network outage, or
    agents that had stopped reporting."""
    conns = await http_conns("127.0.0.1", _port(url), len(agents))
    loop = asyncio.get_running_loop()

    async def one(i: int) -> float:
        aid, tok = agents[i]
        t0 = loop.time()
        status, _ = await conns[i].send(_put_state(aid, tok, 4))
        if not 200 <= status < 300:
            raise RuntimeError(f"a report after the silence was answered {status}")
        return loop.time() - t0

    try:
        return list(await asyncio.gather(*(one(i) for i in range(len(agents)))))
    finally:
        for c in conns:
            c.close()


def _row(run: Run, server_cpu_s: float | None, gc_row: dict[str, Any] | None = None,
         extra: dict[str, Any] | None = None) -> dict[str, Any]:
    row = run.summary()
    row["server_cpu_pct"] = (round(100.0 * server_cpu_s / (run.seconds + 0.5), 1)
                             if server_cpu_s is not None else None)
    # answers per CPU-second: what a core would carry; on a loaded machine the fairer
    # comparison (the rate above is whatever CPU share the processes got)
    busy = (server_cpu_s or 0.0) * run.seconds / (run.seconds + 0.5)
    row["server_per_cpu_s"] = round(run.ok / busy) if busy > 0 else None
    row["gc"] = gc_row
    row.update(extra or {})
    print(json.dumps(row), flush=True)
    return row


def _timed(servers: list[tuple[str, int]], coro: Any) -> tuple[Run, float, dict[str, Any]]:
    """Run ``coro``: its run, the servers' CPU seconds and full collections over it."""
    pids = [pid for _, pid in servers]
    gc_before = [gc_state(url) for url, _ in servers]
    before = sum(proc_cpu_s(p) for p in pids)
    run = asyncio.run(coro)
    cpu = sum(proc_cpu_s(p) for p in pids) - before
    return run, cpu, gc_delta(gc_before, [gc_state(url) for url, _ in servers])


def bench_backend(backend: str, database_url: str, seconds: float, n_agents: int
                  ) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp, pike_serve(database_url, Path(tmp)) as servers:
        (url, pid), = servers
        agents = register(url, n_agents)
        asyncio.run(_warm([url], agents))
        noop = request_bytes("GET", "/api/v1/noop", "127.0.0.1")
        tag = {"backend": backend, "processes": 1}
        run, cpu, gcd = _timed(servers, closed_http("noop max", [(url, noop)] * CLOSED_CONNS,
                                                    seconds))
        rows.append(_row(run, cpu, gcd, {**tag, "kind": "noop", "load": "closed"}))
        reqs = [(url, _put_state(aid, tok, 2)) for aid, tok in agents[:CLOSED_CONNS]]
        run, cpu, gcd = _timed(servers, closed_http("state max (http)", reqs, seconds))
        rows.append(_row(run, cpu, gcd, {**tag, "kind": "http", "load": "closed"}))
        run, cpu, gcd = _timed(servers, ws_run("state max (ws)", url, agents[:CLOSED_CONNS],
                                                seconds, None))
        rows.append(_row(run, cpu, gcd, {**tag, "kind": "ws", "load": "closed"}))
        # the closed rows used the first CLOSED_CONNS agents: every agent is silent here
        # for longer than TOUCH_INTERVAL_S, then all report at once (measured on its own);
        # the paced rows after it measure the steady state
        time.sleep(TOUCH_INTERVAL_S + 0.5)
        lat = asyncio.run(rejoin_burst(url, agents))
        rows.append({**tag, "kind": "rejoin", "load": "burst", "n": len(lat),
                     "p50_ms": round(1000 * _pct(lat, 0.5), 2),
                     "p99_ms": round(1000 * _pct(lat, 0.99), 2),
                     "max_ms": round(1000 * max(lat), 2)})
        print(json.dumps(rows[-1]), flush=True)
        run, cpu, gcd = _timed(servers, paced_http(f"{n_agents} × 10 Hz (http)", url,
                                                    agents, seconds))
        rows.append(_row(run, cpu, gcd, {**tag, "kind": "http", "load": "paced"}))
        run, cpu, gcd = _timed(servers, ws_run(f"{n_agents} × 10 Hz (ws)", url, agents,
                                                seconds, RATE_HZ))
        rows.append(_row(run, cpu, gcd, {**tag, "kind": "ws", "load": "paced"}))
    return rows


def bench_two(database_url: str, seconds: float) -> tuple[list[dict[str, Any]], list[float]]:
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp, \
            pike_serve(database_url, Path(tmp), 2) as servers:
        (url_a, pid_a), (url_b, pid_b) = servers
        agents = register(url_a, CLOSED_CONNS)
        asyncio.run(_warm([url_a, url_b], agents))
        reqs = [((url_a, url_b)[i % 2], _put_state(aid, tok, 3))
                for i, (aid, tok) in enumerate(agents)]
        run, cpu, gcd = _timed(servers, closed_http("state max, 2 processes", reqs, seconds))
        rows.append(_row(run, cpu, gcd, {"backend": "postgres", "processes": 2, "kind": "http",
                                    "load": "closed"}))
        lags = asyncio.run(cross_process(url_a, url_b, agents[0], 100))
    return rows, lags


def _commit() -> str:
    """The commit measured, and whether the server's code differed from it."""
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=HERE.parent, capture_output=True, text=True,
                              check=False).stdout.strip()
    head = git("rev-parse", "--short", "HEAD") or "an unknown commit"
    dirty = git("status", "--porcelain", "--", "pike_server", "shared", "benchmarks")
    return f"commit {head}" + (" with uncommitted changes to the server" if dirty else "")


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def target_lines(rows: list[dict[str, Any]], lags: list[float], reads: list[dict[str, Any]]
                 ) -> list[str]:
    """The issue's targets, each against this run's figure."""
    out = ["## The targets, against this run", "",
           "| target | this run | met |", "|---|---|---|"]

    def add(what: str, got: str, ok: bool) -> None:
        out.append(f"| {what} | {got} | {'yes' if ok else 'no'} |")

    def one(backend: str, kind: str, load: str) -> dict[str, Any] | None:
        return next((r for r in rows if r["backend"] == backend and r["processes"] == 1
                     and r["kind"] == kind and r["load"] == load), None)

    for backend in sorted({r["backend"] for r in rows}):
        noop = one(backend, "noop", "closed")
        for kind, name in (("http", "HTTP"), ("ws", "websocket")):
            paced = one(backend, kind, "paced")
            if paced is None or noop is None:
                continue
            add(f"{backend}, {name}: 1000 updates/s (100 × 10 Hz) at p99 < 50 ms",
                f"{paced['ok_per_s']:.0f}/s at p99 {paced['p99_ms']:.0f} ms",
                paced["ok_per_s"] >= 0.99 * TARGET_PER_S and paced["p99_ms"] < 50)
            closed = one(backend, kind, "closed")
            if closed is not None:
                ratio = closed["ok_per_s"] / noop["ok_per_s"]
                add(f"{backend}, {name}: the state route's maximum rate at least 0.5 of the "
                    "no-op route's", f"{ratio:.2f}", ratio >= 0.5)
    two = next((r for r in rows if r["processes"] == 2), None)
    single = one("postgres", "http", "closed")
    if two is not None and single is not None:
        ratio = two["ok_per_s"] / single["ok_per_s"]
        per_cpu = two["server_per_cpu_s"] / single["server_per_cpu_s"]
        add("two processes carry at least 1.6× one",
            f"{ratio:.2f}× on {os.cpu_count()} cores shared with the generator and Postgres "
            f"({per_cpu:.2f}× per server CPU-second)", ratio >= 1.6)
    if lags:
        p99 = 1000 * _pct(lags, 0.99)
        add("an update on process A in B's feed within 100 ms (p99)", f"{p99:.0f} ms",
            p99 < 100)
    for r in reads:
        worst = max(r["cached"]["p99_ms"], r["after_new_version"]["p99_ms"],
                    r["mixed"]["p99_ms"])
        add(f"{r['backend']}: GET /api/v1/map p99 < 100 ms at {r['places']} places",
            f"{worst:.0f} ms (worst row; {r['cached']['server_cpu_ms_per_read']:.1f} ms "
            "of server CPU a cached read)", worst < 100)
        pages = [(r["pages_agents"], r["agents"], "agents"), (r["pages_places"], r["places"],
                                                               "places")]
        add(f"{r['backend']}: lists page completely, without repeats",
            ", ".join(f"{p['unique']} distinct of {n} {what} in {p['items']} items"
                      for p, n, what in pages),
            all(p["items"] == p["unique"] == n for p, n, _ in pages))
        mem = r["memory"]
        add(f"{r['backend']}: memory reported and bounded",
            f"RSS {(mem['process_resident_memory_bytes'] or 0) / 2**20:.0f} MiB; map cache "
            f"{(mem['pike_map_cache_bytes'] or 0) / 2**20:.1f} of "
            f"{(mem['pike_map_cache_max_bytes'] or 0) / 2**20:.0f} MiB",
            mem["pike_map_cache_bytes"] is not None
            and mem["pike_map_cache_bytes"] <= (mem["pike_map_cache_max_bytes"] or 0))
    return [*out, ""]


def _gc_cells(g: dict[str, Any] | None) -> str:
    if not g:
        return "- | -"
    longest = (f"{g['gen2_longest_ms']:.0f}" if g["gen2_longest_ms"] is not None
               else f"≤ {g['gen2_longest_ms_at_most']:.0f}" if g["gen2_collections"] else "-")
    return f"{g['gen2_collections']} ({g['gen2_over_50ms']}) | {longest}"


def _ratio(x: float | None, y: float | None) -> str:
    return f"{x / y:.2f}" if x and y else "-"


def _fmt(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def write_report(path: Path, ceiling: dict[str, Any], rows: list[dict[str, Any]],
                 lags: list[float], seconds: float, command: str, load_start: str,
                 load_end: str, started: datetime, reads: list[dict[str, Any]] | None = None,
                 note: str = "") -> None:
    noop = {r["backend"]: r for r in rows if r["kind"] == "noop" and r["processes"] == 1}
    lines = [
        "# PIKE server benchmark",
        "",
        f"Measured {started:%Y-%m-%d %H:%M} UTC at {_commit()} on {describe()}. Load average "
        "(1, 5, 15 min) "
        f"at the start: {load_start}; at the end: {load_end}"
        + (f" — above half the {os.cpu_count()} cores: other work shared the machine, so "
           "every figure here is lower than on a quiet one."
           if float(load_start.split(",")[0]) > (os.cpu_count() or 1) * 0.5 else ".")
        + (f" {note}" if note else "")
        + " The load generator (one asyncio process on uvloop, `benchmarks/loadgen.py`) and "
        "the server processes share the machine.",
        "",
        f"Rerun: `{command}`",
        "",
        "## The generator's ceiling",
        "",
        f"Closed loop, {ceiling['conns']} keep-alive connections against a responder that "
        f"answers every request with a fixed 200 and does nothing else: "
        f"**{ceiling['ok_per_s']:.0f} requests/s** "
        f"({ceiling['ok_per_s'] / TARGET_PER_S:.1f}× the {TARGET_PER_S:.0f} updates/s target), "
        f"the generator at {ceiling['client_cpu_pct']:.0f} % of a core, "
        f"p50 {ceiling['p50_ms']:.2f} ms, p99 {ceiling['p99_ms']:.2f} ms. Per CPU-second of "
        f"its own the generator sends {ceiling['client_per_cpu_s']:.0f} requests "
        f"({ceiling['client_per_cpu_s'] / TARGET_PER_S:.1f}× the target): what it reaches "
        "with a core to itself; the rate above is bounded by the CPU share the two processes "
        "got.",
        "",
        "## One `pike serve` process",
        "",
        f"`closed`: {CLOSED_CONNS} connections, each sending again as soon as answered (the "
        "most the server does). `paced`: every agent one update every "
        f"{1000 / RATE_HZ:.0f} ms on its own connection, latency counted from the scheduled "
        "moment. `×noop` compares with the no-op route's closed-loop rate of the same "
        f"backend. Each row {seconds:g} s after 0.5 s warm-up. CPU: % of one core over the row. "
        "Full GCs: the server's generation-2 garbage collections during the row (from its "
        "`pike_gc_pause_seconds`), how many paused over 50 ms, and the longest (`≤ X`: "
        "no new record in the row, so at most the one before it).",
        "",
        "| backend | route | load | ok/s | ×noop | p50 ms | p99 ms | non-2xx | errors "
        "| server CPU % | per server CPU-s | ×noop per CPU-s | generator CPU % "
        "| full GCs (> 50 ms) | longest GC ms |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    names = {"noop": "GET /noop", "http": "PUT /agents/{id}/state",
             "ws": "state message on the session"}
    for r in rows:
        if r["processes"] != 1 or r["kind"] == "rejoin":
            continue
        base = noop[r["backend"]]["ok_per_s"]
        per_cpu = noop[r["backend"]]["server_per_cpu_s"]
        bad = sum(v for k, v in r["statuses"].items() if not k.startswith("2"))
        lines.append(
            f"| {r['backend']} | {names[r['kind']]} | {r['load']} | {r['ok_per_s']:.0f} | "
            f"{r['ok_per_s'] / base:.2f} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {bad} | "
            f"{r['errors']} | {_fmt(r['server_cpu_pct'], 0)} | "
            f"{_fmt(r['server_per_cpu_s'], 0)} | "
            f"{_ratio(r['server_per_cpu_s'], per_cpu)} | {r['client_cpu_pct']:.0f} | "
            f"{_gc_cells(r.get('gc'))} |")
    lines.append("")
    for backend in noop:
        closed = {r["kind"]: r for r in rows if r["backend"] == backend
                  and r["processes"] == 1 and r["load"] == "closed"}
        paced = {r["kind"]: r for r in rows if r["backend"] == backend
                 and r["processes"] == 1 and r["load"] == "paced"}
        base = closed["noop"]["ok_per_s"]
        per_cpu = closed["noop"]["server_per_cpu_s"]
        lines.append(
            f"- {backend}: state route at {closed['http']['ok_per_s'] / base:.2f} (HTTP) and "
            f"{closed['ws']['ok_per_s'] / base:.2f} (websocket) of the no-op route's maximum "
            f"rate, {_ratio(closed['http']['server_per_cpu_s'], per_cpu)} and "
            f"{_ratio(closed['ws']['server_per_cpu_s'], per_cpu)} of its answers per server "
            "CPU-second; "
            f"{paced['http']['label'].split(' (')[0]}: "
            f"{paced['http']['ok_per_s']:.0f}/s at p99 {paced['http']['p99_ms']:.1f} ms "
            f"(HTTP), {paced['ws']['ok_per_s']:.0f}/s at p99 {paced['ws']['p99_ms']:.1f} ms "
            "(websocket).")
        rejoin = next((r for r in rows if r["backend"] == backend and r["kind"] == "rejoin"),
                      None)
        if rejoin is not None:
            lines.append(
                f"- {backend}: {rejoin['n']} agents silent for over {TOUCH_INTERVAL_S:g} s "
                "(the server then checks each token in the database again) reporting all at "
                f"once, each on its own connection: p50 {rejoin['p50_ms']:.0f} ms, p99 "
                f"{rejoin['p99_ms']:.0f} ms, max {rejoin['max_ms']:.0f} ms. Measured before "
                "the paced rows, which so start from agents heard from lately (the steady "
                "state they measure).")
    two = [r for r in rows if r["processes"] == 2]
    if two:
        one = next(r for r in rows if r["backend"] == "postgres" and r["processes"] == 1
                   and r["kind"] == "http" and r["load"] == "closed")
        t = two[0]
        xs = sorted(lags)
        lines += [
            "",
            "## Two `pike serve` processes on one Postgres",
            "",
            f"State route, closed loop, {CLOSED_CONNS} connections split between the two: "
            f"{t['ok_per_s']:.0f}/s ({t['ok_per_s'] / one['ok_per_s']:.2f}× one process), "
            f"p99 {t['p99_ms']:.1f} ms, servers at {_fmt(t['server_cpu_pct'], 0)} % of a core "
            f"together, generator at {t['client_cpu_pct']:.0f} % (all on "
            f"{os.cpu_count()} cores).",
            "",
            f"Per CPU-second of the servers' own, the two answer {t['server_per_cpu_s']:.0f} "
            f"updates, {t['server_per_cpu_s'] / one['server_per_cpu_s']:.2f}× one process's "
            f"{one['server_per_cpu_s']:.0f}: what each process costs does not grow with a "
            "second one. The rate above is bounded by the cores the servers get: the two "
            f"servers, the generator and Postgres share {os.cpu_count()} cores here, while one "
            "process alone had a core to itself. With a core for each server, two would carry "
            f"about {2 * t['server_per_cpu_s'] / one['server_per_cpu_s']:.2f}× one (an "
            "estimate from the per-CPU-second figures, not a measurement).",
            "",
            f"An update answered by process A reaches an operator's feed on process B "
            f"(flush, then NOTIFY, then B reads the agent): {len(xs)} updates, "
            f"p50 {1000 * xs[len(xs) // 2]:.0f} ms, "
            f"p99 {1000 * xs[min(len(xs) - 1, int(0.99 * len(xs)))]:.0f} ms, "
            f"max {1000 * xs[-1]:.0f} ms (a flush begins as soon as an update is pending, at "
            f"most every {1000 * _flush_interval_s():.0f} ms: `state_flush_interval_s`, "
            "the default)."
            if xs else "No cross-process sample came back.",
        ]
    lines += ["", *target_lines(rows, lags, reads or [])]
    if reads:
        from bench_server_reads import report_lines

        lines += ["", "## Reads at scale: the building map, paged lists, memory", "",
                  "One `pike serve` process; `benchmarks/bench_server_reads.py` (called by this "
                  "run) seeds the library, then reads it over HTTP with the same generator.", ""]
        for r in reads:
            lines += report_lines(r)
    lines += ["", "Raw rows:", "", "```json",
              json.dumps({"ceiling": ceiling, "rows": rows,
                          "cross_process_s": [round(x, 4) for x in lags],
                          "reads": reads or []}, indent=1),
              "```", ""]
    path.write_text("\n".join(lines))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--agents", type=int, default=100)
    parser.add_argument("--postgres-url", default=os.environ.get("PIKE_TEST_POSTGRES_URL"))
    parser.add_argument("--out", default=str(HERE.parent / "docs" / "SERVER_BENCH.md"))
    parser.add_argument("--reads-agents", type=int, default=1000)
    parser.add_argument("--places", type=int, default=200)
    parser.add_argument("--versions", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=100,
                        help="new versions posted, each followed by a map read")
    parser.add_argument("--no-reads", action="store_true", help="skip the reads at scale")
    parser.add_argument("--note", default="",
                        help="what else ran on the machine, said in the report")
    args = parser.parse_args()
    new_loop_policy()
    started = datetime.now(UTC)
    load_start = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    command = f"python benchmarks/bench_server.py --seconds {args.seconds:g} --agents {args.agents}"
    if args.no_reads:
        command += " --no-reads"
    else:
        command += (f" --reads-agents {args.reads_agents} --places {args.places} "
                    f"--versions {args.versions} --rounds {args.rounds}")
    if args.postgres_url:
        command += f" --postgres-url {shlex.quote(mask_url(args.postgres_url))}"
    with bare_responder() as (port, _pid):
        req = request_bytes("GET", "/", "127.0.0.1")
        run = asyncio.run(closed_http("generator ceiling",
                                      [(f"http://127.0.0.1:{port}", req)] * CLOSED_CONNS,
                                      args.seconds))
        ceiling = {**run.summary(), "conns": CLOSED_CONNS}
        print(json.dumps(ceiling), flush=True)
    rows: list[dict[str, Any]] = []
    lags: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        rows += bench_backend("sqlite", f"sqlite:///{tmp}/bench.sqlite3", args.seconds,
                              args.agents)
    if args.postgres_url:
        with postgres_db(args.postgres_url) as url:
            rows += bench_backend("postgres", url, args.seconds, args.agents)
        with postgres_db(args.postgres_url) as url:
            two, lags = bench_two(url, args.seconds)
            rows += two
    else:
        print("no --postgres-url / PIKE_TEST_POSTGRES_URL: Postgres skipped")
    reads: list[dict[str, Any]] = []
    if not args.no_reads:
        from bench_server_reads import run as run_reads

        shape = (args.reads_agents, args.places, args.versions, args.seconds, args.rounds)
        with tempfile.TemporaryDirectory() as tmp:
            reads.append(run_reads("sqlite", f"sqlite:///{tmp}/reads.sqlite3", *shape))
        if args.postgres_url:
            with postgres_db(args.postgres_url) as url:
                reads.append(run_reads("postgres", url, *shape))
    load_end = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    write_report(Path(args.out), ceiling, rows, lags, args.seconds, command, load_start,
                 load_end, started, reads, args.note)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
