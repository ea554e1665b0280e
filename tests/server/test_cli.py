"""The ``pike`` operator CLI against a live server, and its one-line failures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from pike_server.cli import main
from shared.grid import OccupancyGrid
from tests.server.conftest import OPERATOR_KEY, TestClient, ThreadServer, free_port, register


def _pike(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture
def fleet(live_server: ThreadServer) -> dict[str, int]:
    with TestClient(live_server.app) as c:
        a = register(c, "alpha")
        register(c, "beta")
        op = {"Authorization": f"Bearer {OPERATOR_KEY}"}
        pid = c.post("/api/v1/places", json={"name": "hall", "flags": ["elevator"]},
                     headers=op).json()["id"]
        f = c.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
        grid = OccupancyGrid.unknown(3, 4)
        grid.data[0, 0] = 1.0
        c.post(f"/api/v1/places/{pid}/maps", json={**grid.to_wire(), "fencing": f},
               headers=a.headers)
    return {"alpha": a.id, "place": pid}


def test_cli_lists_and_commands_the_fleet(live_server: ThreadServer, fleet: dict[str, int],
                                          capsys: pytest.CaptureFixture[str],
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    base = ("--url", live_server.url, "--key", OPERATOR_KEY)
    code, out, _ = _pike(capsys, *base, "agents")
    assert code == 0 and "alpha" in out and "beta" in out and "running" in out
    code, out, _ = _pike(capsys, *base, "places")
    assert code == 0 and "hall" in out and "alpha" in out and "elevator" in out
    code, out, _ = _pike(capsys, *base, "leases")
    assert code == 0 and "place" in out and "alpha" in out
    code, out, _ = _pike(capsys, *base, "pause", "alpha")
    assert code == 0 and "paused" in out
    code, out, _ = _pike(capsys, *base, "pause", "alpha")
    assert code == 0 and "already" in out
    code, out, _ = _pike(capsys, *base, "halt", "--all")
    assert code == 0 and "2 agents" in out
    code, _, err = _pike(capsys, *base, "resume", "nobody")
    assert code == 1 and "no agent named 'nobody'" in err
    code, _, err = _pike(capsys, *base, "resume")
    assert code == 2 and "--all" in err


def test_cli_exports_ros_and_png(live_server: ThreadServer, fleet: dict[str, int],
                                 capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PIKE_URL", live_server.url)
    monkeypatch.setenv("PIKE_OPERATOR_KEY", OPERATOR_KEY)
    code, _, _ = _pike(capsys, "map", "export", "hall", "--format", "ros", "--out",
                       str(tmp_path))
    assert code == 0
    doc = yaml.safe_load((tmp_path / "hall.yaml").read_text())
    assert doc["image"] == "hall.pgm" and doc["resolution"] == pytest.approx(0.1)
    assert (tmp_path / "hall.pgm").read_bytes().startswith(b"P5")
    code, _, _ = _pike(capsys, "map", "export", f"#{fleet['place']}", "--format", "png",
                       "--out", str(tmp_path / "png"))
    assert code == 0 and (tmp_path / "png" / "hall.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_finds_the_key_in_the_data_dir(live_server: ThreadServer, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "keys.json").write_text(json.dumps({"operator_key": OPERATOR_KEY}))
    code, out, _ = _pike(capsys, "--url", live_server.url, "--data-dir", str(tmp_path),
                         "agents")
    assert code == 0 and "0 agents" in out


def test_cli_says_one_line_when_server_down_or_key_wrong(live_server: ThreadServer,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    code, _, err = _pike(capsys, "--url", f"http://127.0.0.1:{free_port()}", "--key", "k",
                         "agents")
    assert code == 1 and "is `pike serve` running?" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = _pike(capsys, "--url", live_server.url, "--key", "wrong-key", "agents")
    assert code == 1 and "refused the operator key" in err
    assert len(err.strip().splitlines()) == 1


def test_cli_db_upgrade_reports_the_revision(db_url: str, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _pike(capsys, "db", "upgrade", "--database-url", db_url, "--data-dir",
                         str(tmp_path))
    from pike_server import db

    assert code == 0 and f"revision {db.head_revision()} (head {db.head_revision()})" in out


def test_a_plugin_imported_first_does_not_hide_the_builtin_commands() -> None:
    from pike_server import cli

    saved = dict(cli._SUBCOMMANDS)
    try:
        cli._SUBCOMMANDS.clear()
        cli.register_subcommand("extra", "a plugin", lambda p: None, lambda a: 0)
        parser = cli.build_parser()
        assert parser.parse_args(["agents"]).command == "agents"
        assert parser.parse_args(["extra"]).command == "extra"
    finally:
        cli._SUBCOMMANDS.clear()
        cli._SUBCOMMANDS.update(saved)


def test_cli_never_takes_a_name_for_an_id_and_gives_orders(
        live_server: ThreadServer, fleet: dict[str, int], capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    base = ("--url", live_server.url, "--key", OPERATOR_KEY)
    alpha = fleet["alpha"]
    code, _, err = _pike(capsys, *base, "halt", str(alpha))  # a bare argument is a name
    assert code == 1 and f"no agent named '{alpha}'" in err
    code, out, _ = _pike(capsys, *base, "halt", f"#{alpha}")
    assert code == 0 and "alpha: halted" in out
    code, _, err = _pike(capsys, *base, "resume", "alpha")
    assert code == 1 and "halted" in err and "pike order alpha" in err
    code, _, err = _pike(capsys, *base, "halt", "#x")
    assert code == 2 and "#3" in err
    code, _, err = _pike(capsys, *base, "order", "alpha", "navigate")
    assert code == 2 and "--goal" in err
    code, out, _ = _pike(capsys, *base, "order", "alpha", "navigate", "--goal", "hall")
    assert code == 0 and "navigate hall" in out and "running" in out  # the order lifted halt
    code, out, _ = _pike(capsys, *base, "order", "alpha", "refine", "--goal",
                         f"#{fleet['place']}")
    assert code == 0 and "order 2: refine hall" in out
    code, _, err = _pike(capsys, *base, "order", "#999", "explore")
    assert code == 1 and "no agent with id 999" in err
    code, _, err = _pike(capsys, *base, "order", "alpha", "refine", "--goal", "nowhere")
    assert code == 1 and "no place named 'nowhere'" in err and "Traceback" not in err
