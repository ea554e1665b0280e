"""One clock: leases, reservations and liveness lapse by the database's clock on Postgres, read
inside the very statement that grants, renews or checks (``WHERE expires_at <= <database now>``),
so a server process whose own reading of the time is off cannot hand out what is held.

Two apps share one Postgres database in this process; one has its reading of the clock moved
31 s ahead (``clock_offset_s``: it moves every reading the process makes in a statement of its
own, never the one inside a deciding statement), past both the lease TTL (30 s) and the
reservation TTL (15 s). Had any grant, renewal or write check gone by a reading taken outside
its statement, the server ahead would hand out both. The control case judges by the process
clock and shows that the same skew does hand them out: the test can see the fault it guards
against.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from pike_server.app import create_app
from shared.grid import OccupancyGrid
from tests.server.conftest import OP, AgentCred, fresh_postgres, make_settings, register

SKEW_S = 31.0


@pytest.fixture
def pg_url() -> Iterator[str]:
    with fresh_postgres() as url:
        yield url


def _client(url: str, data: Path, **kw: object) -> TestClient:
    return TestClient(create_app(make_settings(url, data, **kw)))


def _claims(holder: TestClient, other: TestClient, a: AgentCred, b: AgentCred
            ) -> tuple[int, int]:
    """``a`` takes a place's token and a doorway's reservation through ``holder``; ``b``
    claims both through ``other``: the two status codes ``b`` gets."""
    pid = holder.post("/api/v1/places", json={"name": "hall"}, headers=OP).json()["id"]
    gid = holder.post("/api/v1/gateways", headers=OP,
                      json={"place_a": pid, "x": 1.0, "y": 0.0, "width": 0.8}).json()["id"]
    assert holder.post(f"/api/v1/places/{pid}/lease", headers=a.headers).status_code == 201
    assert holder.post(f"/api/v1/gateways/{gid}/reservation",
                       headers=a.headers).status_code == 201
    lease = other.post(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code
    door = other.post(f"/api/v1/gateways/{gid}/reservation", headers=b.headers).status_code
    return lease, door


def test_a_server_with_a_skewed_clock_hands_out_nothing_held(pg_url: str,
                                                             tmp_path: Path) -> None:
    with _client(pg_url, tmp_path / "a") as right, \
            _client(pg_url, tmp_path / "b", clock_offset_s=SKEW_S) as ahead:
        a, b = register(right, "alpha"), register(ahead, "beta")
        assert _claims(right, ahead, a, b) == (409, 409)
        # the skewed server shows them held, by the holder
        leases = ahead.get("/api/v1/leases", headers=OP).json()
        assert {(x["kind"], x["holder"]) for x in leases} == {("place", a.id),
                                                              ("gateway", a.id)}
        pid = next(x["resource_id"] for x in leases if x["kind"] == "place")
        gid = next(x["resource_id"] for x in leases if x["kind"] == "gateway")
        # and to the holder they are live through it: renewals, a map write, a link
        renewed = ahead.put(f"/api/v1/places/{pid}/lease", headers=a.headers)
        assert renewed.status_code == 200, renewed.text
        grid = OccupancyGrid.unknown(4, 4).to_wire()
        fencing = renewed.json()["fencing"]
        wrote = ahead.post(f"/api/v1/places/{pid}/maps", headers=a.headers,
                           json={**grid, "fencing": fencing})
        assert wrote.status_code == 201, wrote.text
        assert ahead.put(f"/api/v1/gateways/{gid}/reservation",
                         headers=a.headers).status_code == 200
        annex = ahead.post("/api/v1/places", json={"name": "annex"}, headers=OP).json()["id"]
        linked = ahead.put(f"/api/v1/gateways/{gid}", headers=a.headers,
                            json={"place_b": annex, "x_b": 0.0, "y_b": 0.0})
        assert linked.status_code == 200, linked.text
        # while to the other agent they stay refused, through either server
        assert right.post(f"/api/v1/places/{pid}/lease", headers=b.headers).status_code == 409
        assert ahead.post(f"/api/v1/gateways/{gid}/reservation",
                          headers=b.headers).status_code == 409
        # the skewed server's agent is not taken for lost by the right one either
        assert right.get(f"/api/v1/agents/{b.id}", headers=OP).json()["state"] == "running"


def test_judged_by_each_process_clock_the_same_skew_hands_both_out(pg_url: str,
                                                                   tmp_path: Path) -> None:
    with _client(pg_url, tmp_path / "a", clock_source="process") as right, \
            _client(pg_url, tmp_path / "b", clock_source="process",
                    clock_offset_s=SKEW_S) as ahead:
        a, b = register(right, "alpha"), register(ahead, "beta")
        assert _claims(right, ahead, a, b) == (201, 201)  # two holders: the fault
