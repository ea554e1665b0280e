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
