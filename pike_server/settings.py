"""The server's settings (``PIKE_*`` environment variables or flags), and its generated keys.

When ``PIKE_OPERATOR_KEY`` / ``PIKE_FLEET_KEY`` are unset, a first start generates strong keys
and keeps them in ``<data dir>/keys.json`` (mode 0600), where later starts and the ``pike`` CLI
find them again.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

log = logging.getLogger(__name__)

KEYS_FILE = "keys.json"
_MIN_KEY_LEN = 16
_WEAK_KEYS = {"changeme", "secret", "password", "operator", "fleet", "admin", "test"}


def default_data_dir() -> Path:
    """``$XDG_DATA_HOME/pike`` or ``~/.local/share/pike``."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "pike"


class Settings(BaseSettings):
    """Everything the server reads from its environment; validated once, in ``create_app``."""

    model_config = SettingsConfigDict(env_prefix="PIKE_", extra="ignore")

    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default: SQLite file pike.sqlite3 in data_dir"
    )
    data_dir: Path = Field(default_factory=default_data_dir)
    operator_key: str | None = None
    fleet_key: str | None = None
    #: development mode allows short keys (tests); never for a real fleet.
    dev: bool = False
    agent_timeout_s: float = Field(default=30.0, gt=0, le=86400)
    lease_ttl_s: float = Field(default=30.0, gt=0, le=3600)
    reservation_ttl_s: float = Field(default=15.0, gt=0, le=3600)
    #: how often a websocket session looks in the database for changes made by other processes.
    poll_interval_s: float = Field(default=1.0, gt=0, le=60)
    #: an operator event feed without events gets a fresh snapshot this often.
    events_resync_s: float = Field(default=5.0, gt=0, le=3600)
    max_body_bytes: int = Field(default=8 * 1024 * 1024, gt=1024, le=1 << 30)
    max_map_cells: int = Field(default=4_000_000, gt=0, le=100_000_000)
    max_map_side: int = Field(default=4000, gt=0, le=100_000)
    #: the map library's resolution: uploads at another one are resampled to it.
    map_resolution_m: float = Field(default=0.1, ge=0.01, le=1.0)
    #: how far from its frame's origin a place's map and its gateways may reach (metres).
    max_place_extent_m: float = Field(default=100.0, gt=0, le=10_000)
    #: the most cells the building map may hold; a place that would stretch it further is
    #: left out of it (with a warning) instead.
    max_building_cells: int = Field(default=4_000_000, gt=0, le=100_000_000)
    #: the most bytes the building map's cache may hold (prepared place maps and the last
    #: answer); past it the cache keeps only the answer and the next change merges in full.
    map_cache_max_bytes: int = Field(default=256 * 1024 * 1024, ge=1 << 20, le=1 << 36)
    #: once started, keep the heap built so far (every module imported, the app) out of the
    #: garbage collector's full collections (``gc.freeze``): walking it held every request
    #: for tens of milliseconds (``docs/SERVER_BENCH.md``, the full-GC column). Off for a
    #: process that builds many apps (the test suite): each app's cycles would be kept.
    gc_freeze: bool = True
    #: the shortest time between two flushes of agents' newest states (taken in memory,
    #: written to the database in one batch, ``pike_server.live``): an update that finds no
    #: flush begun for this long is written, and other server processes told, at once; those
    #: arriving sooner wait for the rest of it and go in one batch. So it bounds the flushes a
    #: second under load, what a crash can lose (about this long of acknowledged updates), and
    #: how long, besides the flush itself, other processes may wait to see an update. 50 ms:
    #: at 1,000 updates/s on Postgres, 20 ms (50 flushes a second, each with its NOTIFY) took
    #: the websocket row to a full core and p99 82 ms in benchmarks/bench_server.py; 50 ms
    #: kept it at 15 ms with the other process's feed at p99 50 ms (target 100 ms).
    state_flush_interval_s: float = Field(default=0.05, ge=0.0, le=3600)
    #: the most HTTP requests in flight at once; past it the server answers 503 with
    #: Retry-After at once instead of queueing without bound.
    max_in_flight: int = Field(default=256, ge=1, le=100_000)
    #: live events between server processes on one Postgres (LISTEN/NOTIFY); off: each
    #: process's feeds see other processes' changes only in their periodic snapshots.
    fanout: bool = True
    apply_migrations: bool = True
    #: how long an agent's token works from its registration or its last rotation
    agent_token_ttl_s: float = Field(default=30 * 86400.0, gt=0, le=10 * 365 * 86400.0)
    #: rate limits and quotas, per credential (the fleet key, the operator key, each agent's
    #: token) and per minute; over one a request is answered 429 with Retry-After. Counted in
    #: the database: they hold across every server process on it (``limits.SharedLimiter``).
    rate_registrations_per_min: int = Field(default=60, ge=1, le=1_000_000)
    rate_places_per_min: int = Field(default=120, ge=1, le=1_000_000)
    rate_map_versions_per_min: int = Field(default=600, ge=1, le=1_000_000)
    rate_map_bytes_per_min: int = Field(default=256 * 1024 * 1024, ge=1024, le=1 << 40)
    #: failed authentications per client address and minute; past it every request from
    #: that address that carries a key is refused (429) unchecked until the bucket refills.
    #: Counted in each server process (no database write per guess): with N processes an
    #: address is slowed down after at most N times this.
    rate_auth_failures_per_min: int = Field(default=30, ge=1, le=1_000_000)
    #: whose clock decides when leases and reservations lapse and agents are lost:
    #: ``database`` (Postgres: the database server's, one clock for every server process;
    #: SQLite: this process's) or ``process`` (this process's, even on Postgres).
    clock_source: Literal["database", "process"] = "database"
    #: seconds added to this process's own clock: a fault to inject in tests (a server whose
    #: clock is off); with ``clock_source=database`` on Postgres it changes no lease.
    clock_offset_s: float = Field(default=0.0, ge=-86400, le=86400)

    @field_validator("operator_key", "fleet_key")
    @classmethod
    def _blank_is_unset(cls, v: str | None) -> str | None:
        return v or None

    @property
    def effective_database_url(self) -> str:
        """The configured URL, or the SQLite file in the data directory."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.data_dir / 'pike.sqlite3'}"

    def masked(self) -> dict[str, Any]:
        """The settings as shown at start: secrets and URL passwords masked."""
        out: dict[str, Any] = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if name in ("operator_key", "fleet_key"):
                value = "***" if value else None
            elif name == "database_url" and value:
                value = mask_url(value)
            out[name] = str(value) if isinstance(value, Path) else value
        return out


def mask_url(url: str) -> str:
    """The URL with its password replaced by ***."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # an unparsable URL is reported later by the engine
        return "<unparsable url>"


def _check_key(name: str, key: str, dev: bool) -> None:
    if dev:
        return
    if len(key) < _MIN_KEY_LEN or key.lower() in _WEAK_KEYS:
        raise ValueError(
            f"PIKE_{name.upper()} is too weak (at least {_MIN_KEY_LEN} characters, not a "
            "default word); leave it unset to have a strong one generated"
        )


def read_stored_keys(data_dir: Path) -> dict[str, str]:
    """The keys kept in the data directory, or {} when there are none."""
    path = data_dir / KEYS_FILE
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return {k: v for k, v in raw.items() if isinstance(k, str) and isinstance(v, str)}


def resolve_keys(settings: Settings) -> tuple[str, str]:
    """The operator and fleet keys: configured, stored, or generated now and stored (0600)."""
    operator, fleet = settings.operator_key, settings.fleet_key
    if operator:
        _check_key("operator_key", operator, settings.dev)
    if fleet:
        _check_key("fleet_key", fleet, settings.dev)
    if operator and fleet:
        return _distinct(operator, fleet)
    stored = read_stored_keys(settings.data_dir)
    changed = False
    if not operator:
        operator = stored.get("operator_key")
        if not operator:
            operator = stored["operator_key"] = "pko_" + secrets.token_urlsafe(32)
            changed = True
    if not fleet:
        fleet = stored.get("fleet_key")
        if not fleet:
            fleet = stored["fleet_key"] = "pkf_" + secrets.token_urlsafe(32)
            changed = True
    if changed:
        path = settings.data_dir / KEYS_FILE
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            json.dump(stored, fh, indent=2)
        os.chmod(path, 0o600)
        log.warning("generated keys stored in %s (mode 0600)", path)
    else:
        log.info("keys read from %s", settings.data_dir / KEYS_FILE)
    return _distinct(operator, fleet)


def _distinct(operator: str, fleet: str) -> tuple[str, str]:
    """The two keys, unless they are one (every robot would then be the operator)."""
    if operator == fleet:
        raise ValueError("PIKE_OPERATOR_KEY and PIKE_FLEET_KEY are the same key: every robot "
                         "would be the operator; give them different values (or leave one "
                         "unset to have it generated)")
    return operator, fleet
