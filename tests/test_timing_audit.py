"""No test asserts on wall time: every wall-clock use in tests/ is a hang bound, a poll, a
check switched off, or read by hand with its reason (``benchmarks/grep_timing.py``, which
writes the table in docs/TESTING.md)."""

from __future__ import annotations

from pathlib import Path

from tests.bench_module import load_benchmark

grep_timing = load_benchmark("grep_timing")

PLANTED = '''
import threading
import time

HANG_S = 60.0


def test_speed(ev: threading.Event, t: threading.Thread) -> None:
    t0 = time.monotonic()
    time.sleep(0.2)
    elapsed = time.monotonic() - t0
    assert elapsed < 0.5
    assert ev.wait(2.0)
    assert ev.wait(HANG_S)
    t.join(timeout=1)
    print("".join(["a", "b"]))
    while not ev.is_set():
        time.sleep(0.01)
    for _ in range(3):
        time.sleep(0.5)  # three sleeps, then a look: a timing
    assert ev.is_set()
    # wall-clock: a fake device's pace, nothing asserted on it
    time.sleep(0.3)
    config = {"answer_timeout_s": 0.3, "lease_ttl_s": HANG_S}
'''


def test_the_scan_flags_wall_clock_assertions_and_passes_hang_bounds(tmp_path: Path) -> None:
    # a file made for the purpose: what each line is, is known by construction
    (tmp_path / "test_planted.py").write_text(PLANTED)
    hits, _ = grep_timing.scan(tmp_path)
    verdict = {h.line: h.verdict for h in hits}
    lines = PLANTED.splitlines()

    def at(fragment: str) -> str:
        return verdict.get(next(k + 1 for k, s in enumerate(lines) if fragment in s), "none")

    assert at("t0 = time.monotonic()") == "unreviewed"
    assert at("time.sleep(0.2)") == "unreviewed"  # a sleep that is not a poll
    assert at("elapsed = ") == "unreviewed"
    assert at("ev.wait(2.0)") == "unreviewed"  # under the floor: a timing, not a hang bound
    assert at("ev.wait(HANG_S)") == "hang bound"
    assert at("t.join(timeout=1)") == "unreviewed"
    assert at('"".join') == "none"  # a string's join is no wait
    assert at("time.sleep(0.01)") == "poll"
    assert at("time.sleep(0.5)") == "unreviewed"  # a for loop that never breaks waits for nothing
    assert at("time.sleep(0.3)") == "reviewed"  # its reason stands just above it
    assert at('"answer_timeout_s": 0.3') == "unreviewed"  # a limit in a settings dict


#: Timers, and waits reached through aliases and relative imports: a helper module beside the
#: test (``helpers.py``), imported as a module and by name, under its own name and another.
HELPERS = '''
import threading

HANG_S = 60.0
SHORT_S = 0.5


def wait_until(ev: threading.Event, timeout: float = 60.0) -> bool:
    return ev.wait(timeout)
'''

PLANTED_IMPORTS = '''
import asyncio as aio
import threading
import threading as th
import time as clock
from datetime import datetime as dt
from threading import Timer
from time import monotonic
from time import sleep as nap

from . import helpers
from . import helpers as h
from .helpers import HANG_S as LONG
from .helpers import wait_until as until

pause = clock.sleep


def test_imports(ev: threading.Event) -> None:
    threading.Timer(0.5, ev.set).start()
    Timer(0.25, ev.set).start()
    th.Timer(helpers.HANG_S, ev.set).start()
    nap(0.2)
    clock.sleep(0.1)
    started = monotonic()
    stamp = dt.now()
    assert until(ev, 1.0)
    assert helpers.wait_until(ev, 2.0)
    assert h.wait_until(ev, h.HANG_S)
    assert ev.wait(helpers.SHORT_S)
    assert ev.wait(LONG)
    while not ev.is_set():
        nap(0.01)
    pause(0.3)
    print(started, stamp)


async def test_async(ev: threading.Event) -> None:
    await aio.sleep(0.2)
'''


def test_the_scan_sees_timers_and_waits_through_aliases_and_relative_imports(
        tmp_path: Path) -> None:
    (tmp_path / "helpers.py").write_text(HELPERS)
    (tmp_path / "test_imports.py").write_text(PLANTED_IMPORTS)
    hits, _ = grep_timing.scan(tmp_path)
    verdict = {h.line: h.verdict for h in hits if h.path == "test_imports.py"}
    lines = PLANTED_IMPORTS.splitlines()

    def at(fragment: str) -> str:
        return verdict.get(next(k + 1 for k, s in enumerate(lines) if fragment in s), "none")

    assert at("threading.Timer(0.5") == "unreviewed"  # ev.set runs 0.5 wall seconds later
    assert at("Timer(0.25") == "unreviewed"  # the same, imported by name
    assert at("th.Timer(helpers.HANG_S") == "hang bound"  # a module alias; a helper's constant
    assert at("nap(0.2)") == "unreviewed"  # time.sleep under another name
    assert at("clock.sleep(0.1)") == "unreviewed"  # the time module under another name
    assert at("started = monotonic()") == "unreviewed"
    assert at("stamp = dt.now()") == "unreviewed"
    assert at("until(ev, 1.0)") == "unreviewed"  # a helper's wait, renamed, with 1 s
    assert at("helpers.wait_until(ev, 2.0)") == "unreviewed"  # through ``from . import``
    assert at("h.wait_until(ev, h.HANG_S)") == "hang bound"
    assert at("ev.wait(helpers.SHORT_S)") == "unreviewed"  # 0.5 s, read from the helper
    assert at("ev.wait(LONG)") == "hang bound"  # 60 s under another name
    assert at("nap(0.01)") == "poll"
    assert at("pause(0.3)") == "unreviewed"  # a sleep assigned another name
    assert at("aio.sleep(0.2)") == "unreviewed"


def test_no_wall_clock_use_in_tests_is_left_unreviewed() -> None:
    hits, _ = grep_timing.scan()  # (review entries gone stale are listed in the doc only)
    bad = [f"tests/{h.path}:{h.line}: {h.what}: {h.source} ({h.reason})"
           for h in hits if h.verdict == "unreviewed"]
    assert not bad, (
        "wall-clock uses with no verdict: make each a hang bound (>= HANG_FLOOR_S) or an "
        "event wait, or say why it is no timing in a '# wall-clock: ...' comment on or just "
        "above the line (benchmarks/grep_timing.py):\n" + "\n".join(bad))
