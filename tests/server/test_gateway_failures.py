"""Failed gateway crossings: an agent reports one with its reason, the gateway shows as
impassable (why, by whom, when) until linked or cleared by the operator; on SQLite and Postgres.
"""

from __future__ import annotations

import threading
from datetime import datetime
from typing import Any

import pytest
from fastapi.testclient import TestClient

from aike_agent.client import REASON_MAX_CHARS, PikeClient, one_line_reason
from pike_server import schemas
from pike_server.schemas import FAILURES_SHOWN, GatewayFailureIn
from shared.errors import Forbidden, InvalidInput, NotFound
from tests.server.conftest import (
    FLEET,
    FLEET_KEY,
    OP,
    OPERATOR_KEY,
    AgentCred,
    FakeClock,
    new_place,
    next_message,
    receive_json,
    register,
)

API = "/api/v1"


def _gateway(client: TestClient, who: AgentCred, place: int, x: float = 2.0) -> int:
    r = client.post(f"{API}/gateways", json={"place_a": place, "x": x, "y": 0.0, "width": 0.8},
                    headers=who.headers)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _fail(client: TestClient, who: AgentCred, gid: int, reason: str) -> dict[str, Any]:
    r = client.post(f"{API}/gateways/{gid}/failures", json={"reason": reason},
                    headers=who.headers)
    assert r.status_code == 201, r.text
    return dict(r.json())


def _listed(client: TestClient, gid: int, headers: dict[str, str] = OP) -> dict[str, Any]:
    r = client.get(f"{API}/gateways", headers=headers)
    assert r.status_code == 200, r.text
    return dict(next(g for g in r.json() if g["id"] == gid))


def _same_time(shown: str, t: float) -> bool:
    """An answer's time is the clock's reading ``t`` (epoch seconds, to the microsecond)."""
    return abs(datetime.fromisoformat(shown).timestamp() - t) < 1e-3


def test_a_failed_crossing_marks_the_gateway_impassable_with_who_why_and_when(
        client: TestClient, clock: FakeClock) -> None:
    alpha, beta = register(client, "alpha"), register(client, "beta")
    hall = new_place(client, "hall")
    gid = _gateway(client, alpha, hall)
    fresh = _listed(client, gid)
    assert fresh["impassable"] is False and fresh["failures"] == []
    assert fresh["impassable_reason"] is None and fresh["failed_agents"] == 0

    t1 = clock()
    got = _fail(client, alpha, gid, "  blocked 0.3 m past the jambs  ")
    assert got["id"] == gid and got["impassable"] is True
    assert got["impassable_reason"] == "blocked 0.3 m past the jambs"  # stripped
    assert got["failed_agents"] == 1
    [f] = got["failures"]
    assert (f["agent_id"], f["agent"], f["reason"], f["count"]) == (
        alpha.id, "alpha", "blocked 0.3 m past the jambs", 1)
    assert _same_time(f["at"], t1) and _same_time(f["first_at"], t1)
    # what the operator and every agent read is what the report answered
    assert _listed(client, gid) == got
    assert _listed(client, gid, beta.headers) == got

    clock.advance(10.0)
    t2 = clock()
    got = _fail(client, beta, gid, "no free space beyond")
    assert got["impassable_reason"] == "no free space beyond"  # the newest reason
    assert [x["agent"] for x in got["failures"]] == ["beta", "alpha"]
    assert got["failed_agents"] == 2

    # the same agent again: its row is updated and counted, not added to
    clock.advance(5.0)
    t3 = clock()
    got = _fail(client, alpha, gid, "still blocked")
    assert got["failed_agents"] == 2
    assert [x["agent"] for x in got["failures"]] == ["alpha", "beta"]
    a = got["failures"][0]
    assert (a["reason"], a["count"]) == ("still blocked", 2)
    assert _same_time(a["first_at"], t1) and _same_time(a["at"], t3)
    assert _same_time(got["failures"][1]["at"], t2)
    assert got["impassable_reason"] == "still blocked"


def test_a_linked_gateway_is_not_impassable_though_its_failures_stay_listed(
        client: TestClient) -> None:
    alpha, beta = register(client, "alpha"), register(client, "beta")
    hall, room = new_place(client, "hall"), new_place(client, "room")
    gid = _gateway(client, alpha, hall)
    _fail(client, alpha, gid, "wheel slipped on the sill")
    assert client.post(f"{API}/gateways/{gid}/reservation", headers=beta.headers
                       ).status_code == 201
    r = client.put(f"{API}/gateways/{gid}", json={"place_b": room, "x_b": 0.0, "y_b": 0.0},
                   headers=beta.headers)
    assert r.status_code == 200, r.text
    linked = r.json()
    assert linked["place_b"] == room
    assert linked["impassable"] is False and linked["impassable_reason"] is None
    assert [f["agent"] for f in linked["failures"]] == ["alpha"]
    # a failure reported on a linked doorway is kept, and it stays passable
    after = _fail(client, beta, gid, "door closed")
    assert after["impassable"] is False and after["failed_agents"] == 2


def test_the_operator_clears_the_failures_so_the_fleet_tries_again(client: TestClient) -> None:
    alpha, beta = register(client, "alpha"), register(client, "beta")
    hall = new_place(client, "hall")
    gid, other = _gateway(client, alpha, hall), _gateway(client, alpha, hall, x=-2.0)
    _fail(client, alpha, gid, "blocked")
    _fail(client, beta, gid, "blocked too")
    _fail(client, beta, other, "narrow")
    r = client.delete(f"{API}/gateways/{gid}/failures", headers=OP)
    assert r.status_code == 200, r.text
    cleared = r.json()
    assert cleared["id"] == gid and cleared["impassable"] is False
    assert cleared["failures"] == [] and cleared["failed_agents"] == 0
    assert _listed(client, gid) == cleared
    assert _listed(client, other)["impassable"] is True  # only that gateway's were cleared
    # clearing again changes nothing and is no error
    again = client.delete(f"{API}/gateways/{gid}/failures", headers=OP)
    assert again.status_code == 200 and again.json() == cleared
    # a new failure after the clear counts from one
    got = _fail(client, alpha, gid, "blocked again")
    assert got["failures"][0]["count"] == 1 and got["failed_agents"] == 1


def test_gateways_filter_by_impassable(client: TestClient) -> None:
    alpha = register(client, "alpha")
    hall, room = new_place(client, "hall"), new_place(client, "room")
    failed, fine = _gateway(client, alpha, hall), _gateway(client, alpha, hall, x=-2.0)
    crossed = _gateway(client, alpha, hall, x=0.0)
    _fail(client, alpha, failed, "blocked")
    _fail(client, alpha, crossed, "slipped")
    client.post(f"{API}/gateways/{crossed}/reservation", headers=alpha.headers)
    client.put(f"{API}/gateways/{crossed}", json={"place_b": room, "x_b": 0.0, "y_b": 0.0},
               headers=alpha.headers)

    def ids(query: str) -> list[int]:
        r = client.get(f"{API}/gateways{query}", headers=alpha.headers)
        assert r.status_code == 200, r.text
        return [g["id"] for g in r.json()]

    assert ids("?impassable=true") == [failed]
    assert ids("?impassable=false") == [fine, crossed]
    assert ids("") == [failed, fine, crossed]
    assert ids(f"?impassable=true&place_id={room}") == []
    bad = client.get(f"{API}/gateways?impassable=perhaps", headers=OP)
    assert bad.status_code == 422 and bad.json()["code"] == "invalid"


def test_failures_shown_are_capped_newest_first_and_all_counted(
        client: TestClient, clock: FakeClock) -> None:
    agents = [register(client, f"robot{i}") for i in range(FAILURES_SHOWN + 2)]
    hall = new_place(client, "hall")
    gid = _gateway(client, agents[0], hall)
    for i, a in enumerate(agents):
        clock.advance(1.0)
        got = _fail(client, a, gid, f"try {i}")
    assert got["failed_agents"] == len(agents)
    assert [f["agent"] for f in got["failures"]] == [
        a.name for a in reversed(agents)][:FAILURES_SHOWN]
    assert got["impassable_reason"] == f"try {len(agents) - 1}"


BAD_BODIES: list[tuple[str, Any]] = [
    ("empty reason", {"reason": ""}),
    ("only spaces", {"reason": "   "}),
    ("too long", {"reason": "x" * (schemas.REASON_MAX_CHARS + 1)}),
    ("a newline", {"reason": "blocked\nby a box"}),
    ("a tab", {"reason": "blocked\tthere"}),
    ("a NUL", {"reason": "blocked\x00"}),
    ("a number", {"reason": 5}),
    ("no reason", {}),
    ("an extra field", {"reason": "blocked", "agent_id": 1}),
    ("a list", ["blocked"]),
    ("null", None),
]


@pytest.mark.parametrize(("what", "body"), BAD_BODIES, ids=[b[0] for b in BAD_BODIES])
def test_bad_reasons_are_refused_with_422_and_nothing_is_kept(
        client: TestClient, what: str, body: Any) -> None:
    alpha = register(client, "alpha")
    gid = _gateway(client, alpha, new_place(client, "hall"))
    r = client.post(f"{API}/gateways/{gid}/failures", json=body, headers=alpha.headers)
    assert r.status_code == 422, (what, r.text)
    assert r.json()["code"] == "invalid" and r.json()["detail"]
    assert _listed(client, gid)["failures"] == []


def test_a_reason_of_the_longest_length_is_kept_whole(client: TestClient) -> None:
    alpha = register(client, "alpha")
    gid = _gateway(client, alpha, new_place(client, "hall"))
    reason = "é" * schemas.REASON_MAX_CHARS  # characters, not bytes
    assert _fail(client, alpha, gid, reason)["impassable_reason"] == reason
    assert _listed(client, gid)["failures"][0]["reason"] == reason


def test_unknown_or_malformed_gateways_are_refused(client: TestClient) -> None:
    alpha = register(client, "alpha")
    body = {"reason": "blocked"}
    for path, code in ((f"{API}/gateways/999/failures", 404),
                       (f"{API}/gateways/0/failures", 422),
                       (f"{API}/gateways/{2**31}/failures", 422),
                       (f"{API}/gateways/abc/failures", 422)):
        r = client.post(path, json=body, headers=alpha.headers)
        assert r.status_code == code, (path, r.text)
        assert set(r.json()) >= {"code", "detail"}
        r = client.delete(path, headers=OP)
        assert r.status_code == code, (path, r.text)
    assert client.post(f"{API}/gateways/999/failures", json=body, headers=alpha.headers
                       ).json()["code"] == "not_found"


def test_only_an_agent_reports_and_only_the_operator_clears(client: TestClient) -> None:
    alpha = register(client, "alpha")
    gid = _gateway(client, alpha, new_place(client, "hall"))
    path, body = f"{API}/gateways/{gid}/failures", {"reason": "blocked"}
    assert client.post(path, json=body).status_code == 401
    assert client.post(path, json=body, headers={"Authorization": "Bearer nope"}
                       ).status_code == 401
    assert client.post(path, json=body, headers=OP).status_code == 403
    assert client.post(path, json=body, headers=FLEET).status_code == 403
    _fail(client, alpha, gid, "blocked")
    assert client.delete(path).status_code == 401
    assert client.delete(path, headers=alpha.headers).status_code == 403
    assert client.delete(path, headers=FLEET).status_code == 403
    assert _listed(client, gid)["impassable"] is True
    # a revoked agent reports nothing more
    assert client.post(f"{API}/agents/{alpha.id}/revoke", headers=OP).status_code == 200
    assert client.post(path, json={"reason": "again"}, headers=alpha.headers
                       ).status_code == 401
    assert _listed(client, gid)["failures"][0]["reason"] == "blocked"


def test_operator_feed_hears_of_failures_and_clears(client: TestClient) -> None:
    alpha = register(client, "alpha")
    gid = _gateway(client, alpha, new_place(client, "hall"))
    _fail(client, alpha, gid, "blocked before the feed opened")
    with client.websocket_connect(f"{API}/events", headers=OP) as ws:
        snap = receive_json(ws)
        assert snap["type"] == "snapshot"
        [g] = snap["gateways"]
        assert g["impassable"] is True and g["failures"][0]["agent"] == "alpha"
        client.delete(f"{API}/gateways/{gid}/failures", headers=OP)
        msg = next_message(ws, "gateway")
        assert msg["event"] == "cleared" and msg["gateway"]["impassable"] is False
        _fail(client, alpha, gid, "blocked by a trolley")
        msg = next_message(ws, "gateway")
        assert msg["event"] == "failed" and msg["agent_id"] == alpha.id
        assert msg["reason"] == "blocked by a trolley"
        assert msg["gateway"]["impassable_reason"] == "blocked by a trolley"


def test_concurrent_reports_by_one_agent_keep_one_row_and_count_each(
        client: TestClient) -> None:
    alpha = register(client, "alpha")
    gid = _gateway(client, alpha, new_place(client, "hall"))
    pike = client.app.state.pike  # type: ignore[attr-defined]
    n = 8
    start = threading.Barrier(n)
    errors: list[BaseException] = []

    def report(i: int) -> None:
        try:
            start.wait()
            pike.report_gateway_failure(alpha.id, gid, GatewayFailureIn(reason=f"try {i}"))
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            errors.append(exc)

    threads = [threading.Thread(target=report, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    g = _listed(client, gid)
    assert g["failed_agents"] == 1
    [f] = g["failures"]
    assert f["count"] == n and f["reason"] in {f"try {i}" for i in range(n)}


def test_the_agent_client_reports_any_text_as_one_short_line(client: TestClient) -> None:
    assert REASON_MAX_CHARS == schemas.REASON_MAX_CHARS
    agent = PikeClient("http://testserver", http=client)
    agent.register("alpha", FLEET_KEY)
    op = PikeClient("http://testserver", OPERATOR_KEY, http=client)
    hall = agent.create_place("hall")
    gid = int(agent.create_gateway(hall["id"], 2.0, 0.0, 0.8)["id"])
    long_reason = "crossing failed:\n\t" + "no free space beyond the doorway " * 20
    got = agent.report_gateway_failure(gid, long_reason)
    reason = got["impassable_reason"]
    assert got["impassable"] is True
    assert len(reason) == REASON_MAX_CHARS and reason.endswith("…")
    assert reason.startswith("crossing failed: no free space") and "\n" not in reason
    assert [g["id"] for g in agent.gateways(impassable=True)] == [gid]
    assert agent.gateways(hall["id"], impassable=False) == []
    with pytest.raises(Forbidden):
        agent.clear_gateway_failures(gid)
    with pytest.raises(NotFound):
        agent.report_gateway_failure(999, "blocked")
    assert op.clear_gateway_failures(gid)["impassable"] is False
    assert agent.gateways(impassable=True) == []
    with pytest.raises(InvalidInput):  # the server still refuses what the client never sends
        agent.request("POST", f"/gateways/{gid}/failures", json_body={"reason": "a\nb"})


@pytest.mark.parametrize(("raw", "sent"), [
    ("blocked", "blocked"),
    ("  two\nlines\r\n", "two lines"),
    ("\x00\x07", "no reason given"),
    ("", "no reason given"),
    ("x" * 500, "x" * (REASON_MAX_CHARS - 1) + "…"),
])
def test_one_line_reason_is_what_the_server_takes(raw: str, sent: str) -> None:
    assert one_line_reason(raw) == sent
    assert GatewayFailureIn(reason=one_line_reason(raw)).reason == sent
