"""A lean load generator: raw asyncio streams speaking HTTP/1.1 keep-alive, and websockets.

The server benchmark must measure the server, not its client: a general HTTP client (httpx)
spends more per request than the route it times. This one writes each request as prepared
bytes and reads the answer by its Content-Length, one connection per simulated agent, on uvloop
when available.

Two ways to drive it:

* ``closed``: every connection sends its next request as soon as the answer came (the most a
  server plus this client can do: the ceiling);
* ``paced``: every connection follows a fixed schedule (``rate_hz``), at most one request in
  flight; latency counts from the scheduled moment, so a server that falls behind is charged
  for the wait (no coordinated omission).

``python benchmarks/loadgen.py --serve-bare PORT`` runs a responder that answers every request
with a fixed 200 and does nothing else: against it, the generator's own ceiling shows.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import resource
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

try:
    import uvloop
except ImportError:  # pragma: no cover - plain asyncio then
    uvloop = None  # type: ignore[assignment]


def new_loop_policy() -> None:
    """uvloop for this process when installed."""
    if uvloop is not None:
        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())


def request_bytes(method: str, path: str, host: str, headers: dict[str, str] | None = None,
                  body: bytes = b"") -> bytes:
    """One HTTP/1.1 keep-alive request, ready to write."""
    lines = [f"{method} {path} HTTP/1.1", f"Host: {host}"]
    for k, v in (headers or {}).items():
        lines.append(f"{k}: {v}")
    if body or method in ("PUT", "POST"):
        lines.append("Content-Type: application/json")
        lines.append(f"Content-Length: {len(body)}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


class HttpConn:
    """One keep-alive connection."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    @classmethod
    async def open(cls, host: str, port: int) -> HttpConn:
        reader, writer = await asyncio.open_connection(host, port)
        return cls(reader, writer)

    async def send(self, raw: bytes) -> tuple[int, bytes]:
        """Write one request, read its answer: (status, body)."""
        self.writer.write(raw)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = 0
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.lower() == b"content-length":
                length = int(value)
                break
        body = await self.reader.readexactly(length) if length else b""
        return status, body

    def close(self) -> None:
        self.writer.close()


@dataclass
class Run:
    """What one run measured."""

    label: str
    seconds: float
    latencies_s: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    errors: int = 0
    client_cpu_s: float = 0.0

    @property
    def done(self) -> int:
        return len(self.latencies_s)

    @property
    def ok(self) -> int:
        return sum(n for s, n in self.statuses.items() if 200 <= s < 300)

    @property
    def per_s(self) -> float:
        return self.ok / self.seconds if self.seconds else 0.0

    def pct_ms(self, q: float) -> float:
        if not self.latencies_s:
            return float("nan")
        xs = sorted(self.latencies_s)
        return 1000.0 * xs[min(len(xs) - 1, int(q * len(xs)))]

    def summary(self) -> dict[str, Any]:
        return {"label": self.label, "seconds": round(self.seconds, 2), "done": self.done,
                "ok_per_s": round(self.per_s, 1), "p50_ms": round(self.pct_ms(0.50), 2),
                "p99_ms": round(self.pct_ms(0.99), 2), "errors": self.errors,
                "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
                "client_cpu_pct": round(100.0 * self.client_cpu_s / self.seconds, 1)
                if self.seconds else 0.0,
                # answers per CPU-second of the generator: its cost, whatever the machine's load
                "client_per_cpu_s": round(self.ok / self.client_cpu_s)
                if self.client_cpu_s > 0 else None}


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


#: one exchange on one connection: awaits the answer, returns the status
Exchange = Callable[[int], Awaitable[int]]


async def drive(label: str, n: int, exchange: Exchange, seconds: float,
                rate_hz: float | None, warmup_s: float = 0.5) -> Run:
    """``n`` workers each calling ``exchange(worker)``: as fast as answers come
    (``rate_hz`` None) or on a schedule of ``rate_hz`` each, for ``seconds`` after a warm-up."""
    run = Run(label, seconds)
    loop = asyncio.get_running_loop()
    start = loop.time() + warmup_s
    end = start + seconds

    async def worker(i: int) -> None:
        rng = random.Random(i)
        t_next = loop.time() + (rng.random() / rate_hz if rate_hz else 0.0)
        while True:
            if rate_hz:
                if t_next >= end:
                    return  # the schedule is over: no sleeping into the next slot (it would count)
                wait = t_next - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                sent = t_next  # latency from the schedule: waiting behind a slow server counts
                t_next += 1.0 / rate_hz
            else:
                sent = loop.time()
            if sent >= end:
                return
            try:
                status = await exchange(i)
            except (OSError, asyncio.IncompleteReadError, ValueError):
                if sent >= start:
                    run.errors += 1
                return
            if sent >= start:
                run.latencies_s.append(loop.time() - sent)
                run.statuses[status] = run.statuses.get(status, 0) + 1

    cpu0 = _cpu()
    await asyncio.gather(*(worker(i) for i in range(n)))
    # a server that fell behind answers after the window: the rate is over the time it took
    run.seconds = max(seconds, loop.time() - start)
    run.client_cpu_s = _cpu() - cpu0
    # the warm-up's CPU is in there too: charge it per second of the whole run
    run.client_cpu_s *= run.seconds / (run.seconds + warmup_s)
    return run


async def http_conns(host: str, port: int, n: int) -> list[HttpConn]:
    return list(await asyncio.gather(*(HttpConn.open(host, port) for _ in range(n))))


def http_exchange(conns: list[HttpConn], requests: list[bytes]) -> Exchange:
    """Worker i sends requests[i] on conns[i]."""
    async def one(i: int) -> int:
        return (await conns[i].send(requests[i]))[0]
    return one


def ws_exchange(sockets: list[Any], bodies: list[dict[str, Any]]) -> Exchange:
    """Worker i sends a state message with a fresh seq on sockets[i] and waits for its ack."""
    seqs = [0] * len(sockets)

    async def one(i: int) -> int:
        seqs[i] += 1
        ws = sockets[i]
        await ws.send(json.dumps({"type": "state", "seq": seqs[i], **bodies[i]}))
        while True:
            msg = json.loads(await ws.recv())
            if msg.get("type") == "ack" and msg.get("seq") == seqs[i]:
                return 200
            if msg.get("type") == "error":
                return 503 if msg.get("code") == "unavailable" else 422
    return one


# --- the bare responder (the generator's own ceiling) -----------------------------------------
_BARE = (b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 11\r\n\r\n"
         b'{"ok":true}')


async def _bare_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while True:
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n")[1:]:
                name, _, value = line.partition(b":")
                if name.lower() == b"content-length":
                    length = int(value)
            if length:
                await reader.readexactly(length)
            writer.write(_BARE)
    except (asyncio.IncompleteReadError, ConnectionError):
        writer.close()


async def serve_bare(port: int) -> None:
    """Answer every request on 127.0.0.1:port with a fixed 200 until killed."""
    server = await asyncio.start_server(_bare_client, "127.0.0.1", port, backlog=1024)
    async with server:
        await server.serve_forever()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serve-bare", type=int, metavar="PORT", required=True)
    args = ap.parse_args()
    new_loop_policy()
    asyncio.run(serve_bare(args.serve_bare))


if __name__ == "__main__":
    main()
