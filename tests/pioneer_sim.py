"""``aike pioneer-sim`` in a subprocess for tests that drive it as a user does."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

AIKE = [sys.executable, "-m", "aike_agent.cli"]


@contextmanager
def pioneer_sim(world: str) -> Iterator[str]:
    """The emulator serving ``world`` (time scale 20, no noise): its URL while the block runs."""
    sim = subprocess.Popen(
        [*AIKE, "pioneer-sim", "--world", world, "--port", "0", "--time-scale", "20",
         "--noise", "none"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert sim.stdout is not None
        url = None
        killer = threading.Timer(30.0, sim.kill)  # a hung start fails the test
        killer.start()
        try:
            for line in sim.stdout:
                if line.startswith("listening "):
                    url = line.split()[1]
                    break
        finally:
            killer.cancel()
        assert url is not None, "pioneer-sim did not start"
        yield url
    finally:
        sim.terminate()
        sim.wait(timeout=10)
        if sim.stdout is not None:
            sim.stdout.close()
