"""Fixtures for every test directory: the database backends a DB-backed test runs on."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.server.conftest import fresh_postgres

# The suite builds hundreds of apps in one process: a started app freezes the heap out of the
# full collections (``Settings.gc_freeze``), which would keep every earlier app's cycles. The
# tests that check the freeze turn it on for their app.
os.environ.setdefault("PIKE_GC_FREEZE", "0")


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The database URL of one test, on each backend in turn (Postgres from
    ``PIKE_TEST_POSTGRES_URL``; without it the Postgres case skips, saying so)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'pike.sqlite3'}"
    else:
        with fresh_postgres() as url:
            yield url
