"""Recorded Pioneer sessions (``../shared/reference/amrisim``, from the repository root): where
they are, and their packets. The recordings are used from there, never copied."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]


def recordings_dir() -> Path:
    """``$AIKE_AMRISIM_DIR``, or ``../shared/reference/amrisim`` beside the repository."""
    env = os.environ.get("AIKE_AMRISIM_DIR")
    return Path(env) if env else REPO / ".." / "shared" / "reference" / "amrisim"


def need_recordings() -> Path:
    """The recordings folder, or skip the test saying where it was looked for."""
    d = recordings_dir()
    if not (d / "amrisim_pion1x_scripted.jsonl").is_file():
        pytest.skip(f"the AMRISim recordings are not at {d} (set AIKE_AMRISIM_DIR)")
    return d


def records(path: Path) -> Iterator[dict[str, Any]]:
    """Every line of a recorded ``.jsonl`` session."""
    with path.open(encoding="utf-8") as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def session_files() -> list[str]:
    """Names of the recorded sessions (for parametrize; empty when absent)."""
    d = recordings_dir()
    return sorted(p.name for p in d.glob("*.jsonl")) if d.is_dir() else []


def replay_into_emulator(emu: Any, lines: list[dict[str, Any]]) -> tuple[list, list, list]:
    """Send a recorded session's commands to a stepped emulator, stepping it once per SIP the
    recording has (and once per 0.1 s of any longer gap, as the simulator updates), and
    decode what it answers: (SIPs, SIMSTATs, SIP index at each command)."""
    from aike_agent.robot.pioneer import protocol as p

    link = emu.connect_memory()
    reader = p.PacketReader()
    sips: list = []
    stats: list = []
    at_command: list[int] = []
    last_t: float | None = None

    def tick(t: float) -> None:
        nonlocal last_t
        emu.step()
        last_t = t
        for payload in reader.feed(emu.take(link)):
            if payload[0] in p.SIP_TYPES:
                sips.append(p.parse_sip(payload))
            elif payload[0] == p.SIMSTAT_PACKET:
                stats.append(p.parse_simstat(payload))

    for rec in lines:
        if rec["dir"] == "to_robot":
            emu.feed(link, bytes.fromhex(rec["hex"]))
            at_command.append(len(sips))
        elif rec["dir"] == "from_robot" and rec.get("name") != "SIMSTAT":
            while last_t is not None and rec["t"] - last_t > 0.15:
                tick(last_t + 0.1)
            tick(rec["t"])
    return sips, stats, at_command
