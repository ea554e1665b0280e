"""PIKE's rules as plain functions (paper section 2.4): commands, agent liveness, tokens.

Nothing here touches the network or the database; times are float seconds from an injected
clock. The lease rule itself (the earliest live claim wins, a grant's fencing number only grows)
is enforced by the database in ``services`` with one conditional UPDATE, so that it holds
across several server processes.
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

Clock = Callable[[], float]
Command = Literal["pause", "resume", "halt"]
Commanded = Literal["running", "paused", "halted"]

#: what each command sets the commanded state to.
COMMAND_STATE: dict[str, Commanded] = {"pause": "paused", "resume": "running", "halt": "halted"}
#: the command an agent is told on (re)connect for its current commanded state.
STATE_COMMAND: dict[str, Command] = {"paused": "pause", "running": "resume", "halted": "halt"}

MODES = ("exploring", "navigating", "refining", "idle")
TOKEN_PREFIX = "pka_"


@dataclass(frozen=True)
class CommandOutcome:
    """The commanded state after a command; ``changed`` is False when it was already so."""

    state: Commanded
    version: int
    changed: bool


def apply_command(current: str, version: int, command: Command) -> CommandOutcome:
    """Commands are idempotent: repeating one changes nothing, so the version stays."""
    target = COMMAND_STATE[command]
    if current == target:
        return CommandOutcome(target, version, False)
    return CommandOutcome(target, version + 1, True)


def resume_refused(current: str, command: Command) -> bool:
    """A halted agent's mode has ended and it holds nothing: *resume* would promise work
    that nobody gave it. Only a new order takes a halted agent back to work."""
    return current == "halted" and command == "resume"


def is_lost(last_seen: float | None, now: float, timeout_s: float) -> bool:
    """An agent silent for longer than the timeout is lost."""
    return last_seen is None or now - last_seen > timeout_s


def shown_state(commanded: str, last_seen: float | None, now: float, timeout_s: float) -> str:
    """running / paused / halted, or lost for a silent agent that was not halted."""
    if commanded != "halted" and is_lost(last_seen, now, timeout_s):
        return "lost"
    return commanded


def new_token() -> str:
    """A fresh agent token (256 random bits)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """What the database keeps of a token; tokens are random, so one SHA-256 suffices."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def to_datetime(t: float | None) -> datetime | None:
    """Epoch seconds as an aware UTC datetime."""
    return None if t is None else datetime.fromtimestamp(t, tz=UTC)
