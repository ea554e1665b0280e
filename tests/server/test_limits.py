"""Rate limits and quotas per credential, answered 429 with Retry-After; failed authentication
slowed down. Every test counts requests on the test's clock (the limiter's), never wall time;
the expected counts and waits follow from the per-minute settings each test chooses."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Float, literal

from pike_server import db
from pike_server.app import create_app
from pike_server.limits import Limiter, SharedLimiter
from shared.errors import TooManyRequests
from shared.grid import OccupancyGrid
from tests.server.conftest import FLEET, OP, FakeClock, make_settings, register


@pytest.fixture
def limited(db_url: str, tmp_path: Path, clock: FakeClock) -> Iterator[TestClient]:
    settings = make_settings(db_url, tmp_path / "data", rate_registrations_per_min=5,
                             rate_places_per_min=3, rate_map_versions_per_min=4,
                             rate_map_bytes_per_min=4096, rate_auth_failures_per_min=10)
    app = create_app(settings, clock=clock)
    with TestClient(app) as c:
        yield c
    app.state.pike.engine.dispose()


def _refused(r: object, retry_after: int) -> None:
    assert r.status_code == 429, r.text  # type: ignore[attr-defined]
    assert r.json()["code"] == "rate_limited"  # type: ignore[attr-defined]
    assert r.headers["Retry-After"] == str(retry_after)  # type: ignore[attr-defined]


def test_registrations_are_limited_per_minute(limited: TestClient, clock: FakeClock) -> None:
    codes = [limited.post("/api/v1/agents", json={"name": f"a{i}"}, headers=FLEET).status_code
             for i in range(8)]
    assert codes == [201] * 5 + [429] * 3
    # one registration comes back every 60 / 5 = 12 s
    _refused(limited.post("/api/v1/agents", json={"name": "late"}, headers=FLEET), 12)
    clock.advance(12)
    assert limited.post("/api/v1/agents", json={"name": "late"}, headers=FLEET
                        ).status_code == 201
    assert limited.post("/api/v1/agents", json={"name": "later"}, headers=FLEET
                        ).status_code == 429


def test_places_are_limited_per_credential(limited: TestClient) -> None:
    a, b = register(limited, "alpha"), register(limited, "beta")
    names = (f"p{i}" for i in itertools.count())

    def place(who: dict[str, str]) -> int:
        return limited.post("/api/v1/places", json={"name": next(names)}, headers=who
                            ).status_code

    assert [place(a.headers) for _ in range(5)] == [201, 201, 201, 429, 429]
    assert place(b.headers) == 201  # another agent has its own allowance
    assert place(OP) == 201  # and so has the operator


def test_map_versions_and_bytes_are_limited_per_agent(limited: TestClient,
                                                      clock: FakeClock) -> None:
    a = register(limited, "alpha")
    pid = limited.post("/api/v1/places", json={"name": "hall"}, headers=OP).json()["id"]
    f = limited.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
    small = {**OccupancyGrid.unknown(3, 3).to_wire(), "fencing": f}  # 12 base64 characters
    codes = [limited.post(f"/api/v1/places/{pid}/maps", json=small, headers=a.headers
                          ).status_code for _ in range(6)]
    assert codes == [201] * 4 + [429] * 2
    clock.advance(60)  # a minute later the allowance is whole again (the lease is new)
    f = limited.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
    # 40 x 40 cells: 1600 bytes, 2136 base64 characters; 4096 a minute lets one through
    big = {**OccupancyGrid.unknown(40, 40).to_wire(), "fencing": f}
    assert len(big["data"]) == 2136
    assert limited.post(f"/api/v1/places/{pid}/maps", json=big, headers=a.headers
                        ).status_code == 201
    r = limited.post(f"/api/v1/places/{pid}/maps", json=big, headers=a.headers)
    # 4096 - 2136 = 1960 left: 176 more to wait for, at 4096 a minute: 2.6 s, so 3
    _refused(r, 3)
    clock.advance(3)
    assert limited.post(f"/api/v1/places/{pid}/maps", json=big, headers=a.headers
                        ).status_code == 201


def test_failed_authentication_is_slowed_down(limited: TestClient, clock: FakeClock) -> None:
    a = register(limited, "alpha")
    wrong = {"Authorization": "Bearer pka_wrong-token-that-is-not-ours"}
    codes = [limited.get("/api/v1/places", headers=wrong).status_code for _ in range(14)]
    assert codes == [401] * 10 + [429] * 4
    # while the address is slowed down nothing it sends is checked, a right key neither
    _refused(limited.get("/api/v1/places", headers=a.headers), 6)
    _refused(limited.get("/api/v1/places", headers=OP), 6)
    clock.advance(6)  # 60 / 10: one try comes back
    assert limited.get("/api/v1/places", headers=a.headers).status_code == 200
    assert limited.get("/api/v1/places", headers=wrong).status_code == 401
    assert limited.get("/api/v1/places", headers=OP).status_code == 429
    assert limited.get("/healthz").status_code == 200  # no key: nothing to slow down


def test_limits_hold_across_server_processes_on_one_database(
        db_url: str, tmp_path: Path, clock: FakeClock) -> None:
    settings = make_settings(db_url, tmp_path / "data", rate_registrations_per_min=5,
                             rate_places_per_min=3)
    with TestClient(create_app(settings, clock=clock)) as one, \
            TestClient(create_app(settings, clock=clock)) as two:
        servers = itertools.cycle((one, two))
        codes = [next(servers).post("/api/v1/agents", json={"name": f"a{i}"},
                                    headers=FLEET).status_code for i in range(8)]
        assert codes == [201] * 5 + [429] * 3  # five in all, not five through each
        clock.advance(60)
        alpha = register(one, "alpha")
        made = [next(servers).post("/api/v1/places", json={"name": f"p{i}"},
                                   headers=alpha.headers).status_code for i in range(5)]
        assert made == [201] * 3 + [429] * 2


@pytest.fixture(params=["process", "database"])
def limiter(request: pytest.FixtureRequest, db_url: str) -> Iterator[
        tuple[Limiter | SharedLimiter, list[float]]]:
    """Each kind of limiter on a clock the test sets (the database's: that of its
    statements, set from the test)."""
    now = [0.0]
    if request.param == "process":
        yield Limiter(lambda: now[0]), now
        return
    engine = db.make_engine(db_url)
    db.upgrade(engine)
    yield SharedLimiter(engine, lambda: literal(now[0], Float)), now
    engine.dispose()


def test_a_bucket_refills_at_its_rate_and_never_past_a_minutes_allowance(
        limiter: tuple[Limiter | SharedLimiter, list[float]]) -> None:
    lim, now = limiter
    for _ in range(6):
        lim.take("x", "me", 6)
    with pytest.raises(TooManyRequests) as exc:
        lim.take("x", "me", 6)
    assert exc.value.extra["retry_after_s"] == 10
    assert lim.wait_s("x", "me", 6) == pytest.approx(10.0)
    now[0] = 25.0  # 2.5 tokens back
    lim.take("x", "me", 6, cost=2.5)
    assert lim.wait_s("x", "me", 6) == pytest.approx(10.0)
    now[0] = 10_000.0  # idle for hours: a minute's allowance, no more
    for _ in range(6):
        lim.take("x", "me", 6)
    assert lim.wait_s("x", "me", 6) > 0
    assert lim.wait_s("x", "you", 6) == 0  # each who has a bucket of its own
    with pytest.raises(TooManyRequests):
        lim.take("x", "you", 6, cost=7)  # more than a minute's worth at once
    assert lim.wait_s("x", "you", 6) == 0  # and a refusal takes nothing
