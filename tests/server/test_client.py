"""The agent's client library against the app in-process: typed errors mirror server codes."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from aike_agent.client import PikeClient
from shared.errors import (
    Forbidden,
    GatewayBusy,
    Halted,
    NameTaken,
    NotAuthorized,
    NotFound,
    PlaceLeased,
    ServerUnavailable,
    StaleFencing,
)
from shared.grid import OccupancyGrid
from tests.server.conftest import FLEET_KEY, OPERATOR_KEY, TestClient, free_port


def test_client_round_trip_and_typed_errors(client: TestClient) -> None:
    a = PikeClient("http://testserver", http=client)
    b = PikeClient("http://testserver", http=client)
    op = PikeClient("http://testserver", OPERATOR_KEY, http=client)
    ra = a.register("alpha", FLEET_KEY)
    rb = b.register("beta", FLEET_KEY)
    with pytest.raises(NameTaken):
        PikeClient("http://testserver", http=client).register("alpha", FLEET_KEY)
    a.put_state(ra.id, "exploring", x=1.0, y=2.0, theta=0.0, battery=90)
    with pytest.raises(Forbidden):
        a.put_state(rb.id, "idle")
    place = a.create_place("hall", gps=(40.0, -105.0), flags=["elevator"])
    lease = a.acquire_lease(place["id"])
    with pytest.raises(PlaceLeased) as taken:
        b.acquire_lease(place["id"])
    assert taken.value.holder == ra.id and taken.value.expires_at
    grid = OccupancyGrid.unknown(6, 7)
    grid.data[2, 3] = 1.0
    assert a.post_map(place["id"], grid, lease.fencing) == 1
    with pytest.raises(StaleFencing):
        a.post_map(place["id"], grid, lease.fencing + 5)
    stored = b.map(place["id"])
    assert stored.version == 1 and stored.author == "alpha"
    assert np.array_equal(stored.grid.data, grid.data)
    assert a.renew_lease(place["id"]).fencing == lease.fencing
    a.release_lease(place["id"])
    gw = a.create_gateway(place["id"], 1.0, 0.0, 0.9)
    a.reserve_gateway(gw["id"])
    with pytest.raises(GatewayBusy) as busy:
        b.reserve_gateway(gw["id"])
    assert busy.value.holder == ra.id
    op.command(rb.id, "halt")
    with pytest.raises(Halted):
        b.acquire_lease(place["id"])
    with pytest.raises(NotFound):
        op.agent(999)
    with pytest.raises(NotAuthorized):
        PikeClient("http://testserver", "pka_bogus", http=client).places()
    assert [x["name"] for x in op.agents()] == ["alpha", "beta"]
    assert op.healthz()["status"] == "ok"


def test_client_says_server_unavailable_when_nothing_listens() -> None:
    with PikeClient(f"http://127.0.0.1:{free_port()}", "k",
                    timeout=httpx.Timeout(2.0, connect=1.0)) as c, \
            pytest.raises(ServerUnavailable):
        c.places()
