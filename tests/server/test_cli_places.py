"""``pike agents`` names the place each agent is in, as the dashboard does, and ``pike rename``
renames a place by name or #ID."""

from __future__ import annotations

import pytest

from pike_server.cli import main
from tests.server.conftest import OP, OPERATOR_KEY, TestClient, ThreadServer, register


def _pike(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_agents_show_their_place_by_name_and_rename_works(
        live_server: ThreadServer, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    with TestClient(live_server.app) as c:
        a = register(c, "walker")
        pid = c.post("/api/v1/places", json={"name": "aike-1-4"}, headers=OP).json()["id"]
        c.put(f"/api/v1/agents/{a.id}/state",
              json={"mode": "exploring", "place_id": pid, "x": 1.0, "y": 2.0, "theta": 0.0},
              headers=a.headers)
    base = ("--url", live_server.url, "--key", OPERATOR_KEY)
    code, out, _ = _pike(capsys, *base, "agents")
    assert code == 0 and "aike-1-4" in out, out
    code, out, err = _pike(capsys, *base, "rename", "aike-1-4", "room-4")
    assert code == 0 and "aike-1-4 -> room-4" in out, (out, err)
    code, out, _ = _pike(capsys, *base, "agents")
    assert "room-4" in out and "aike-1-4" not in out, out
    code, out, _ = _pike(capsys, *base, "rename", f"#{pid}", "hall-4")
    assert code == 0 and "room-4 -> hall-4" in out
    code, _, err = _pike(capsys, *base, "rename", "nowhere", "x")
    assert code == 1 and "no place named 'nowhere'" in err
    code, _, err = _pike(capsys, *base, "rename", "hall-4", "has space")
    assert code == 1 and "name" in err and "Traceback" not in err
