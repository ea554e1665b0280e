"""The operator's dashboard: a screenshot of the demo for the README, and its frame times.

``screenshot``: the pieces of ``pike demo`` in this process (the server on a fresh SQLite
library and three simulated agents exploring ``office``), Chromium on the dashboard with the
operator key, waiting until the building map holds ``--places`` mapped places with the three
robots on it; saved to ``docs/dashboard.png``.

``frames``: a server holding 100 places (4 m x 3 m rooms, ten by ten, joined by linked
doorways) and 50 agents, the dashboard live on it; then, frame after frame, all 50 agents move
(50 ``agent`` events per frame through the page's own event handler, the path the socket's
messages take) and, in a second run, the view zooms every frame as well. Measured in the
browser: the time of the page's ``draw()`` per frame (performance.now), Chrome's main-thread
time per frame (CDP Performance metrics: script, style, layout, all tasks), and the interval
between frames. Written to ``docs/DASHBOARD.md`` with the machine. Measured, not asserted.

    python benchmarks/screenshot_dashboard.py [--only screenshot|frames] [--frames 300]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pike_server.app import create_app  # noqa: E402
from pike_server.demo import DemoFleet, ServerThread  # noqa: E402
from pike_server.settings import Settings  # noqa: E402
from shared.grid import OccupancyGrid  # noqa: E402
from shared.machine import describe  # noqa: E402
from tests.browser.chromium import chromium_missing, launch_chromium  # noqa: E402

OPERATOR_KEY = "dashboard-operator-key-0123456789"
FLEET_KEY = "dashboard-fleet-key-0123456789"
WAIT_MS = 60_000


def _server(data_dir: Path, **settings_kw: Any) -> ServerThread:
    settings = Settings(data_dir=data_dir, operator_key=OPERATOR_KEY, fleet_key=FLEET_KEY,
                        **settings_kw)
    return ServerThread(create_app(settings)).start()


def _open(browser: Any, url: str, width: int, height: int) -> Any:
    page = browser.new_context(viewport={"width": width, "height": height}).new_page()
    page.set_default_timeout(WAIT_MS)
    page.goto(url + "/")
    page.fill("#key", OPERATOR_KEY)
    page.click("#login button")
    page.wait_for_selector('body[data-connection="live"]')
    return page


# --- the screenshot ------------------------------------------------------------------------
def screenshot(browser: Any, out: Path, places: int, timeout_s: float, speed: float) -> str:
    """The demo's dashboard once ``places`` places are on the map; returns what it showed."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    with tempfile.TemporaryDirectory(prefix="pike-shot-") as tmp:
        server = _server(Path(tmp))
        fleet = DemoFleet(server.url, FLEET_KEY, "office", 3, speed).start()
        try:
            page = _open(browser, server.url, 1600, 900)
            try:
                page.wait_for_function(
                    # mapped places (a place being mapped is on the page before its map)
                    """(n) => [...window.pikeDashboard.model.places.values()]
                         .filter((p) => p.latest_version).length >= n
                       && document.querySelectorAll('[data-agent]').length >= 3""",
                    arg=places, timeout=timeout_s * 1000)
            except PlaywrightTimeout:  # a slow machine: show how far the demo got
                print(f"fewer than {places} places after {timeout_s:.0f} s",  # noqa: T201
                      file=sys.stderr)
            page.locator("#fit").click()
            page.wait_for_function("() => window.pikeDashboard.stats.draws > 0")
            shown = page.evaluate("""() => ({
                places: document.querySelectorAll('[data-place]').length,
                mapped: [...window.pikeDashboard.model.places.values()]
                    .filter((p) => p.latest_version).length,
                robots: [...document.querySelectorAll('[data-agent]')].map(
                    (r) => r.dataset.agent + ' ' + r.dataset.state),
                gateways: document.querySelectorAll('[data-gateway]').length})""")
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
            page.context.close()
        finally:
            fleet.stop()
            server.stop()
    return (f"{shown['places']} places ({shown['mapped']} mapped), {shown['gateways']} "
            f"gateways, robots "
            f"{', '.join(shown['robots'])}")


# --- the frame benchmark -------------------------------------------------------------------
ROOM_W, ROOM_H, RES = 4.0, 3.0, 0.1


def _room() -> OccupancyGrid:
    """A 4 m x 3 m room with its frame at the centre, walls around, doorways in each wall."""
    cols, rows = int(ROOM_W / RES), int(ROOM_H / RES)
    g = OccupancyGrid.unknown(rows, cols, RES, (-ROOM_W / 2, -ROOM_H / 2))
    g.data[:, :] = 0.0
    g.data[0, :] = g.data[-1, :] = 1.0
    g.data[:, 0] = g.data[:, -1] = 1.0
    g.data[0, cols // 2 - 4: cols // 2 + 4] = g.data[-1, cols // 2 - 4: cols // 2 + 4] = 0.0
    g.data[rows // 2 - 4: rows // 2 + 4, 0] = g.data[rows // 2 - 4: rows // 2 + 4, -1] = 0.0
    return g


def _building(api: httpx.Client, side: int, n_agents: int) -> list[dict[str, Any]]:
    """``side`` x ``side`` mapped rooms joined by linked doorways, and ``n_agents`` agents in
    them; returns the agents' registrations."""
    fleet = {"Authorization": f"Bearer {FLEET_KEY}"}

    def call(method: str, path: str, token: str, body: Any = None) -> Any:
        r = api.request(method, path, json=body, headers={"Authorization": f"Bearer {token}"})
        r.raise_for_status()
        return r.json() if r.content else None

    mapper = api.post("/agents", json={"name": "mapper"}, headers=fleet).json()
    tok = mapper["token"]
    wire = _room().to_wire()
    ids: dict[tuple[int, int], int] = {}
    for j in range(side):
        for i in range(side):
            pid = call("POST", "/places", tok, {"name": f"room-{j}-{i}"})["id"]
            fencing = call("POST", f"/places/{pid}/lease", tok)["fencing"]
            call("POST", f"/places/{pid}/maps", tok, {**wire, "fencing": fencing})
            call("DELETE", f"/places/{pid}/lease", tok)
            ids[(i, j)] = pid
    for (i, j), pid in ids.items():
        for di, dj, x, y in ((1, 0, ROOM_W / 2, 0.0), (0, 1, 0.0, ROOM_H / 2)):
            other = ids.get((i + di, j + dj))
            if other is None:
                continue
            door = {"place_a": pid, "x": x, "y": y, "width": 0.8}
            gid = call("POST", "/gateways", tok, door)["id"]
            call("POST", f"/gateways/{gid}/reservation", tok)
            call("PUT", f"/gateways/{gid}", tok, {"place_b": other, "x_b": -x, "y_b": -y})
            call("DELETE", f"/gateways/{gid}/reservation", tok)
    agents = []
    places = list(ids.values())
    for k in range(n_agents):
        a = api.post("/agents", json={"name": f"bot-{k:02d}"}, headers=fleet).json()
        call("PUT", f"/agents/{a['id']}/state", a["token"],
             {"mode": "exploring", "place_id": places[(k * 2) % len(places)], "x": 0.0, "y": 0.0,
              "theta": 0.0})
        agents.append(a)
    return agents


FRAME_LOOP = """async ([frames, move, zoom]) => {
  const d = window.pikeDashboard;
  const ids = [...d.model.agents.keys()];
  const draws = [], gaps = [];
  const before = d.stats.draws, building = d.stats.buildingDraws;
  let last = null;
  for (let f = 0; f < frames; f++) {
    for (const id of move ? ids : []) {
      const a = { ...d.model.agents.get(id) };
      const t = f / 15 + id;
      a.x = 1.2 * Math.cos(t); a.y = 0.9 * Math.sin(t); a.theta = t + Math.PI / 2;
      d.apply({ type: "agent", agent: a });
    }
    if (zoom) { d.view.k *= f % 60 < 30 ? 1.01 : 1 / 1.01; d.view.touched = true; }
    // draw() was queued for this frame before this callback: it has run when we wake
    const now = await new Promise((ok) => requestAnimationFrame(ok));
    if (move || zoom) draws.push(d.stats.lastMs);
    if (last !== null) gaps.push(now - last);
    last = now;
  }
  return { draws, gaps, drawn: d.stats.draws - before,
           building: d.stats.buildingDraws - building };
}"""


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def frames(browser: Any, n_frames: int, side: int, n_agents: int) -> list[dict[str, Any]]:
    """Per scenario: draw() and main-thread time per frame, frame interval (ms)."""
    with tempfile.TemporaryDirectory(prefix="pike-frames-") as tmp:
        # the agents report only once: keep them "running" for the whole run
        server = _server(Path(tmp), agent_timeout_s=86400.0)
        try:
            with httpx.Client(base_url=server.url + "/api/v1", timeout=60.0) as api:
                t0 = time.perf_counter()
                _building(api, side, n_agents)
                setup_s = time.perf_counter() - t0
            page = _open(browser, server.url, 1600, 900)
            page.wait_for_function(
                """([p, a]) => document.querySelectorAll('[data-place]').length >= p
                   && document.querySelectorAll('[data-agent]').length >= a""",
                arg=[side * side, n_agents])
            # every place's outline fetched (each lands as a redraw of the building)
            page.wait_for_function("""(n) => [...window.pikeDashboard.extents.values()]
                .filter((e) => e.x0 !== undefined).length >= n""", arg=side * side)
            shown = page.evaluate("""() => [document.querySelectorAll('[data-place]').length,
                document.querySelectorAll('[data-gateway]').length,
                document.querySelectorAll('[data-agent]').length]""")
            load = os.getloadavg()[0]
            cdp = page.context.new_cdp_session(page)
            cdp.send("Performance.enable")
            results = []
            page.evaluate(FRAME_LOOP, [30, True, False])  # warm up
            for name, move, zoom in (("nothing changes (the floor)", False, False),
                                     (f"{n_agents} agents move", True, False),
                                     (f"{n_agents} agents move, view zooms", True, True)):
                m0, c0 = _metrics(cdp), _chromium_cpu_s()
                got = page.evaluate(FRAME_LOOP, [n_frames, move, zoom])
                m1, c1 = _metrics(cdp), _chromium_cpu_s()
                got["draws"] = got["draws"] or [0.0]
                per = {k: (m1[k] - m0[k]) * 1000 / n_frames for k in m0}
                results.append({
                    "scenario": name, "frames": n_frames, "drawn": got["drawn"],
                    "building": got["building"],
                    "draw_p50": statistics.median(got["draws"]),  # 0: nothing drawn
                    "draw_p95": _pct(got["draws"], 0.95), "draw_max": max(got["draws"]),
                    "cpu_ms": (sum(c1.values()) - sum(c0.values())) * 1000 / n_frames,
                    "renderer_ms": (c1["renderer"] - c0["renderer"]) * 1000 / n_frames,
                    "gpu_ms": (c1["gpu-process"] - c0["gpu-process"]) * 1000 / n_frames,
                    "main_ms": per["TaskDuration"], "script_ms": per["ScriptDuration"],
                    "style_layout_ms": per["RecalcStyleDuration"] + per["LayoutDuration"],
                    "gap_p50": statistics.median(got["gaps"]), "gap_p95": _pct(got["gaps"], 0.95),
                    "shown": shown, "setup_s": setup_s, "load": load,
                })
            page.context.close()
        finally:
            server.stop()
    return results


def _chromium_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) used so far by the Chromium processes this one started, by
    process type (``renderer``, ``gpu-process``, ``browser``, ...): unlike wall time, hardly
    inflated when other work shares the cores."""
    parent: dict[int, int] = {}
    cpu: dict[int, tuple[str, float]] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            argv = (d / "cmdline").read_bytes().decode(errors="replace").replace("\0", " ")
        except OSError:
            continue
        name_end = stat.rindex(")")
        fields = stat[name_end + 2:].split()
        pid = int(d.name)
        parent[pid] = int(fields[1])
        if "chrom" in stat[stat.index("(") + 1:name_end]:
            kind = next((a[len("--type="):] for a in argv.split() if a.startswith("--type=")),
                        "browser")
            cpu[pid] = (kind, (int(fields[11]) + int(fields[12])) / tick)

    def mine(pid: int) -> bool:
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == os.getpid():
                return True
        return False

    out: dict[str, float] = {"renderer": 0.0, "gpu-process": 0.0}
    for pid, (kind, t) in cpu.items():
        if mine(pid):
            out[kind] = out.get(kind, 0.0) + t
    return out


def _metrics(cdp: Any) -> dict[str, float]:
    got = {m["name"]: float(m["value"]) for m in cdp.send("Performance.getMetrics")["metrics"]}
    return {k: got[k] for k in ("TaskDuration", "ScriptDuration", "RecalcStyleDuration",
                                "LayoutDuration")}


def _shot_line(shot: str, cmd: str) -> str:
    return f"Screenshot (`docs/dashboard.png`, the demo, by `{cmd}`): {shot}."


def _report(rows: list[dict[str, Any]], cmd: str, shot: str | None) -> str:
    places, gateways, robots = rows[0]["shown"]
    lines = [
        "# Dashboard: frame times",
        "",
        f"Measured by `{cmd}` on: {describe()}; load average "
        f"{rows[0]['load']:.1f} when it began (other work shared the cores); Chromium "
        "headless, software rendering (`--disable-gpu`), 1600 x 900 viewport.",
        "",
        f"The page showed {places} places, {gateways} gateways and {robots} robots with trails "
        f"(building set up through the API in {rows[0]['setup_s']:.1f} s). Each frame, all "
        f"{robots} agents moved (one `agent` event each through the page's event handler, as "
        "from the socket). `draw()`: the page's own drawing per frame (performance.now); "
        "Chromium CPU: user + system CPU time of all of this run's Chromium processes "
        "(renderer, compositor, raster; from /proc) over the run / frames, the figure least "
        "bent by other work on the machine, with the renderer's and the GPU process's "
        "(software compositing) shares; main thread: the renderer's main-thread task time "
        "per frame, wall clock (CDP `Performance.getMetrics` TaskDuration), of which script "
        "and style+layout; interval: between animation frames (16.7 ms at 60 Hz). "
        "(building): frames in which the page redrew its building layer (map, places, "
        "doorways); every frame copies that layer and draws the robots over it, and while the "
        "view moves the last layer is copied scaled until the view has been still for 150 ms.",
        "",
        "| scenario | frames drawn (building) | draw() p50 | draw() p95 | draw() max "
        "| Chromium CPU / frame (renderer, GPU process) | main thread / frame | script / frame "
        "| style+layout / frame | interval p50 | interval p95 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['drawn']} of {r['frames']} ({r['building']}) "
            f"| {r['draw_p50']:.2f} ms | {r['draw_p95']:.2f} ms | {r['draw_max']:.2f} ms "
            f"| {r['cpu_ms']:.2f} ms ({r['renderer_ms']:.2f}, {r['gpu_ms']:.2f}) "
            f"| {r['main_ms']:.2f} ms "
            f"| {r['script_ms']:.2f} ms | {r['style_layout_ms']:.2f} ms "
            f"| {r['gap_p50']:.1f} ms | {r['gap_p95']:.1f} ms |")
    moving = rows[1]
    met = moving["cpu_ms"] < 16.0 and moving["draw_p95"] < 16.0
    lines += ["", f"The goal is a frame in under 16 ms (issue 12): with {robots} agents moving "
              f"this run {'meets' if met else 'does NOT meet'} it (Chromium CPU "
              f"{moving['cpu_ms']:.1f} ms per frame, draw() p95 {moving['draw_p95']:.1f} ms). "
              "Timings on a shared machine vary from run to run; rerun the command to compare."]
    if shot:
        lines += ["", _shot_line(shot, cmd)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["screenshot", "frames"])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--side", type=int, default=10, help="rooms per side (side^2 places)")
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--places", type=int, default=4, help="mapped places to wait for")
    ap.add_argument("--speed", type=float, default=20.0, help="simulated seconds per second")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for them")
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "dashboard.png")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "DASHBOARD.md")
    args = ap.parse_args(argv)
    missing = chromium_missing()
    if missing is not None:
        print(f"cannot run: {missing}", file=sys.stderr)  # noqa: T201
        return 2
    from playwright.sync_api import sync_playwright

    cmd = "python benchmarks/screenshot_dashboard.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            shot = None
            if args.only in (None, "screenshot"):
                shot = screenshot(browser, args.png, args.places, args.timeout, args.speed)
                print(f"{args.png}: {shot}")  # noqa: T201
                if args.only == "screenshot" and args.out.exists():  # keep the note current
                    kept = [ln for ln in args.out.read_text().splitlines()
                            if not ln.startswith("Screenshot (")]
                    while kept and not kept[-1]:
                        kept.pop()
                    args.out.write_text("\n".join(kept) + "\n\n" + _shot_line(shot, cmd) + "\n")
            if args.only in (None, "frames"):
                rows = frames(browser, args.frames, args.side, args.agents)
                report = _report(rows, cmd, shot)
                if shot is None and args.out.exists():  # keep the screenshot's note
                    report += "".join(f"\n{ln}\n" for ln in args.out.read_text().splitlines()
                                      if ln.startswith("Screenshot ("))
                args.out.write_text(report)
                print(args.out.read_text())  # noqa: T201
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
