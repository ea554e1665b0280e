"""``create_app(settings)``: the PIKE server as a FastAPI app (built on call, not at import)."""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import resources

from fastapi import FastAPI, Response
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from pike_server import __version__, db, redact
from pike_server.apidocs import install_docs
from pike_server.deps import OperatorDep, PikeDep
from pike_server.domain import Clock
from pike_server.errors import BodyLimitMiddleware, install_error_handlers
from pike_server.fastpath import StateShortcut, state_route
from pike_server.hub import Hub
from pike_server.metrics import Metrics, MetricsMiddleware
from pike_server.overload import InFlightLimit
from pike_server.routes import router
from pike_server.schemas import ErrorPublic, Health
from pike_server.services import Pike
from pike_server.settings import Settings, mask_url, resolve_keys
from pike_server.ws import SessionPolls, ws_router
from shared.errors import ServerUnavailable

log = logging.getLogger(__name__)


def healthz(pike: PikeDep) -> Health:
    """Liveness and database reachability (no key needed)."""
    try:
        pike.check_database()
    except Exception as exc:
        raise ServerUnavailable(f"database unreachable: {type(exc).__name__}") from None
    return Health(status="ok", database=pike.engine.dialect.name, version=__version__)


def metrics(pike: PikeDep, _op: OperatorDep) -> Response:
    """Prometheus text exposition (operator key: a scraper sends it as a bearer token)."""
    return Response(pike.metrics.render(), media_type="text/plain; version=0.0.4")


def dashboard() -> HTMLResponse:
    """The operator's live page (it asks for the operator key, then follows /api/v1/events)."""
    page = resources.files("pike_server").joinpath("static/dashboard.html").read_text("utf-8")
    return HTMLResponse(page)


def create_app(settings: Settings | None = None, *, clock: Clock | None = None) -> FastAPI:
    """The app for ``settings`` (default: from ``PIKE_*``); migrates the schema first.

    ``clock`` (tests) replaces every clock the server reads; without it, leases, reservations
    and liveness go by the database's clock on Postgres (``clock_source``), so that a server
    whose own clock is off cannot hand out what another server's agent holds."""
    settings = settings or Settings()
    operator_key, fleet_key = resolve_keys(settings)
    redact.install(operator_key, fleet_key)
    engine = db.make_engine(settings.effective_database_url)
    if settings.apply_migrations:
        db.upgrade(engine)
    local: Clock | None = None
    if clock is None:
        offset = settings.clock_offset_s
        clock = (lambda: time.time() + offset) if offset else time.time
        shared = (db.database_clock(engine, offset) if settings.clock_source == "database"
                  else None)
        if shared is not None:
            clock, local = shared, time.monotonic
    log.info("PIKE %s on %s; settings: %s", __version__,
             mask_url(settings.effective_database_url), settings.masked())
    met = Metrics()
    hub = Hub()
    pike = Pike(settings, engine, clock, hub, met, operator_key, fleet_key, local_clock=local)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        relay = None
        if settings.fanout and engine.dialect.name == "postgresql":
            from pike_server.fanout import PgRelay

            relay = PgRelay(settings.effective_database_url, hub).start()
            hub.relay = relay
        if settings.gc_freeze:
            gc.collect()
            gc.freeze()
        yield
        hub.relay = None
        pike.live.close()  # a clean stop writes every state taken
        if relay is not None:
            relay.close()
        engine.dispose()

    app = FastAPI(
        title="PIKE",
        version=__version__,
        description="Coordinates AIKE agents: map library, refinement tokens, gateways, commands.",
        lifespan=lifespan,
        docs_url=None,  # served by install_docs from local assets
        redoc_url=None,
    )
    app.state.pike = pike
    app.state.session_polls = SessionPolls(pike)
    app.state.settings = settings
    install_error_handlers(app)
    install_docs(app)
    app.include_router(router)
    app.include_router(ws_router)
    app.add_api_route("/", dashboard, methods=["GET"], include_in_schema=False,
                      response_class=HTMLResponse)
    # the dashboard's script and style, from the package (no CDN: it works offline)
    app.mount("/static", StaticFiles(packages=[("pike_server", "static")]), name="static")
    app.add_api_route("/healthz", healthz, methods=["GET"], tags=["meta"])
    app.add_api_route("/metrics", metrics, methods=["GET"], tags=["meta"],
                      response_class=Response,
                      responses={code: {"model": ErrorPublic} for code in (401, 403, 429)})
    # innermost: inside the body limit, the in-flight limit and the metrics
    app.add_middleware(StateShortcut, pike=pike, route=state_route(router.routes))
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(InFlightLimit, limit=settings.max_in_flight)
    app.add_middleware(MetricsMiddleware, metrics=met)
    return app
