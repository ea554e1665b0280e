"""Every use of the wall clock in ``tests/``, found by pattern and judged one by one.

No test may assert on wall time or thread timing (it must hold on a loaded 2-core machine).
This script finds each place a test reads the clock, sleeps, sets a timer (``threading.Timer``)
or waits with a wall-clock limit, under its own name or another (``from time import sleep as
nap``, ``import time as clock``, ``pause = time.sleep``, a helper of tests/ reached through
``from . import helpers`` or renamed, a limit read from such a helper's constant), and says
what it is:

- **hang bound**: a wait that fails (with a message, or an exception) only when nothing happens
  at all, with a limit of at least ``HANG_FLOOR_S``; how fast it happens is not under test;
- **poll**: a sleep inside a loop that waits for an event (a ``while``, or a ``for`` that
  breaks out: the loop's exit is the event);
- **off**: a wall-clock check switched off (hypothesis's ``deadline=None``);
- **reviewed**: read by hand; the reason is in ``REVIEWED`` below or in a ``# wall-clock:``
  comment on the line or just above it;
- **open**: a wall-clock dependence still to remove, with its owner; listed, not hidden;
- **unreviewed**: none of the above. ``--check`` exits 1 when there is one (the test
  ``tests/test_timing_audit.py`` runs it).

A limit is read from the code: a number, a module constant, or a parameter's default. A limit
below ``HANG_FLOOR_S`` or one the script cannot read needs a review.

Usage: python benchmarks/grep_timing.py [--out docs/TESTING.md] [--check]
"""

from __future__ import annotations

import argparse
import ast
import datetime
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = ROOT / "tests"

#: The shortest wall-clock limit taken as a bound on a hang without a review: many times what
#: each awaited thing (an HTTP answer or a websocket message: milliseconds; a thread's end)
#: takes on an idle machine, so that a loaded one (load 10-23 on 2 cores seen in this
#: project) still meets it. Waits for whole processes or runs use far longer limits.
HANG_FLOOR_S = 10.0

CLOCKS = {("time", "time"), ("time", "monotonic"), ("time", "perf_counter"),
          ("time", "process_time"), ("datetime", "now"), ("datetime", "utcnow")}
SLEEPS = {("time", "sleep"), ("asyncio", "sleep")}
TIMERS = {("threading", "Timer")}
WAIT_METHODS = {"wait", "join", "recv", "result", "acquire", "get"}
MARKER = "wall-clock:"

#: Hits read by hand: (path under tests/, a fragment of the line) -> (verdict, reason).
#: A fragment must match exactly one hit; one that matches none is reported as stale.
REVIEWED: dict[tuple[str, str], tuple[str, str]] = {
    ("server/conftest.py", "self.now = time.time()"): (
        "reviewed", "FakeClock's starting epoch; the tests move it by hand"),
    ("server/test_ws.py", 'monkeypatch.setattr(ws_module, "AUTH_TIMEOUT_S", 0.05)'): (
        "reviewed", "the server's limit for a first message, shortened so a silent socket "
        "is closed soon; the test asserts the close code (4401), the same whenever it comes"),
    ("test_agent_session.py", "datetime.now(UTC) + timedelta(seconds=15.0)"): (
        "reviewed", "the stub server's answer: an expiry it hands back; nothing is measured"),
    ("server/test_client.py", "timeout=httpx.Timeout(2.0, connect=1.0)"): (
        "reviewed", "nothing listens on the free port: refused at once, and a timeout "
        "would raise the same ServerUnavailable, so the outcome does not depend on the limit"),
    ("test_motion_right.py", "time.sleep(min(timeout or 0.05, 0.05))"): (
        "reviewed", "a fake websocket's recv that has nothing to say: paces its caller's "
        "loop, no assertion on time"),
    ("server/test_two_servers.py", 'httpx.get(f"{u}/healthz", timeout=1)'): (
        "reviewed", "one try of a start-up poll (a refusal or a timeout is caught and tried "
        "again); the poll's own limit is the 240 s deadline"),
    ("server/test_scale_fanout.py", 'httpx.get(f"{url}/healthz", timeout=1)'): (
        "reviewed", "one try of a start-up poll (caught and tried again, up to 600 times)"),
    ("server/test_two_servers.py", "p.wait(5)"): (
        "reviewed", "reaping a process just killed, in clean-up; nothing is asserted"),
    ("pioneer/test_faults.py", '"sync_timeout_s": PioneerConfig.sync_timeout_s'): (
        "reviewed", "the driver's default (1 s), the pace of its SYNC retries on the stepped "
        "clock: a SYNC echo that lost a byte is sent again after it (the robot, not open, "
        "sends nothing more as time passes), and a late one is skipped when it comes, so the "
        "test connects either way; four misses in a row would fail it (the driver's "
        "sync_tries), as with any client"),
    ("pioneer/test_faults.py", "PioneerConfig(sync_timeout_s=0.2, sync_tries=3)"): (
        "reviewed", "the silent robot never answers, so the sync fails whatever the load: the "
        "limit sets only how long it takes; the test asserts the error and the three SYNC0 "
        "tries the robot heard (an event count, waited for with a hang bound)"),
    ("pioneer/test_faults.py", "PioneerConfig(answer_timeout_s=0.3)"): (
        "reviewed", "loop:// echoes the SYNCs but never sends a SIP, so the fault comes "
        "whatever the load: the limit sets only how long it takes"),
}


#: Helpers read by hand whose every call with a short limit shares one verdict.
WAITERS: dict[str, tuple[str, str]] = {}


@dataclass
class Hit:
    path: str  # under tests/
    line: int
    what: str
    source: str
    verdict: str = "unreviewed"
    reason: str = ""


def _dotted(node: ast.AST) -> tuple[str, str] | None:
    """('time', 'sleep') for ``time.sleep``; ('', 'sleep') for a bare name."""
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
        return node.value.id, node.attr
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute):
        return node.value.attr, node.attr  # datetime.datetime.now
    if isinstance(node, ast.Name):
        return "", node.id
    return None


def _number(node: ast.AST | None, names: dict[str, float]) -> float | None:
    """The value of a limit: a number, a known name, or arithmetic of those."""
    if node is None:
        return None
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
            and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name):
        return names.get(node.id)
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
        return names.get(f"{node.value.id}.{node.attr}")  # helpers.HANG_S
    if isinstance(node, ast.BinOp):
        a, b = _number(node.left, names), _number(node.right, names)
        if a is None or b is None:
            return None
        ops = {ast.Add: a + b, ast.Mult: a * b, ast.Sub: a - b}
        return ops.get(type(node.op))
    return None


def _names(tree: ast.Module) -> dict[str, float]:
    """Module constants and parameter defaults (the smallest where a name repeats)."""
    out: dict[str, float] = {}

    def put(name: str, value: float | None) -> None:
        if value is not None:
            out[name] = min(value, out.get(name, value))

    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name):
            put(node.targets[0].id, _number(node.value, out))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            put(node.target.id, _number(node.value, out))
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = fn.args.posonlyargs + fn.args.args
            for arg, default in zip(args[len(args) - len(fn.args.defaults):],
                                    fn.args.defaults, strict=True):
                put(arg.arg, _number(default, out))
            for arg, kwd in zip(fn.args.kwonlyargs, fn.args.kw_defaults, strict=True):
                put(arg.arg, _number(kwd, out))
    return out


def _waiters(trees: dict[str, ast.Module]) -> dict[str, tuple[int, str, float | None]]:
    """Test helpers that wait with a wall-clock limit: name -> (position, name, default)."""
    out: dict[str, tuple[int, str, float | None]] = {}
    for tree in trees.values():
        names = _names(tree)
        for node in ast.walk(tree):
            if not isinstance(node, ast.FunctionDef):
                continue
            args = node.args.posonlyargs + node.args.args
            defaults = [None] * (len(args) - len(node.args.defaults)) + node.args.defaults
            for k, (arg, default) in enumerate(zip(args, defaults, strict=True)):
                if "timeout" in arg.arg:
                    out[node.name] = (k, arg.arg, _number(default, names))
    return out


def _seconds(node: ast.AST | None, names: dict[str, float]) -> float | None:
    """A limit in seconds: a name ending in ``_MS`` (Playwright's) is in milliseconds."""
    value = _number(node, names)
    if value is not None and isinstance(node, ast.Name) and node.id.upper().endswith("_MS"):
        return value / 1000.0
    return value


def _bound(verdict_of: float | None) -> tuple[str, str]:
    if verdict_of is None:
        return "unreviewed", "a limit the script cannot read"
    if verdict_of >= HANG_FLOOR_S:
        return "hang bound", f"{verdict_of:g} s"
    return "unreviewed", f"a limit of {verdict_of:g} s, under the {HANG_FLOOR_S:g} s floor"


def _imported(tree: ast.Module, trees: dict[str, ast.Module],
              here: str = "") -> dict[str, float]:
    """Constants a test imports from another module of tests/ (``from tests.x import N``, or
    ``from .x import N`` in the module ``here``)."""
    out: dict[str, float] = {}
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        pkg = _package(node, here)
        if pkg is None:
            continue
        rel = "/".join(pkg) + ".py"
        if rel in trees:  # from .helpers import HANG_S [as LONG]
            theirs = _names(trees[rel])
            out.update({a.asname or a.name: theirs[a.name] for a in node.names
                        if a.name in theirs})
        for a in node.names:  # from . import helpers [as h]: then helpers.HANG_S
            mod = "/".join([*pkg, a.name]) + ".py"
            if mod in trees:
                out.update({f"{a.asname or a.name}.{k}": v
                            for k, v in _names(trees[mod]).items()})
    return out


def _package(node: ast.ImportFrom, here: str) -> list[str] | None:
    """The path under tests/ that ``from X import ...`` names, as parts (``from . import``
    in tests/pioneer/x.py: ['pioneer']); None when X is outside tests/."""
    mod = node.module.split(".") if node.module else []
    if node.level == 0:
        return mod[1:] if mod and mod[0] == "tests" else None
    base = list(Path(here).parent.parts)
    if node.level > 1:
        base = base[:len(base) - (node.level - 1)]
    return [*base, *mod]


def _aliases(tree: ast.Module) -> tuple[dict[str, tuple[str, str]], dict[str, str]]:
    """The names a file gives what it imports: ``from time import sleep as nap`` (nap ->
    ('time', 'sleep')), ``import time as clock`` (clock -> 'time'), and a name assigned one
    (``pause = time.sleep``), so that a clock, a sleep or a timer under another name is
    still found. Modules by their last part
    (``datetime.datetime``: 'datetime'), as ``_dotted`` reads them."""
    names: dict[str, tuple[str, str]] = {}
    modules: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    modules[a.asname] = a.name.split(".")[-1]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] != "tests":
            for a in node.names:
                names[a.asname or a.name] = (node.module.split(".")[-1], a.name)
        elif isinstance(node, ast.ImportFrom):  # of tests/: from .helpers import wait as w
            for a in node.names:
                names[a.asname or a.name] = ("", a.name)
    for node in ast.walk(tree):  # pause = time.sleep; now = clock.monotonic
        if isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name) \
                and isinstance(node.value, ast.Attribute) \
                and isinstance(node.value.value, ast.Name):
            owner = node.value.value.id
            names[node.targets[0].id] = (modules.get(owner, owner), node.value.attr)
    return names, modules


def _test_modules(tree: ast.Module, here: str, test_files: set[str]) -> set[str]:
    """The names under which a file imports other modules of tests/ (``from . import x``)."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            pkg = _package(node, here)
            if pkg is not None:
                out |= {a.asname or a.name for a in node.names
                        if "/".join([*pkg, a.name]) + ".py" in test_files}
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if a.asname and parts[0] == "tests" and "/".join(parts[1:]) + ".py" in test_files:
                    out.add(a.asname)
    return out


def scan_file(rel: str, text: str, tree: ast.Module,
              waiters: dict[str, tuple[int, str, float | None]],
              imported: dict[str, float] | None = None,
              test_files: set[str] | None = None) -> list[Hit]:
    names = {**(imported or {}), **_names(tree)}
    imports, modules = _aliases(tree)

    def dotted(node: ast.AST) -> tuple[str, str] | None:
        """``_dotted`` with the file's import names undone: nap -> ('time', 'sleep'),
        clock.sleep -> ('time', 'sleep'), dt.now -> ('datetime', 'now'); a module of tests/
        imported by name keeps it (helpers.wait_until -> ('helpers', 'wait_until'))."""
        got = _dotted(node)
        if got is None:
            return None
        owner, attr = got
        if owner == "" and attr in imports:
            return imports[attr]
        if owner in modules:
            return modules[owner], attr
        if owner in imports and imports[owner][0]:  # from datetime import datetime as dt
            return imports[owner][1], attr
        return got

    lines = text.splitlines()
    parents: dict[ast.AST, ast.AST] = {}
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            parents[child] = node
    # a helper of tests/ called through its module: ``from . import helpers`` (or ``as h``)
    # and then ``helpers.wait_until(...)``; names of modules that are not tests' are not
    # helpers (``page.wait_for(...)``)
    waiter_paths = {f"{owner}.{fn}" for owner in _test_modules(tree, rel, test_files or set())
                    for fn in waiters}
    hang_vars: dict[str, tuple[int, float | None]] = {}  # deadline = clock() + limit
    hits: dict[int, Hit] = {}

    def add(node: ast.AST, what: str, verdict: str, reason: str) -> None:
        line = getattr(node, "lineno", 0)
        if line in hits:
            return  # one row a line: its first finding
        hits[line] = Hit(rel, line, what, lines[line - 1].strip(), verdict, reason)

    def in_loop(node: ast.AST) -> bool:
        """In a loop that waits for an event: a ``while``, or a ``for`` that breaks out."""
        up = parents.get(node)
        while up is not None and not isinstance(up, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if isinstance(up, ast.While):
                return True
            if isinstance(up, (ast.For, ast.AsyncFor)):
                return any(isinstance(n, ast.Break) for n in ast.walk(up))
            up = parents.get(up)
        return False

    def own_clock(node: ast.AST) -> bool:
        """Whether the function around ``node`` hands a clock of its own to what it builds."""
        up = parents.get(node)
        while up is not None and not isinstance(up, (ast.FunctionDef, ast.AsyncFunctionDef)):
            up = parents.get(up)
        return up is not None and any(
            isinstance(n, ast.keyword) and n.arg == "clock" for n in ast.walk(up))

    for node in ast.walk(tree):  # first the deadlines, so their checks can refer to them
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.BinOp) \
                and isinstance(node.value.left, ast.Call) \
                and dotted(node.value.left.func) in CLOCKS \
                and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            limit = _number(node.value.right, names)
            hang_vars[node.targets[0].id] = (node.lineno, limit)
            add(node, "wall deadline", *_bound(limit))
    for node in sorted(ast.walk(tree), key=lambda n: getattr(n, "lineno", 0)):
        if isinstance(node, ast.Call):
            name = dotted(node.func)
            if name in CLOCKS:
                stmt = parents.get(node)
                checked = [n.id for n in ast.walk(stmt) if isinstance(n, ast.Name)
                           and n.id in hang_vars] if stmt is not None else []
                if checked:
                    line, limit = hang_vars[checked[0]]
                    verdict, _ = _bound(limit)
                    add(node, "deadline check", verdict, f"checks the limit set on line {line}")
                else:
                    add(node, "clock read", "unreviewed", "")
            elif name in TIMERS:  # threading.Timer(s, fn): fn runs s wall seconds later
                given = node.args[0] if node.args else next(
                    (k.value for k in node.keywords if k.arg == "interval"), None)
                add(node, "timer", *_bound(_number(given, names)))
            elif name in SLEEPS:
                if in_loop(node):
                    add(node, "sleep", "poll", "paces a loop that waits for an event")
                else:
                    add(node, "sleep", "unreviewed", "a sleep outside a waiting loop")
            elif name is not None and name[1] in waiters and (
                    name[0] == "" or f"{name[0]}.{name[1]}" in waiter_paths):
                pos, kw, default = waiters[name[1]]
                given = next((k.value for k in node.keywords if k.arg == kw), None)
                if given is None and len(node.args) > pos:
                    given = node.args[pos]
                limit = _number(given, names) if given is not None else default
                verdict, reason = _bound(limit)
                if verdict == "unreviewed" and name[1] in WAITERS:
                    verdict, reason = WAITERS[name[1]][0], f"{WAITERS[name[1]][1]} ({reason})"
                add(node, f"wait ({name[1]})", verdict, reason)
            elif isinstance(node.func, ast.Attribute) and node.func.attr in WAIT_METHODS \
                    and not isinstance(node.func.value, ast.Constant):  # not "".join(...)
                arg = next((k.value for k in node.keywords if k.arg == "timeout"), None)
                if arg is None and node.args and node.func.attr in {"wait", "join"}:
                    arg = node.args[0]  # Event.wait(s), Thread.join(s), Popen.wait(s)
                if arg is not None:
                    add(node, f"wait (.{node.func.attr})", *_bound(_seconds(arg, names)))
            elif isinstance(node.func, ast.Attribute) and "timeout" in node.func.attr \
                    and node.args:  # page.set_default_timeout(ms)
                add(node, f"limit (.{node.func.attr})", *_bound(_seconds(node.args[0], names)))
            else:  # kw.setdefault("answer_timeout_s", 1.0), setattr(m, "AUTH_TIMEOUT_S", 0.05)
                for key, value in zip(node.args, node.args[1:], strict=False):
                    if isinstance(key, ast.Constant) and "timeout" in str(key.value).lower():
                        add(node, f"limit ({str(key.value)})", *_bound(_number(value, names)))
            if isinstance(node.func, ast.Attribute) and node.func.attr == "timeout" \
                    and dotted(node.func.value) == ("pytest", "mark") \
                    or dotted(node.func) == ("mark", "timeout"):
                add(node, "pytest-timeout", "hang bound",
                    "pytest-timeout fails a hung test; no speed is under test")
            for k in node.keywords:
                if k.arg == "deadline" and isinstance(k.value, ast.Constant) \
                        and k.value.value is None:
                    add(k.value, "hypothesis deadline", "off",
                        "hypothesis's per-example wall-clock limit switched off")
                elif k.arg is not None and ("timeout" in k.arg or "ttl" in k.arg
                                            or k.arg == "deadline"):
                    if k.arg != "timeout" and own_clock(node):
                        add(k.value, f"limit ({k.arg}=)", "reviewed",
                            "a setting on the test's own clock (clock=...): simulated time")
                    else:
                        add(k.value, f"limit ({k.arg}=)", *_bound(_seconds(k.value, names)))
        elif isinstance(node, ast.Dict):  # config={"sync_timeout_s": 1.0}, a setting's dict
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and isinstance(key.value, str) \
                        and ("timeout" in key.value or "ttl" in key.value):
                    add(key, f"limit ({key.value})", *_bound(_seconds(value, names)))
        elif isinstance(node, ast.Name) and any(w in node.id.lower()
                                                for w in ("elapsed", "duration")):
            add(node, "elapsed time", "unreviewed", "")
    out = sorted(hits.values(), key=lambda h: h.line)
    for h in out:  # a justification where the code is
        above = lines[h.line - 2].strip() if h.line > 1 else ""
        here = lines[h.line - 1]
        for text_ in (here, above if above.startswith("#") else ""):
            if MARKER in text_:
                h.verdict, h.reason = "reviewed", text_.split(MARKER, 1)[1].strip()
                break
    return out


def scan(root: Path = TESTS) -> tuple[list[Hit], list[tuple[str, str]]]:
    """Every hit under ``root``, judged; and the REVIEWED entries that matched nothing."""
    files = sorted(root.rglob("*.py"))
    texts = {str(p.relative_to(root)): p.read_text() for p in files}
    trees = {rel: ast.parse(t) for rel, t in texts.items()}
    waiters = _waiters(trees)
    hits = [h for rel in texts for h in scan_file(rel, texts[rel], trees[rel], waiters,
                                                  _imported(trees[rel], trees, rel), set(trees))]
    used: set[tuple[str, str]] = set()
    for h in hits:
        for (path, fragment), (verdict, reason) in REVIEWED.items():
            if path == h.path and fragment in h.source:
                h.verdict, h.reason = verdict, reason
                used.add((path, fragment))
    return hits, [key for key in REVIEWED if key not in used]


def report(hits: list[Hit], stale: list[tuple[str, str]]) -> str:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "tests"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    if dirty:
        commit += f" with {len(dirty.splitlines())} uncommitted file(s) under tests/"
    order = ["unreviewed", "open", "reviewed", "hang bound", "poll", "off"]
    count = {v: sum(h.verdict == v for h in hits) for v in order}
    out = [
        "# Wall-clock uses in tests/",
        "",
        f"Written by `python benchmarks/grep_timing.py` at {commit} "
        f"on {datetime.date.today().isoformat()} (reads source only; any machine gives "
        "the same table). Rules and verdicts: the script's docstring. A hang bound is a "
        f"wall-clock limit of at least {HANG_FLOOR_S:g} s that fails only when nothing "
        "happens; no test asserts how fast anything happens.",
        "",
        "| verdict | hits |",
        "|---|---|",
        *(f"| {v} | {count[v]} |" for v in order),
        "",
        "## Read one by one (every hit that is not a plain hang bound, poll or switched off)",
        "",
        "| file | line | what | verdict | why |",
        "|---|---|---|---|---|",
    ]
    for h in hits:
        if h.verdict in ("unreviewed", "open", "reviewed"):
            src = h.source.replace("|", "\\|")
            out.append(f"| tests/{h.path} | {h.line} | {h.what}: `{src}` | {h.verdict} | "
                       f"{h.reason.replace('|', '/')} |")
    out += ["", "## Hang bounds, polls and switched-off limits, by file", "",
            "| file | hang bound (line: limit) | poll (lines) | off (lines) |", "|---|---|---|---|"]
    for path in sorted({h.path for h in hits}):
        mine = [h for h in hits if h.path == path]
        hang = ", ".join(f"{h.line}: {h.reason}" for h in mine if h.verdict == "hang bound")
        poll = ", ".join(str(h.line) for h in mine if h.verdict == "poll")
        off = ", ".join(str(h.line) for h in mine if h.verdict == "off")
        if hang or poll or off:
            out.append(f"| tests/{path} | {hang} | {poll} | {off} |")
    out += ["", "## What this grep cannot see", "",
            "- An assertion that holds only if one thread runs before another, with no clock "
            "or wait on its line (a race). The grep does not find these. In the files read "
            "by hand for issue 16 (tests/test_agent.py, tests/server/test_ws.py) each such "
            "assertion follows a wait for the event itself (`Control.holding`, an Event, a "
            "message); the rest of the suite was not read for them.",
            "- A wall-clock limit in a server or agent setting is found by its name only "
            "(`*_ttl_s=`, `*timeout*`); one named otherwise is not. Periods (a heartbeat, "
            "`events_resync_s`) are not limits: a short one makes the awaited event come "
            "sooner, and the wait for it is bounded as above.",
            "- Tolerances that a wall-clock simulation widens (no clock is on those lines). "
            "The Pioneer tests that bound how closely a motion ends run the emulator on a "
            "stepped clock (`tests/pioneer/stepped.py`, the emulator's `SteppedPort`: a SIP "
            "period passes only when the whole driver waits for the robot), and assert the "
            "driver's own tolerances (`PioneerConfig.dist_tolerance_mm`, "
            "`angle_tolerance_deg`) and an odometry unit; those on the wall clock (over a pty, "
            "TCP faults) assert what the transport carries or how far a fault let a motion "
            "get, not how closely it ends. Their waits on the emulator are hang bounds "
            "(`HANG_S` in tests/pioneer/conftest.py), its faults are injected by event order "
            "(a command it hears, a step of its simulation), not by timers, and the driver's "
            "fault limits that a test sets are read above."]
    if stale:
        out += ["", "Review entries that matched nothing (stale): "
                + "; ".join(f"{p}: `{f}`" for p, f in stale)]
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "TESTING.md")
    ap.add_argument("--check", action="store_true", help="exit 1 on an unreviewed hit")
    args = ap.parse_args()
    hits, stale = scan()
    args.out.write_text(report(hits, stale))
    bad = [h for h in hits if h.verdict == "unreviewed"]
    for h in bad:
        print(f"tests/{h.path}:{h.line}: {h.what}: {h.source} ({h.reason or 'no reason'})")
    print(f"{len(hits)} hits, {len(bad)} unreviewed, {len(stale)} stale review entries; "
          f"wrote {args.out}")
    return 1 if args.check and bad else 0


if __name__ == "__main__":
    sys.exit(main())
