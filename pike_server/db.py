"""Engines, sessions and migrations for SQLite and Postgres.

SQLite: every transaction starts with ``BEGIN IMMEDIATE`` so writers are serialised by the
database itself (WAL journal, a busy timeout instead of "database is locked").
Postgres (psycopg 3): READ COMMITTED; exclusivity comes from conditional UPDATEs and row locks.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, Float, cast, create_engine, event, extract, func, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.sql.elements import ColumnElement

log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"
_MIGRATION_LOCK_ID = 0x50494B45  # "PIKE": serialises two servers migrating one Postgres


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets immediate transactions, WAL and a busy timeout."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database
        if database and database != ":memory:" and not database.startswith("file:"):
            _private_file(Path(database).expanduser())
        engine = create_engine(
            parsed,
            connect_args={"check_same_thread": False, "timeout": 30},
            pool_size=8,
            max_overflow=32,
        )
        _make_sqlite_immediate(engine)
        return engine
    if parsed.get_backend_name() == "postgresql" and parsed.get_driver_name() in ("", "psycopg2"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    return create_engine(parsed, pool_size=10, max_overflow=40, pool_pre_ping=True)


def _private_file(path: Path) -> None:
    """The SQLite file (and its WAL and shared-memory files, which SQLite creates with the
    database file's mode) readable by this user only: 0600, created so if it is new."""
    path.parent.mkdir(parents=True, exist_ok=True)
    os.close(os.open(path, os.O_RDWR | os.O_CREAT, 0o600))
    for p in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
        if p.exists() and p.stat().st_mode & 0o077:
            os.chmod(p, 0o600)


def _make_sqlite_immediate(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # Take transaction control from the sqlite3 module so BEGIN IMMEDIATE is ours.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA busy_timeout=30000")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")


#: The database server's own clock in epoch seconds, as an SQL expression: put into the very
#: statement that decides by it (a grant's ``WHERE expires_at <= now``), it is read by the
#: database at the moment it decides, under the row lock, whatever the server process's
#: clock says and however long the process took between statements.
DATABASE_NOW: ColumnElement[float] = cast(extract("epoch", func.clock_timestamp()), Float)


class DatabaseClock:
    """The database server's clock (Postgres). Called, it reads the time in a statement of
    its own (for what is shown, logged or stamped); ``sql`` is the same clock inside a
    statement (for what is decided). ``offset_s`` moves only the called reading: a fault
    to inject (a server process whose own idea of the time is off), which no decision made
    by ``sql`` sees."""

    sql = DATABASE_NOW

    def __init__(self, engine: Engine, offset_s: float = 0.0) -> None:
        self._engine = engine
        self._offset_s = offset_s
        self._read = select(DATABASE_NOW)

    def __call__(self) -> float:
        with self._engine.connect() as conn:
            return float(conn.execute(self._read).scalar_one()) + self._offset_s


def database_clock(engine: Engine, offset_s: float = 0.0) -> DatabaseClock | None:
    """The database server's clock (Postgres), so that every server process on one database
    judges leases by one clock; None for SQLite, where the one process that writes the file
    has the only clock there is."""
    if engine.dialect.name != "postgresql":
        return None
    return DatabaseClock(engine, offset_s)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions that keep loaded rows usable after commit."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One session in one transaction: committed on success, rolled back on any error."""
    with factory() as session, session.begin():
        yield session


def alembic_config() -> Config:
    """The Alembic configuration of ``migrations/``."""
    cfg = Config(str(MIGRATIONS_DIR / "alembic.ini"))
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def _run_alembic(engine: Engine, fn: Any, revision: str) -> None:
    cfg = alembic_config()
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _MIGRATION_LOCK_ID})
        cfg.attributes["connection"] = conn
        fn(cfg, revision)


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema up to ``revision`` (idempotent; safe with two servers starting)."""
    _run_alembic(engine, command.upgrade, revision)


def downgrade(engine: Engine, revision: str = "base") -> None:
    """Take the schema down to ``revision``."""
    _run_alembic(engine, command.downgrade, revision)


def current_revision(engine: Engine) -> str | None:
    """The schema's revision, or None before the first migration."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision() -> str | None:
    """The newest revision in ``migrations/``."""
    return ScriptDirectory.from_config(alembic_config()).get_current_head()
