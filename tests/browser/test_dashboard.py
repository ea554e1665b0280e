"""The operator's dashboard in a real Chromium: the live map, controls, and the connection."""

from __future__ import annotations

import io
import math
import re
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from tests.browser.conftest import OP, OPERATOR_KEY, Watch, log_in, register
from tests.server.conftest import AgentCred, ThreadServer

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
from playwright.sync_api import expect  # noqa: E402


def _mapped_place(api: httpx.Client, agent: AgentCred, name: str) -> int:
    """A place with one map version by ``agent``, who keeps its refinement token."""
    r = api.post("/places", json={"name": name}, headers=agent.headers)
    assert r.status_code == 201, r.text
    pid = int(r.json()["id"])
    fencing = api.post(f"/places/{pid}/lease", headers=agent.headers).json()["fencing"]
    grid = OccupancyGrid.unknown(40, 60, resolution_m=0.1, origin=(-1.0, -1.0))
    grid.data[5:35, 5:55] = 0.0
    grid.data[4, 4:56] = grid.data[35, 4:56] = 1.0
    r = api.post(f"/places/{pid}/maps", json={**grid.to_wire(), "fencing": fencing},
                 headers=agent.headers)
    assert r.status_code == 201, r.text
    return pid


def _put_state(api: httpx.Client, agent: AgentCred, **state: Any) -> None:
    r = api.put(f"/agents/{agent.id}/state", json={"mode": "exploring", **state},
                headers=agent.headers)
    assert r.status_code == 200, r.text


def _screen_of(p: Any, x: float, y: float, building: dict[str, Any]) -> tuple[float, float]:
    """Where building point (x, y) lies on screen, read off the drawn map picture."""
    box = p.locator("#map-picture").bounding_box()
    res = building["resolution"]
    ox, oy = building["origin"][:2]
    u = (x - ox) / (building["width"] * res)
    v = (y - oy) / (building["height"] * res)
    return box["x"] + u * box["width"], box["y"] + (1.0 - v) * box["height"]


RUNNING_RGB = (0x1E, 0x8A, 0x3A)  # --running in dashboard.css


def _pixel(p: Any, x: float, y: float) -> tuple[int, int, int]:
    """The colour the page shows at (x, y) (CSS pixels)."""
    png = p.screenshot(clip={"x": int(x), "y": int(y), "width": 1, "height": 1})
    rgb = Image.open(io.BytesIO(png)).convert("RGB").getpixel((0, 0))
    assert isinstance(rgb, tuple)
    return int(rgb[0]), int(rgb[1]), int(rgb[2])


def _centre(p: Any, selector: str) -> tuple[float, float]:
    box = p.locator(selector).bounding_box()
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def _assert_clean(watch: Watch, refused: tuple[int, ...] = ()) -> None:
    """No console error (but Chromium's note of each answer in ``refused``), nothing blocked,
    every request to the test server, the key in no URL."""
    allowed = [f"status of {code} " for code in refused]
    errors = [e for e in watch.console_errors if not any(a in e for a in allowed)]
    assert errors == []
    assert len(watch.console_errors) - len(errors) == len(refused)
    assert watch.blocked == []
    assert all(r.startswith(f"http://{watch.host}/") for r in watch.requests), watch.requests
    assert all(OPERATOR_KEY not in r for r in watch.requests + [s.url for s in watch.sockets])


def test_robots_appear_where_the_server_says_and_move_when_they_move(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    pid = _mapped_place(api, alpha, "hall")
    _put_state(api, alpha, place_id=pid, x=1.0, y=2.0, theta=0.5)
    log_in(p, server.url)
    expect(p.locator("body")).to_have_attribute("data-connection", "live")
    robot = p.locator('[data-agent="alpha"]')
    building = api.get("/map", headers=OP).json()
    off = {q["place_id"]: (q["x"], q["y"]) for q in building["places"]}[pid]
    expect(robot).to_have_attribute("data-x", f"{off[0] + 1.0:.3f}")
    expect(robot).to_have_attribute("data-y", f"{off[1] + 2.0:.3f}")
    expect(p.locator("#map-picture")).to_be_attached()
    expect(p.locator("#map-picture")).not_to_have_attribute("hidden", "")
    expect(p.locator('[data-place="hall"]')).to_have_attribute("data-token", "alpha")
    for x, y in ((1.0, 2.0), (3.5, 0.5)):
        _put_state(api, alpha, place_id=pid, x=x, y=y, theta=1.0)
        expect(robot).to_have_attribute("data-x", f"{off[0] + x:.3f}")
        expect(robot).to_have_attribute("data-y", f"{off[1] + y:.3f}")
        got = _centre(p, '[data-agent="alpha"]')
        want = _screen_of(p, off[0] + x, off[1] + y, building)
        assert abs(got[0] - want[0]) < 1.5 and abs(got[1] - want[1]) < 1.5, (got, want)
        # ... and the canvas shows a running robot there: its body's colour behind the centre,
        # between the white nose and the rim (heading 1 rad, counter-clockwise from east; the
        # screen's y points down)
        r = p.locator('[data-agent="alpha"]').bounding_box()["width"] / 2
        back = (want[0] - 0.65 * r * math.cos(1.0), want[1] + 0.65 * r * math.sin(1.0))
        assert _pixel(p, *back) == pytest.approx(RUNNING_RGB, abs=12)
    # a doorway: unexplored, then reserved by the agent that crosses it
    r = api.post("/gateways", json={"place_a": pid, "x": 4.0, "y": 1.0, "width": 0.8},
                 headers=alpha.headers)
    gid = r.json()["id"]
    gateway = p.locator(f'[data-gateway="{gid}"]')
    expect(gateway).to_have_attribute("data-state", "unexplored")
    api.post(f"/gateways/{gid}/reservation", headers=alpha.headers)
    expect(gateway).to_have_attribute("data-state", "reserved")
    expect(p.locator('[data-agent-row="alpha"] [data-field="place"]')).to_have_text("hall")
    _assert_clean(watch)


def test_a_pause_click_pauses_the_agent_on_the_server(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    _put_state(api, alpha, x=0.0, y=0.0)
    log_in(p, server.url)
    controls = p.locator('[data-agent-controls="alpha"]')
    controls.locator('[data-command="pause"]').click()
    expect(controls.locator(".result")).to_have_text("pause: done (paused)")
    assert api.get(f"/agents/{alpha.id}", headers=OP).json()["commanded"] == "paused"
    expect(p.locator('[data-agent="alpha"]')).to_have_attribute("data-state", "paused")
    controls.locator('[data-command="resume"]').click()
    expect(controls.locator(".result")).to_have_text("resume: done (running)")
    assert api.get(f"/agents/{alpha.id}", headers=OP).json()["commanded"] == "running"
    _assert_clean(watch)


def test_halt_asks_first_and_a_no_sends_nothing(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    log_in(p, server.url)
    controls = p.locator('[data-agent-controls="alpha"]')
    asked: list[str] = []

    def answer(accept: bool) -> Any:
        def on_dialog(d: Any) -> None:
            asked.append(d.message)
            d.accept() if accept else d.dismiss()
        return on_dialog

    p.once("dialog", answer(False))
    controls.locator('[data-command="halt"]').click()
    expect(controls.locator(".result")).to_have_text("halt cancelled")
    assert api.get(f"/agents/{alpha.id}", headers=OP).json()["commanded"] == "running"
    p.once("dialog", answer(False))
    p.click('[data-all="halt"]')
    expect(p.locator("#all-result")).to_have_text("halt cancelled")
    assert api.get(f"/agents/{alpha.id}", headers=OP).json()["commanded"] == "running"
    p.once("dialog", answer(True))
    controls.locator('[data-command="halt"]').click()
    expect(controls.locator(".result")).to_have_text("halt: done (halted)")
    assert api.get(f"/agents/{alpha.id}", headers=OP).json()["commanded"] == "halted"
    assert len(asked) == 3 and all("Halt" in m for m in asked)
    # the server's refusal is shown as it gave it
    controls.locator('[data-command="resume"]').click()
    expect(controls.locator(".result")).to_contain_text("resume failed: 409")
    _assert_clean(watch, refused=(409,))


def test_a_wrong_key_shows_an_error_and_opens_no_second_socket(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    log_in(p, server.url, key="not-the-operator-key")
    body = p.locator("body")
    expect(body).to_have_attribute("data-connection", "refused")
    expect(p.locator("#connection")).to_contain_text("refused")
    assert len(watch.sockets) == 1
    first = watch.sockets[0]
    if not first.is_closed():
        first.wait_for_event("close")
    # the right key: one new socket, live, and it stays the only one
    log_in(p, server.url)
    expect(body).to_have_attribute("data-connection", "live")
    _put_state(api, alpha, x=0.5, y=0.5)
    expect(p.locator('[data-agent="alpha"]')).to_have_attribute("data-x", "0.500")
    _put_state(api, alpha, x=0.7, y=0.5)  # a full round trip on the live socket
    expect(p.locator('[data-agent="alpha"]')).to_have_attribute("data-x", "0.700")
    assert len(watch.sockets) == 2 and not watch.sockets[1].is_closed()
    assert p.evaluate("window.pikeDashboard.stats.sockets") == 2
    expect(body).to_have_attribute("data-connection", "live")
    _assert_clean(watch)


def test_a_lost_server_shows_lost_then_live_again(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    register(api, "alpha")
    log_in(p, server.url)
    body = p.locator("body")
    expect(body).to_have_attribute("data-connection", "live")
    server.stop()
    expect(body).to_have_attribute("data-connection", "lost")
    expect(p.locator("#connection")).to_contain_text("server lost")
    again = ThreadServer(server.app, server.port).start()
    try:
        expect(body).to_have_attribute("data-connection", "live")
    finally:
        again.stop()
    # while it was down, the browser said that sockets failed to connect: nothing else
    assert all("WebSocket connection to" in e for e in watch.console_errors), watch.console_errors
    assert watch.blocked == []


def _linked_place(api: httpx.Client, agent: AgentCred, from_pid: int, name: str,
                  door: tuple[float, float], door_b: tuple[float, float]) -> int:
    """A second mapped place joined to ``from_pid`` by a linked doorway (so the building map
    holds both): the doorway at ``door`` in ``from_pid``'s frame, ``door_b`` in the new one's."""
    pid = _mapped_place(api, agent, name)
    gid = api.post("/gateways", json={"place_a": from_pid, "x": door[0], "y": door[1],
                                      "width": 0.8}, headers=agent.headers).json()["id"]
    api.post(f"/gateways/{gid}/reservation", headers=agent.headers)
    r = api.put(f"/gateways/{gid}", json={"place_b": pid, "x_b": door_b[0], "y_b": door_b[1]},
                headers=agent.headers)
    assert r.status_code == 200, r.text
    api.delete(f"/gateways/{gid}/reservation", headers=agent.headers)
    return pid


def _map_box_centre(p: Any, place: str) -> tuple[float, float]:
    """The centre of a place's outline on screen, once its outline is drawn."""
    hook = p.locator(f'[data-place="{place}"]')
    p.wait_for_function("""(n) => { const e = document.querySelector(`[data-place="${n}"]`);
        return e && e.getBoundingClientRect().width > 60; }""", arg=place)
    return _centre(p, f'[data-place="{place}"]') if hook.count() else (0.0, 0.0)


BLUE_RGB = (0x1F, 0x5F, 0xD6)  # the goal's flag


def test_a_goal_picked_on_the_map_orders_the_agent_there(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    hall = _mapped_place(api, alpha, "hall")
    lab = _linked_place(api, alpha, hall, "lab", door=(5.0, 1.0), door_b=(-1.0, 1.0))
    _put_state(api, alpha, place_id=hall, x=1.0, y=1.0, theta=0.0)
    log_in(p, server.url)
    expect(p.locator("body")).to_have_attribute("data-connection", "live")
    target = _map_box_centre(p, "lab")
    controls = p.locator('[data-agent-controls="alpha"]')
    result = controls.locator(".result")
    # Esc leaves the picking without an order
    controls.locator("[data-pick-goal]").click()
    expect(p.locator("#pick-banner")).to_be_visible()
    expect(p.locator("#pick-banner")).to_contain_text("alpha")
    p.keyboard.press("Escape")
    expect(p.locator("#pick-banner")).to_be_hidden()
    expect(result).to_have_text("goal not picked")
    # a click outside every place says so and keeps picking; a click in lab sends the order
    controls.locator("[data-pick-goal]").click()
    box = p.locator("#map").bounding_box()
    p.mouse.click(box["x"] + 5, box["y"] + box["height"] - 5)
    expect(result).to_have_text("no place there: click inside a place")
    expect(p.locator("#pick-banner")).to_be_visible()
    p.mouse.click(*target)
    expect(result).to_have_text("order navigate lab: accepted")
    expect(p.locator("#pick-banner")).to_be_hidden()
    assert api.get(f"/agents/{alpha.id}", headers=OP).json()["order_version"] == 1
    order = server.app.state.pike.current_order(alpha.id)
    assert (order["mode"], order["goal"]) == ("navigate", lab)
    # the map shows the goal: the robot's hook names it, a flag stands at lab's frame
    expect(p.locator('[data-agent="alpha"]')).to_have_attribute("data-goal", "lab")
    building = api.get("/map", headers=OP).json()
    off = {q["place_id"]: (q["x"], q["y"]) for q in building["places"]}[lab]
    fx, fy = _screen_of(p, off[0], off[1], building)
    assert _pixel(p, fx + 2, fy - 13) == pytest.approx(BLUE_RGB, abs=12)
    # arrived: the goal is done
    _put_state(api, alpha, place_id=lab, x=0.0, y=0.0, theta=0.0)
    expect(p.locator('[data-agent="alpha"]')).not_to_have_attribute("data-goal", "lab")
    _assert_clean(watch)


def test_a_place_is_renamed_in_the_page_and_a_taken_name_shows_the_servers_error(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    hall = _mapped_place(api, alpha, "hall")
    _linked_place(api, alpha, hall, "lab", door=(5.0, 1.0), door_b=(-1.0, 1.0))
    log_in(p, server.url)
    p.locator('[data-place-row="hall"]').click()
    form = p.locator("form[data-rename]")
    form.locator("input").fill("lab")
    form.locator("button").click()
    expect(form.locator(".result")).to_contain_text("rename failed: 409")
    assert api.get(f"/places/{hall}", headers=OP).json()["name"] == "hall"
    form.locator("input").fill("main hall")  # names have no spaces: the server's words
    form.locator("button").click()
    expect(form.locator(".result")).to_contain_text("rename failed: 422: body.name: String "
                                                    "should match pattern")
    form.locator("input").fill("main-hall")
    form.locator("button").click()
    expect(form.locator(".result")).to_have_text("renamed to main-hall")
    assert api.get(f"/places/{hall}", headers=OP).json()["name"] == "main-hall"
    # the map's label and the table follow the server's place event
    expect(p.locator('[data-place="main-hall"]')).to_be_attached()
    expect(p.locator('[data-place="hall"]')).to_have_count(0)
    expect(p.locator('[data-place-row="main-hall"] [data-field="name"]')).to_have_text(
        "main-hall")
    _assert_clean(watch, refused=(409, 422))


def test_the_difference_between_two_versions_counts_and_shows_each_changed_cell(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    hall = _mapped_place(api, alpha, "hall")
    v1 = OccupancyGrid.from_wire(api.get(f"/places/{hall}/maps/1", headers=OP).json())
    # version 2 reaches 0.5 m farther west (5 unknown columns; the frame is the same), and:
    data = np.full((40, 65), UNKNOWN)
    data[:, 5:] = v1.data
    old = data.copy()
    data[10:20, 5 + 30] = OCCUPIED        # 10 free cells now a wall
    data[4, 5 + 20:5 + 25] = FREE         # 5 wall cells now free
    data[0:2, 5:5 + 4] = FREE             # 8 unknown cells explored free
    data[38, 5 + 10:5 + 13] = OCCUPIED    # 3 unknown cells explored as wall
    data[35, 5 + 50:5 + 52] = UNKNOWN     # 2 wall cells forgotten
    assert (old[10:20, 35] == FREE).all() and (old[4, 25:30] == OCCUPIED).all()
    assert (old[35, 55:57] == OCCUPIED).all() and (old[38, 15:18] == UNKNOWN).all()
    v2 = OccupancyGrid(data, 0.1, (-1.5, -1.0))
    fencing = api.put(f"/places/{hall}/lease", headers=alpha.headers).json()["fencing"]
    r = api.post(f"/places/{hall}/maps", json={**v2.to_wire(), "fencing": fencing},
                 headers=alpha.headers)
    assert r.status_code == 201, r.text
    log_in(p, server.url)
    p.locator('[data-place-row="hall"]').click()
    expect(p.locator(".version-view")).to_have_attribute("data-shows", "v2")
    p.locator("[data-diff]").click()
    head = p.locator('[data-diff-result="v1-v2"]')
    want = {"now-wall": 10, "now-free": 5, "newly-free": 8, "newly-wall": 3, "forgotten": 2,
            "same": 40 * 65 - 28}
    for k, n in want.items():
        expect(head).to_have_attribute(f"data-{k}", str(n))
    expect(head).to_contain_text("28 cells changed of 2600")
    # each class in its colour where it is: read the diff picture's pixels (north up)
    colours = p.evaluate("""() => {
        const c = document.querySelector('.version-view canvas');
        const g = c.getContext('2d');
        const at = (col, row) =>
            [...g.getImageData(col, c.height - 1 - row, 1, 1).data.slice(0, 3)];
        return {nowWall: at(35, 12), nowFree: at(27, 4), newlyFree: at(6, 1),
                newlyWall: at(16, 38), forgotten: at(55, 35), same: at(30, 30),
                size: [c.width, c.height]};
    }""")
    assert colours["size"] == [65, 40]
    assert colours["nowWall"] == [214, 39, 40] and colours["nowFree"] == [31, 119, 180]
    assert colours["newlyFree"] == [46, 160, 67] and colours["newlyWall"] == [120, 40, 160]
    assert colours["forgotten"] == [230, 120, 0] and colours["same"] == [250, 250, 250]
    # the same version twice is refused in words
    p.locator('select[aria-label="from version"]').select_option("2")
    p.locator("[data-diff]").click()
    expect(p.locator(".version-view .error")).to_have_text(
        "difference failed: pick two different versions")
    _assert_clean(watch)


WALL_RGB = (40, 40, 40)  # a wall cell in the page's map picture


def test_robots_moving_redraw_only_the_robots_and_a_zoom_ends_sharp_at_the_new_view(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    hall = _mapped_place(api, alpha, "hall")
    _put_state(api, alpha, place_id=hall, x=1.0, y=1.0, theta=0.0)
    log_in(p, server.url)
    expect(p.locator("#map-picture")).to_be_visible()
    # the hall's outline is in (its fetch redraws the building layer), nothing is due
    settled = "() => window.pikeDashboard.settled()"
    p.wait_for_function("""() => [...window.pikeDashboard.extents.values()]
        .some((e) => e.x0 !== undefined)""")
    p.wait_for_function(settled)
    building_draws = p.evaluate("window.pikeDashboard.stats.buildingDraws")
    draws = p.evaluate("window.pikeDashboard.stats.draws")
    robot = p.locator('[data-agent="alpha"]')
    for x in (1.5, 2.0, 2.5):
        _put_state(api, alpha, place_id=hall, x=x, y=1.0, theta=0.0)
        expect(robot).to_have_attribute("data-x", f"{x:.3f}")
    p.wait_for_function(settled)
    stats = p.evaluate("window.pikeDashboard.stats")
    assert stats["draws"] >= draws + 3  # a frame for each move ...
    assert stats["buildingDraws"] == building_draws  # ... and the building layer untouched
    # zoom in with the wheel over the hall's south wall (grid row 4: y = -0.55 m), three
    # turns: the picture ends sharp at the new view, that wall still under the pointer
    building = api.get("/map", headers=OP).json()
    before = p.locator("#map-picture").bounding_box()
    wall = _screen_of(p, 2.0, -0.55, building)
    p.mouse.move(*wall)
    k0 = p.evaluate("window.pikeDashboard.view.k")  # px per metre before the wheel
    for _ in range(3):
        p.mouse.wheel(0, -200)
    # all three turns taken (each scales by exp(0.0015 * 200)), however late the page gets
    # them: wait for the view they make, not for part of it
    p.wait_for_function("(k) => window.pikeDashboard.view.k >= 0.999 * k",
                        arg=k0 * math.exp(0.0015 * 600))
    p.wait_for_function(settled)
    after = p.locator("#map-picture").bounding_box()
    assert after["width"] == pytest.approx(before["width"] * math.exp(0.0015 * 600), rel=0.01)
    assert p.evaluate("window.pikeDashboard.stats.buildingDraws") > building_draws
    wall = _screen_of(p, 2.0, -0.55, building)
    assert _pixel(p, *wall) == pytest.approx(WALL_RGB, abs=6)
    _assert_clean(watch)


def test_a_robot_in_a_place_with_no_map_yet_shows_through_the_doorway_it_came_by(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    hall = _mapped_place(api, alpha, "hall")
    fresh = int(api.post("/places", json={"name": "fresh"}, headers=alpha.headers).json()["id"])
    assert api.post(f"/places/{fresh}/lease", headers=alpha.headers).status_code == 201
    gid = api.post("/gateways", json={"place_a": hall, "x": 5.0, "y": 1.0, "width": 0.8},
                   headers=alpha.headers).json()["id"]
    api.post(f"/gateways/{gid}/reservation", headers=alpha.headers)
    r = api.put(f"/gateways/{gid}", json={"place_b": fresh, "x_b": -1.0, "y_b": 1.0},
                headers=alpha.headers)
    assert r.status_code == 200, r.text
    # the building map does not hold the fresh place: it has no map version yet
    building = api.get("/map", headers=OP).json()
    assert [q["place_id"] for q in building["places"]] == [hall]
    _put_state(api, alpha, place_id=fresh, x=0.5, y=0.2, theta=0.0)
    log_in(p, server.url)
    robot = p.locator('[data-agent="alpha"]')
    # hall's frame + the doorway (5, 1) in hall's frame - the doorway (-1, 1) in fresh's
    expect(robot).to_have_attribute("data-x", "6.500")
    expect(robot).to_have_attribute("data-y", "0.200")
    expect(p.locator('[data-place="fresh"]')).to_have_attribute("data-token", "alpha")
    got = _centre(p, '[data-agent="alpha"]')
    want = _screen_of(p, 6.5, 0.2, building)
    assert abs(got[0] - want[0]) < 1.5 and abs(got[1] - want[1]) < 1.5, (got, want)
    _assert_clean(watch)


IMPASSABLE_RGB = (0x3B, 0x3B, 0x3B)  # --impassable in dashboard.css


def test_an_impassable_gateway_is_drawn_with_its_reason_and_the_operator_clears_it(
        page: tuple[Any, Watch], server: ThreadServer, api: httpx.Client) -> None:
    p, watch = page
    alpha = register(api, "alpha")
    pid = _mapped_place(api, alpha, "hall")
    _put_state(api, alpha, place_id=pid, x=1.0, y=2.0, theta=0.0)
    r = api.post("/gateways", json={"place_a": pid, "x": 4.0, "y": 1.0, "width": 0.8},
                 headers=alpha.headers)
    gid = r.json()["id"]
    log_in(p, server.url)
    gateway = p.locator(f'[data-gateway="{gid}"]')
    expect(gateway).to_have_attribute("data-state", "unexplored")
    reason = "blocked 0.3 m past the jambs"
    r = api.post(f"/gateways/{gid}/failures", json={"reason": reason}, headers=alpha.headers)
    assert r.status_code == 201, r.text
    # on the map: its own state, the reason on the hook, a cross through the mark
    expect(gateway).to_have_attribute("data-state", "impassable")
    expect(gateway).to_have_attribute("data-reason", reason)
    building = api.get("/map", headers=OP).json()
    off = {q["place_id"]: (q["x"], q["y"]) for q in building["places"]}[pid]
    centre = _screen_of(p, off[0] + 4.0, off[1] + 1.0, building)
    got = _centre(p, f'[data-gateway="{gid}"]')
    assert abs(got[0] - centre[0]) < 1.5 and abs(got[1] - centre[1]) < 1.5, (got, centre)
    p.wait_for_function("window.pikeDashboard.settled()")
    assert _pixel(p, *centre) == pytest.approx(IMPASSABLE_RGB, abs=30)
    # hovering it names the state, the reason and who failed
    p.mouse.move(*centre)
    expect(p.locator("#map")).to_have_attribute(
        "title", re.compile(rf"gateway {gid} \(hall – \?\): impassable\nwhy: "
                            rf"{re.escape(reason)} \(alpha; \d+ s ago\)"))
    # in the panel, first in the list, with the reason and a control to clear it
    row = p.locator(f'[data-gateway-row="{gid}"]')
    expect(row).to_have_attribute("data-state", "impassable")
    expect(row.locator('[data-field="detail"]')).to_contain_text(reason)
    expect(row.locator('[data-field="detail"]')).to_contain_text("alpha")
    expect(p.locator("#log")).to_contain_text(f"alpha could not cross: {reason}")
    # a click on its mark picks its row (not the place it lies in)
    p.mouse.click(*centre)
    expect(row).to_have_class(re.compile(r"\bselected\b"))
    expect(p.locator("#place-detail")).to_be_hidden()
    row.locator("[data-clear-failures]").click()
    expect(row.locator(".result")).to_have_text("cleared")
    after = next(g for g in api.get("/gateways", headers=OP).json() if g["id"] == gid)
    assert after["impassable"] is False and after["failures"] == []
    expect(gateway).to_have_attribute("data-state", "unexplored")
    expect(row.locator("[data-clear-failures]")).to_be_hidden()
    expect(p.locator("#log")).to_contain_text(f"gateway {gid}: failed crossings cleared")
    _assert_clean(watch)
