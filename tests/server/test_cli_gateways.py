"""``pike gateways`` lists gateways by state as the dashboard shows them (unexplored, reserved
by whom, linked, impassable and why), filters the impassable ones, and clears one's failed
crossings so the fleet tries it again; bad references are one-line errors."""

from __future__ import annotations

import pytest

from tests.server.conftest import OP, OPERATOR_KEY, TestClient, ThreadServer, register
from tests.server.test_cli_places import _pike


def test_gateways_by_state_impassable_why_and_cleared(
        live_server: ThreadServer, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    with TestClient(live_server.app) as c:
        a = register(c, "walker")
        hall = c.post("/api/v1/places", json={"name": "hall"}, headers=OP).json()["id"]
        room = c.post("/api/v1/places", json={"name": "room-2"}, headers=OP).json()["id"]
        made = [c.post("/api/v1/gateways", json=body, headers=a.headers).json()["id"] for body in (
            {"place_a": hall, "x": 1.0, "y": 0.0, "width": 0.9},
            {"place_a": hall, "x": 3.0, "y": 0.0, "width": 0.8},
            {"place_a": hall, "x": 5.0, "y": 0.0, "width": 1.0, "place_b": room,
             "x_b": 0.0, "y_b": 0.0},
        )]
        shut, held, linked = made
        r = c.post(f"/api/v1/gateways/{shut}/failures", json={"reason": "no doorway felt"},
                   headers=a.headers)
        assert r.status_code == 201, r.text
        assert c.post(f"/api/v1/gateways/{held}/reservation", headers=a.headers).status_code == 201
    base = ("--url", live_server.url, "--key", OPERATOR_KEY)
    code, out, err = _pike(capsys, *base, "gateways")
    assert code == 0, err
    rows = {line.split()[1]: line for line in out.splitlines() if line.split()[1:2]
            and line.split()[1].isdigit()}
    assert "impassable: no doorway felt" in rows[str(shut)] and "walker" in rows[str(shut)]
    assert "reserved by walker" in rows[str(held)]
    assert "linked" in rows[str(linked)] and "room-2" in rows[str(linked)]
    code, out, _ = _pike(capsys, *base, "gateways", "--impassable")
    assert code == 0 and "1 gateways" in out and "no doorway felt" in out, out
    code, out, err = _pike(capsys, *base, "gateways", "clear", f"#{shut}")
    assert code == 0 and "cleared; it is unexplored" in out, (out, err)
    code, out, _ = _pike(capsys, *base, "gateways", "--impassable")
    assert "0 gateways" in out, out
    code, _, err = _pike(capsys, *base, "gateways", "clear", "#999")
    assert code == 1 and "999" in err and "Traceback" not in err, err
    code, _, err = _pike(capsys, *base, "gateways", "clear", "#x")
    assert code == 2 and "an id is #" in err, err
    code, _, err = _pike(capsys, *base, "gateways", "clear")
    assert code == 2 and "name the gateway" in err, err
