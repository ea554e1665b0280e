"""The ``pike`` command: run the server, migrate its database, and operate a running fleet.

::

    pike serve [--database-url URL] [--host 127.0.0.1] [--port 8000] [--data-dir DIR]
    pike db upgrade [--database-url URL]
    pike agents | places | leases
    pike pause|resume|halt NAME|#ID|--all
    pike order NAME|#ID explore | navigate --goal PLACE | refine [--goal PLACE]
    pike rename PLACE|#ID NEW_NAME
    pike map export PLACE|#ID --format ros|png --out DIR

An agent or place is named by its name; an id is written ``#3``. A bare argument is always a
name (agents cannot be named with digits alone, so ``1`` is never taken for an id).

Client commands find the server at ``--url`` / ``PIKE_URL`` (default http://127.0.0.1:8000) and
the operator key in ``--key`` / ``PIKE_OPERATOR_KEY`` / the data directory's ``keys.json``.
Failures are one line on stderr: exit 1 when the server is down or refuses the key, 2 for bad
arguments.

More subcommands plug in with :func:`register_subcommand` from a module listed in
``PLUGIN_MODULES`` (``pike_server.demo`` provides ``pike demo`` once it exists).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from shared.errors import Forbidden, NotAuthorized, NotFound, PikeError, ServerUnavailable

log = logging.getLogger(__name__)

DEFAULT_URL = "http://127.0.0.1:8000"
#: modules imported by ``main`` that may add subcommands (missing ones are skipped).
PLUGIN_MODULES = ("pike_server.demo",)

# soft_wrap: a line piped to a file or another program is not broken at 80 columns
out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)


class CliError(Exception):
    """One line for the user; ``status`` is the exit code."""

    def __init__(self, message: str, status: int = 1) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Subcommand:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int | None]


_SUBCOMMANDS: dict[str, Subcommand] = {}


def register_subcommand(name: str, help: str, configure: Callable[[argparse.ArgumentParser], None],
                        run: Callable[[argparse.Namespace], int | None]) -> None:
    """Add ``pike NAME``: ``configure`` adds its arguments, ``run`` gets the parsed namespace.

    ``run`` may raise :class:`CliError` (one line, exit status) or any ``PikeError``.
    """
    _SUBCOMMANDS[name] = Subcommand(name, help, configure, run)


# --- server-side commands ---------------------------------------------------------------------
def _settings(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError

    from pike_server.settings import Settings

    overrides: dict[str, Any] = {}
    if getattr(args, "database_url", None):
        overrides["database_url"] = args.database_url
    if getattr(args, "data_dir", None):
        overrides["data_dir"] = Path(args.data_dir)
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise CliError(f"bad setting PIKE_{str(first['loc'][0]).upper()}: {first['msg']}",
                       2) from None


def _data_dir_option(p: argparse.ArgumentParser) -> None:
    # SUPPRESS keeps `pike --data-dir X serve` working (no None default overwriting it).
    p.add_argument("--data-dir", default=argparse.SUPPRESS, help="PIKE data directory")


def _configure_serve(p: argparse.ArgumentParser) -> None:
    _data_dir_option(p)
    p.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in the data dir)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--log-level", default="info",
                   choices=["critical", "error", "warning", "info", "debug"])
    p.add_argument("--workers", type=int, default=1,
                   help="server processes on this port (on Postgres they share live events)")


def _serve(args: argparse.Namespace) -> int:
    import uvicorn
    from sqlalchemy.exc import SQLAlchemyError

    from pike_server.app import create_app

    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not 0 < args.port < 65536:
        raise CliError(f"--port {args.port} is not a port", 2)
    settings = _settings(args)
    try:
        app = create_app(settings)
    except ValueError as exc:
        raise CliError(str(exc), 2) from None
    except SQLAlchemyError as exc:
        raise CliError(f"cannot open the database: {type(exc).__name__}: "
                       f"{str(exc).splitlines()[0]}") from None
    base = f"http://{args.host}:{args.port}"
    out.print(f"PIKE on {base}: dashboard {base}/ , API docs {base}/docs ; operator and fleet "
              f"keys in {settings.data_dir / 'keys.json'} unless set in the environment",
              markup=False, highlight=False, soft_wrap=True)
    if args.workers != 1:
        return _serve_workers(args, settings, app)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level,
                ws="websockets-sansio", lifespan="on")
    return 0


def _serve_workers(args: argparse.Namespace, settings: Any, app: Any) -> int:
    """``--workers N``: N processes on one port, each building its app from the environment
    (this process migrated the schema and settled the keys first, so they find both)."""
    import uvicorn

    if not 1 < args.workers <= 64:
        raise CliError(f"--workers {args.workers}: give 1 to 64", 2)
    app.state.pike.engine.dispose()  # the workers open their own
    if app.state.pike.engine.dialect.name != "postgresql":
        log.warning("--workers on SQLite: each worker's live feeds see the others' changes "
                    "only in their periodic snapshots (Postgres shares live events)")
    os.environ["PIKE_DATABASE_URL"] = settings.effective_database_url
    os.environ["PIKE_DATA_DIR"] = str(settings.data_dir)
    uvicorn.run("pike_server.app:create_app", factory=True, workers=args.workers,
                host=args.host, port=args.port, log_level=args.log_level,
                ws="websockets-sansio", lifespan="on")
    return 0


def _configure_db(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["upgrade", "current"])
    _data_dir_option(p)
    p.add_argument("--database-url", help="SQLAlchemy URL (default: from PIKE_* settings)")


def _db(args: argparse.Namespace) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from pike_server import db

    settings = _settings(args)
    try:
        engine = db.make_engine(settings.effective_database_url)
    except SQLAlchemyError as exc:
        raise CliError(f"bad database URL: {str(exc).splitlines()[0]}", 2) from None
    try:
        if args.action == "upgrade":
            db.upgrade(engine)
        out.print(f"schema at revision {db.current_revision(engine)} "
                  f"(head {db.head_revision()})")
    except SQLAlchemyError as exc:
        raise CliError(f"database error: {str(exc).splitlines()[0]}") from None
    finally:
        engine.dispose()
    return 0


# --- client commands ---------------------------------------------------------------------------
def _operator_key(args: argparse.Namespace) -> str:
    from pike_server.settings import default_data_dir, read_stored_keys

    key = args.key or os.environ.get("PIKE_OPERATOR_KEY")
    if key:
        return str(key)
    data_dir = Path(args.data_dir or os.environ.get("PIKE_DATA_DIR") or default_data_dir())
    stored = read_stored_keys(data_dir).get("operator_key")
    if not stored:
        raise CliError(f"no operator key: pass --key, set PIKE_OPERATOR_KEY, or run where "
                       f"{data_dir / 'keys.json'} is readable")
    return stored


def _client(args: argparse.Namespace) -> Any:
    from aike_agent.client import PikeClient

    url = args.url or os.environ.get("PIKE_URL") or DEFAULT_URL
    return PikeClient(url, _operator_key(args), timeout=args.timeout)


def _ago(stamp: str | None) -> str:
    if not stamp:
        return "-"
    seconds = (datetime.now(UTC) - datetime.fromisoformat(stamp)).total_seconds()
    if seconds < 0:
        return f"in {-seconds:.0f}s"
    return f"{seconds:.0f}s ago" if seconds < 120 else f"{seconds / 60:.0f}m ago"


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


_STATE_STYLE = {"running": "green", "paused": "yellow", "halted": "red", "lost": "magenta"}


def _configure_agents(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="?", choices=["list", "revoke"], default="list",
                   help="list (default), or revoke one agent's token (401 for it after)")
    p.add_argument("agent", nargs="?", help="for revoke: the agent's name, or #ID")


def _agents(args: argparse.Namespace) -> int:
    if getattr(args, "action", "list") == "revoke":
        if not args.agent:
            raise CliError("pike agents revoke: name the agent (NAME or #ID)", 2)
        with _client(args) as c:
            agent = _find(c.agents(), args.agent, "agent")
            c.request("POST", f"/agents/{agent['id']}/revoke")
        out.print(f"{agent['name']} (#{agent['id']}): token revoked; what it held is free",
                  markup=False, highlight=False)
        return 0
    with _client(args) as c:
        agents = c.agents()
        places = {p["id"]: p["name"] for p in c.places()}
    table = Table(title=f"{len(agents)} agents")
    for col in ("id", "name", "state", "mode", "place", "x", "y", "theta", "last seen"):
        table.add_column(col, justify="right" if col in ("id", "x", "y", "theta") else "left")
    for a in agents:
        style = _STATE_STYLE.get(a["state"], "")
        table.add_row(str(a["id"]), a["name"], f"[{style}]{a['state']}[/]", a["mode"],
                      _place_label(a["place_id"], places), _num(a["x"]), _num(a["y"]),
                      _num(a["theta"]), _ago(a["last_seen"]))
    out.print(table)
    return 0


def _place_label(place_id: int | None, names: dict[int, str]) -> str:
    """A place as the dashboard shows it: its name (``#ID`` if it has gone)."""
    if place_id is None:
        return "-"
    return names.get(place_id, f"#{place_id}")


def _configure_rename(p: argparse.ArgumentParser) -> None:
    p.add_argument("place", help="the place: its name, or #ID")
    p.add_argument("name", help="its new name (letters, digits, - _ . :)")


def _rename(args: argparse.Namespace) -> int:
    with _client(args) as c:
        place = _find(c.places(), args.place, "place")
        renamed = c.rename_place(place["id"], args.name)
    out.print(f"place #{renamed['id']}: {place['name']} -> {renamed['name']}", markup=False,
              highlight=False)
    return 0


def _places(args: argparse.Namespace) -> int:
    with _client(args) as c:
        places = c.places()
    table = Table(title=f"{len(places)} places")
    for col in ("id", "name", "maps", "refined by", "token expires", "flags", "gps"):
        table.add_column(col)
    for p in places:
        lease = p.get("lease") or {}
        gps = p.get("gps")
        table.add_row(str(p["id"]), p["name"], str(p["latest_version"] or "-"),
                      lease.get("holder_name") or "-", _ago(lease.get("expires_at")),
                      ", ".join(p["flags"]) or "-",
                      f"{gps['lat']:.5f}, {gps['lon']:.5f}" if gps else "-")
    out.print(table)
    return 0


def _configure_gateways(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="?", choices=["list", "clear"], default="list",
                   help="list (default), or clear one gateway's failed crossings so the "
                        "fleet tries it again")
    p.add_argument("gateway", nargs="?", help="for clear: the gateway's #ID")
    p.add_argument("--impassable", action="store_true",
                   help="list only the gateways agents could not cross")


def _gateway_state(g: dict[str, Any]) -> str:
    """What the dashboard shows for a gateway: linked, reserved by whom, impassable and
    why, or unexplored."""
    held = g.get("reservation") or {}
    if held.get("holder") is not None:
        return f"reserved by {held.get('holder_name') or '#' + str(held['holder'])}"
    if g.get("impassable"):
        return f"impassable: {g.get('impassable_reason') or '-'}"
    return "linked" if g.get("place_b") is not None else "unexplored"


def _gateways(args: argparse.Namespace) -> int:
    if args.action == "clear":
        if not args.gateway:
            raise CliError("pike gateways clear: name the gateway (#ID)", 2)
        gid = _ref(args.gateway if args.gateway.startswith("#") else f"#{args.gateway}")
        with _client(args) as c:
            g = c.clear_gateway_failures(int(gid))
        out.print(f"gateway #{g['id']}: failed crossings cleared; it is {_gateway_state(g)}",
                  markup=False, highlight=False)
        return 0
    with _client(args) as c:
        gateways = c.gateways(impassable=True if args.impassable else None)
        places = {p["id"]: p["name"] for p in c.places()}
    table = Table(title=f"{len(gateways)} gateways")
    for col in ("id", "between", "width", "state", "failed by"):
        table.add_column(col, justify="right" if col in ("id", "width") else "left")
    for g in gateways:
        between = (f"{_place_label(g['place_a'], places)} - "
                   f"{_place_label(g['place_b'], places) if g['place_b'] else '?'}")
        failed = ", ".join(f"{f['agent']} ({_ago(f['at'])})" for f in g.get("failures") or [])
        table.add_row(str(g["id"]), between, _num(g["width"]), _gateway_state(g),
                      failed or "-")
    out.print(table)
    return 0


def _leases(args: argparse.Namespace) -> int:
    with _client(args) as c:
        leases = c.leases()
    table = Table(title=f"{len(leases)} live leases")
    for col in ("kind", "on", "holder", "fencing", "expires"):
        table.add_column(col)
    for x in leases:
        table.add_row(x["kind"], str(x["resource_id"]), x["holder_name"] or str(x["holder"]),
                      str(x["fencing"]), _ago(x["expires_at"]))
    out.print(table)
    return 0


def _ref(text: str) -> int | str:
    """``#3`` -> the id 3; anything else is a name, as written."""
    if text.startswith("#"):
        digits = text[1:]
        if not digits.isdigit() or not 1 <= int(digits) < 2**31:
            raise CliError(f"{text!r}: an id is # and a positive number, e.g. #3", 2)
        return int(digits)
    return text


def _find(items: list[dict[str, Any]], ref: str, what: str) -> dict[str, Any]:
    """The agent or place a NAME or #ID argument means (never a name taken for an id)."""
    key = _ref(ref)
    field = "id" if isinstance(key, int) else "name"
    for item in items:
        if item[field] == key:
            return item
    raise CliError(f"no {what} {'with id' if isinstance(key, int) else 'named'} "
                   f"{key if isinstance(key, int) else repr(key)}")


def _configure_command(p: argparse.ArgumentParser) -> None:
    p.add_argument("agent", nargs="?", help="agent name, or #ID")
    p.add_argument("--all", action="store_true", help="every agent")


def _command(verb: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        if bool(args.agent) == bool(args.all):
            raise CliError(f"pike {verb}: give one agent NAME or --all", 2)
        with _client(args) as c:
            if args.all:
                result = c.command_all(verb)
                changed = sum(1 for a in result["agents"] if a["changed"])
                line = f"{verb}: {len(result['agents'])} agents, {changed} changed"
                halted = [a["name"] for a in result["agents"]
                          if verb == "resume" and a["state"] == "halted"]
                if halted:
                    line += (f"; still halted (a halted agent needs an order, e.g. "
                             f"pike order NAME explore): {', '.join(halted)}")
                out.print(line, soft_wrap=True)
                return 0
            agent = _find(c.agents(), args.agent, "agent")
            r = c.command(agent["id"], verb)
        note = "" if r["changed"] else " (already so)"
        out.print(f"{r['name']}: {r['state']}{note}, command version {r['command_version']}")
        return 0

    return run


def _configure_order(p: argparse.ArgumentParser) -> None:
    p.add_argument("agent", help="agent name, or #ID")
    p.add_argument("mode", choices=["explore", "navigate", "refine"], help="the new job")
    p.add_argument("--goal", help="the place to navigate to or refine: its name, or #ID")


def _order(args: argparse.Namespace) -> int:
    if args.mode == "navigate" and not args.goal:
        raise CliError("pike order: navigate needs --goal PLACE", 2)
    if args.mode == "explore" and args.goal:
        raise CliError("pike order: explore takes no --goal", 2)
    goal = None if args.goal is None else _ref(args.goal)
    with _client(args) as c:
        agent = _find(c.agents(), args.agent, "agent")
        r = c.order(agent["id"], args.mode, goal)
    where = f" {r['goal_name']} (#{r['goal']})" if r.get("goal") is not None else ""
    out.print(f"{r['name']}: order {r['version']}: {r['mode']}{where}; {r['state']}",
              soft_wrap=True)
    return 0


def _configure_map(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["export"])
    p.add_argument("place", help="place name, or #ID")
    p.add_argument("--format", choices=["ros", "png"], default="ros")
    p.add_argument("--out", required=True, help="directory to write into")
    p.add_argument("--version", type=int, help="map version (default: the newest)")


def _map(args: argparse.Namespace) -> int:
    from pike_server import render

    with _client(args) as c:
        place = _find(c.places(), args.place, "place")
        stored = c.map(place["id"], args.version)
    folder = Path(args.out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        stem = place["name"]
        if args.format == "ros":
            (folder / f"{stem}.pgm").write_bytes(render.to_pgm(stored.grid))
            (folder / f"{stem}.yaml").write_text(render.to_yaml(stored.grid, f"{stem}.pgm"))
            written = [f"{stem}.pgm", f"{stem}.yaml"]
        else:
            (folder / f"{stem}.png").write_bytes(render.to_png(stored.grid))
            written = [f"{stem}.png"]
    except OSError as exc:
        raise CliError(f"cannot write into {folder}: {exc.strerror}") from None
    out.print(f"{place['name']} version {stored.version} -> "
              + ", ".join(str(folder / w) for w in written))
    return 0


def _no_arguments(_parser: argparse.ArgumentParser) -> None:
    """For subcommands without arguments of their own."""


def _builtin_commands() -> None:
    register_subcommand("serve", "run the PIKE server", _configure_serve, _serve)
    register_subcommand("db", "migrate the database (upgrade, current)", _configure_db, _db)
    register_subcommand("agents", "list agents, or revoke one's token", _configure_agents,
                        _agents)
    register_subcommand("places", "list places and their maps", _no_arguments, _places)
    register_subcommand("leases", "list live refinement tokens and gateway reservations",
                        _no_arguments, _leases)
    register_subcommand("gateways", "list gateways by state (impassable and why), or clear "
                        "one's failed crossings", _configure_gateways, _gateways)
    for verb in ("pause", "resume", "halt"):
        register_subcommand(verb, f"{verb} one agent or --all", _configure_command,
                            _command(verb))
    register_subcommand("order", "give one agent a new job (explore, navigate, refine)",
                        _configure_order, _order)
    register_subcommand("rename", "rename a place", _configure_rename, _rename)
    register_subcommand("map", "export a place's map (ros: PGM+YAML, png)", _configure_map, _map)


def _load_plugins() -> None:
    for name in PLUGIN_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    # Built-ins first (a plugin may already have registered itself by being imported).
    if "serve" not in _SUBCOMMANDS:
        plugins = dict(_SUBCOMMANDS)
        _SUBCOMMANDS.clear()
        _builtin_commands()
        _SUBCOMMANDS.update(plugins)
        _load_plugins()
    parser = argparse.ArgumentParser(prog="pike", description="PIKE: coordinate AIKE agents.")
    parser.add_argument("--url", help=f"server URL (PIKE_URL; default {DEFAULT_URL})")
    parser.add_argument("--key", help="operator key (PIKE_OPERATOR_KEY; default: data dir)")
    parser.add_argument("--data-dir", help="PIKE data directory (PIKE_DATA_DIR)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per request")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in _SUBCOMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _explain(exc: PikeError, args: argparse.Namespace) -> str:
    url = getattr(args, "url", None) or os.environ.get("PIKE_URL") or DEFAULT_URL
    if isinstance(exc, ServerUnavailable):
        return f"{exc.detail}; is `pike serve` running?"
    if isinstance(exc, NotAuthorized):
        return f"the server at {url} refused the operator key (check --key / PIKE_OPERATOR_KEY)"
    if isinstance(exc, Forbidden):
        return f"that key is not the operator key of {url}"
    if isinstance(exc, NotFound):
        return f"not found: {exc.detail}"
    return f"{exc.code}: {exc.detail}"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pike`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args._run(args)
    except CliError as exc:
        err.print(f"pike: {exc}", markup=False, highlight=False, soft_wrap=True)
        return exc.status
    except PikeError as exc:
        err.print(f"pike: {_explain(exc, args)}", markup=False, highlight=False,
                  soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
