"""Settings and keys: generated once, kept with mode 0600, weak keys refused."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from pike_server.settings import KEYS_FILE, Settings, resolve_keys


def test_first_start_generates_strong_keys_kept_0600(tmp_path: Path) -> None:
    s = Settings(data_dir=tmp_path / "d")
    op, fleet = resolve_keys(s)
    path = tmp_path / "d" / KEYS_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(op) > 40 and len(fleet) > 40 and op != fleet
    assert json.loads(path.read_text()) == {"operator_key": op, "fleet_key": fleet}
    assert resolve_keys(Settings(data_dir=tmp_path / "d")) == (op, fleet)


def test_configured_keys_win_and_weak_ones_are_refused(tmp_path: Path) -> None:
    s = Settings(data_dir=tmp_path, operator_key="o" * 20, fleet_key="f" * 20)
    assert resolve_keys(s) == ("o" * 20, "f" * 20)
    assert not (tmp_path / KEYS_FILE).exists()
    with pytest.raises(ValueError, match="too weak"):
        resolve_keys(Settings(data_dir=tmp_path, operator_key="changeme"))
    assert resolve_keys(Settings(data_dir=tmp_path, operator_key="dev", fleet_key="dev2",
                                 dev=True)) == ("dev", "dev2")


def test_settings_come_from_pike_env_and_mask_secrets(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PIKE_DATABASE_URL", "postgresql+psycopg://u:hunter2@db/pike")
    monkeypatch.setenv("PIKE_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("PIKE_OPERATOR_KEY", "x" * 20)
    monkeypatch.setenv("PIKE_FLEET_KEY", "y" * 20)
    monkeypatch.setenv("PIKE_LEASE_TTL_S", "12")
    s = Settings()
    assert s.data_dir == tmp_path and s.lease_ttl_s == 12
    shown = json.dumps(s.masked())
    assert "hunter2" not in shown and "x" * 20 not in shown and "***" in shown


def test_default_database_is_sqlite_in_the_data_dir(tmp_path: Path) -> None:
    assert Settings(data_dir=tmp_path).effective_database_url == (
        f"sqlite:///{tmp_path / 'pike.sqlite3'}")
