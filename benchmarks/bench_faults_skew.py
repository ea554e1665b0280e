"""Double holders with one server's clock 30 s ahead: two real ``pike serve`` processes on one
fresh Postgres database, the second under ``faketime +30s`` (Debian's libfaketime: every clock
the process reads, Python's included, runs 30 s ahead) or, where faketime is not installed,
with ``PIKE_CLOCK_OFFSET_S=30`` (every reading the process takes in a statement of its own).

Leases and reservations are short (token 4 s, reservation 3 s), so the 30 s skew is past both:
judged by its own clock the server ahead would take everything held for lapsed.

Per round, one agent takes a place's refinement token and a doorway's reservation through the
server whose clock is right; then ``--challengers`` agents claim both at once through the
server ahead (a barrier lines them up). A 201 while the first agent's grant is live is a
double holder. In ``--lapse-rounds`` of the rounds the challengers then keep claiming (every
50 ms) until one gets the reservation: how long after the holder's grant expired (the
database's clock, from the two grants' ``expires_at``) it was handed out. Negative would be a
double holder; it must be >= 0.

The control repeats the race with ``PIKE_CLOCK_SOURCE=process`` on both servers (each judges by
its own clock): there the skew does hand the held resources out, so the setup can see the
fault it measures.

    python benchmarks/bench_faults_skew.py [--rounds 40] [--challengers 8] [--lapse-rounds 5]

The table goes into docs/FAULTS.md through ``bench_faults.py`` (``run`` below); alone, this
prints it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_faults import FLEET_KEY, OP_KEY, pike_serve  # noqa: E402

from tests.server.conftest import PG_ENV, fresh_postgres  # noqa: E402

SKEW_S = 30
LEASE_TTL_S = 4.0
RESERVATION_TTL_S = 3.0
DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
#: wall-clock bound on waiting for a lapsed reservation to be handed out (a hang bound)
LAPSE_LIMIT_S = 60.0


@dataclass
class SkewResult:
    clock_source: str
    skew_by: str
    rounds: int
    claims: int
    double_holders: int
    #: seconds from the holder's expiry to the next grant, over the lapse rounds
    handout_after_s: list[float]


def _skewed(env: dict[str, str]) -> tuple[tuple[str, ...], dict[str, str], str]:
    """How the second server is put ahead: faketime when installed, else the offset."""
    faketime = shutil.which("faketime")
    if faketime:
        return (faketime, "-f", f"+{SKEW_S}s"), env, f"faketime -f +{SKEW_S}s"
    return (), {**env, "PIKE_CLOCK_OFFSET_S": str(SKEW_S)}, f"PIKE_CLOCK_OFFSET_S={SKEW_S}"


def _when(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def run(clock_source: str = "database", rounds: int = 40, challengers: int = 8,
        lapse_rounds: int = 5) -> SkewResult:
    """One race of ``rounds`` rounds with the second server ``SKEW_S`` ahead."""
    os.environ.setdefault(PG_ENV, DEFAULT_PG)
    env = {"PIKE_CLOCK_SOURCE": clock_source, "PIKE_LEASE_TTL_S": str(LEASE_TTL_S),
           "PIKE_RESERVATION_TTL_S": str(RESERVATION_TTL_S),
           # the race makes a burst of claims: well past the default limits, but no limit is
           # measured here
           "PIKE_RATE_PLACES_PER_MIN": "100000",
           "PIKE_RATE_REGISTRATIONS_PER_MIN": "100000"}
    wrap, ahead_env, skew_by = _skewed(env)
    with ExitStack() as stack:
        url = stack.enter_context(fresh_postgres())
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        right_url, _ = stack.enter_context(pike_serve(tmp / "right", url, env))
        ahead_url, _ = stack.enter_context(pike_serve(tmp / "ahead", url, ahead_env, wrap))
        right = stack.enter_context(httpx.Client(base_url=right_url, timeout=30))
        ahead = stack.enter_context(httpx.Client(base_url=ahead_url, timeout=30))
        op = {"Authorization": f"Bearer {OP_KEY}"}
        fleet = {"Authorization": f"Bearer {FLEET_KEY}"}
        heads = []
        for i in range(challengers + 1):
            r = right.post("/api/v1/agents", json={"name": f"agent{i}"}, headers=fleet)
            r.raise_for_status()
            heads.append({"Authorization": f"Bearer {r.json()['token']}"})
        holder, others = heads[0], heads[1:]
        doubles = claims = 0
        handouts: list[float] = []
        pool = stack.enter_context(ThreadPoolExecutor(challengers))
        for rnd in range(rounds):
            pid = right.post("/api/v1/places", json={"name": f"room{rnd}"},
                             headers=op).json()["id"]
            gid = right.post("/api/v1/gateways", headers=op, json={
                "place_a": pid, "x": 1.0, "y": 0.0, "width": 0.8}).json()["id"]
            lease = right.post(f"/api/v1/places/{pid}/lease", headers=holder)
            door = right.post(f"/api/v1/gateways/{gid}/reservation", headers=holder)
            assert lease.status_code == door.status_code == 201, (lease.text, door.text)
            barrier = threading.Barrier(challengers)

            def claim(h: dict[str, str], pid: int = pid, gid: int = gid,
                      barrier: threading.Barrier = barrier) -> list[int]:
                barrier.wait(30)
                return [ahead.post(p, headers=h).status_code for p in (
                    f"/api/v1/places/{pid}/lease", f"/api/v1/gateways/{gid}/reservation")]

            codes = [c for cs in pool.map(claim, others) for c in cs]
            claims += len(codes)
            doubles += codes.count(201)
            if rnd < lapse_rounds and clock_source == "database":
                expires = _when(door.json()["expires_at"])
                end = time.monotonic() + LAPSE_LIMIT_S
                while time.monotonic() < end:
                    r = ahead.post(f"/api/v1/gateways/{gid}/reservation", headers=others[0])
                    if r.status_code == 201:
                        granted = _when(r.json()["expires_at"]) - RESERVATION_TTL_S
                        handouts.append(granted - expires)
                        break
                    time.sleep(0.05)
    return SkewResult(clock_source, skew_by, rounds, claims, doubles, handouts)


def table(results: list[SkewResult]) -> list[str]:
    """Markdown rows for the results (the first line a header)."""
    lines = [
        "| leases judged by | second server ahead by | rounds | claims through it while held "
        "| double holders | a lapsed reservation handed out after its expiry (s, min / max) |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        judged = ("the database's clock, in the granting statement"
                  if r.clock_source == "database" else "each process's clock (control)")
        lapse = (f"{min(r.handout_after_s):+.3f} / {max(r.handout_after_s):+.3f} "
                 f"({len(r.handout_after_s)} rounds)" if r.handout_after_s else "-")
        lines.append(f"| {judged} | {r.skew_by} | {r.rounds} | {r.claims} | "
                     f"{r.double_holders} | {lapse} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--challengers", type=int, default=8)
    ap.add_argument("--lapse-rounds", type=int, default=5)
    args = ap.parse_args()
    results = [run("database", args.rounds, args.challengers, args.lapse_rounds),
               run("process", max(1, args.rounds // 4), args.challengers, 0)]
    print("\n".join(table(results)))  # noqa: T201 - the benchmark's answer


if __name__ == "__main__":
    main()
