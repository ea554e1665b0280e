"""The HTTP routes under ``/api/v1``: parse, check the caller, call one service, answer."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Path, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from pike_server import render
from pike_server.deps import (
    AgentDep,
    AgentId,
    BearerDep,
    FleetDep,
    GatewayId,
    OperatorDep,
    PikeDep,
    PlaceId,
    ReaderDep,
    Version,
    clean_query,
    require_self,
)
from pike_server.paging import After, Limit, fetch_size, paged
from pike_server.schemas import (
    MAX_ID,
    AgentCreate,
    AgentPublic,
    AgentRegistered,
    AgentStateIn,
    BuildingMapPublic,
    CommandIn,
    CommandPublic,
    CommandsPublic,
    ErrorPublic,
    GatewayCreate,
    GatewayFailureIn,
    GatewayLink,
    GatewayPublic,
    GridIn,
    LeaseGrant,
    LeasePublic,
    MapCreated,
    MapInfo,
    MapPublic,
    Mode,
    OrderIn,
    OrderPublic,
    PlaceCreate,
    PlacePublic,
    PlaceUpdate,
    PositionPublic,
    Shown,
)

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorPublic} for code in (400, 401, 403, 404, 409, 413, 422, 429)
}

router = APIRouter(prefix="/api/v1", responses=_ERRORS, dependencies=[Depends(clean_query)])


# --- agents -----------------------------------------------------------------------------------
@router.post("/agents", status_code=status.HTTP_201_CREATED, tags=["agents"])
def register_agent(body: AgentCreate, pike: PikeDep, _fleet: FleetDep) -> AgentRegistered:
    """Register an agent (fleet key); the answer carries its token, shown only this once."""
    return pike.register_agent(body.name)


@router.get("/agents", tags=["agents"])
def list_agents(
    request: Request,
    response: Response,
    pike: PikeDep,
    _op: OperatorDep,
    limit: Limit = None,
    after: After = None,
    mode: Annotated[Mode | None, Query()] = None,
    place_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    state: Annotated[Shown | None, Query()] = None,
) -> list[AgentPublic]:
    """Every agent with its mode, pose, commanded state and liveness (operator), by id;
    ``limit`` / ``after`` page (Link header), ``mode`` / ``place_id`` / ``state`` filter."""
    items = pike.list_agents(after, fetch_size(limit), mode, place_id, state)
    return paged(request, response, items, limit, lambda a: a.id)


@router.get("/agents/{agent_id}", tags=["agents"])
def get_agent(agent_id: AgentId, pike: PikeDep, caller: ReaderDep) -> AgentPublic:
    """One agent (operator, or the agent itself)."""
    if not caller.is_operator:
        require_self(caller, agent_id)
    return pike.get_agent(agent_id)


@router.put("/agents/{agent_id}/state", tags=["agents"], response_model=AgentPublic)
async def put_state(agent_id: AgentId, body: AgentStateIn, pike: PikeDep, caller: AgentDep
                    ) -> Response:
    """The agent reports its mode, place and pose (only about itself). Taken in memory and
    written to the database within ``PIKE_STATE_FLUSH_INTERVAL_S``; 503 with Retry-After
    while the database does not take them."""
    require_self(caller, agent_id)
    # the hot path runs on the event loop (no database, no thread hop); the answer is
    # serialised once here, not validated again against the response model
    public = pike.put_state_fast(agent_id, body)
    if public is None:
        public = await run_in_threadpool(pike.put_state, agent_id, body)
    return Response(public.model_dump_json(), media_type="application/json")


@router.post("/agents/{agent_id}/commands", status_code=status.HTTP_202_ACCEPTED,
             tags=["commands"])
def command_agent(agent_id: AgentId, body: CommandIn, pike: PikeDep, _op: OperatorDep
                  ) -> CommandPublic:
    """Pause, resume or halt one agent (operator); repeating a command changes nothing.
    Resume of a halted agent is refused (409 agent_halted): give it an order instead."""
    return pike.command(agent_id, body.command)


@router.post("/commands", status_code=status.HTTP_202_ACCEPTED, tags=["commands"])
def command_all(body: CommandIn, pike: PikeDep, _op: OperatorDep) -> CommandsPublic:
    """Pause, resume or halt every agent (operator); resume leaves halted agents halted
    (each shown unchanged: a halted agent needs an order)."""
    return pike.command_all(body.command)


@router.post("/agents/{agent_id}/orders", status_code=status.HTTP_202_ACCEPTED,
             tags=["commands"])
def order_agent(agent_id: AgentId, body: OrderIn, pike: PikeDep, _op: OperatorDep
                ) -> OrderPublic:
    """Give an agent a new job (operator): it ends its current mode, releases what it
    holds and takes this one up, without a restart; delivered over its session now and on
    every reconnect. An order lifts a halt. ``goal``: a place's id (integer) or name."""
    return pike.order(agent_id, body)


# --- places and maps ----------------------------------------------------------------------------
@router.post("/places", status_code=status.HTTP_201_CREATED, tags=["places"])
def create_place(body: PlaceCreate, pike: PikeDep, caller: ReaderDep) -> PlacePublic:
    """Add a place (a room or hallway) to the map library."""
    return pike.create_place(caller, body)


@router.get("/places", tags=["places"])
def list_places(
    request: Request,
    response: Response,
    pike: PikeDep,
    _caller: ReaderDep,
    name: Annotated[str | None, Query(min_length=1, max_length=100)] = None,
    limit: Limit = None,
    after: After = None,
) -> list[PlacePublic]:
    """Every place (or the one named) with its newest map version and refinement token, by
    id; ``limit`` / ``after`` page (Link header)."""
    items = pike.list_places(name, after, fetch_size(limit))
    return paged(request, response, items, limit, lambda p: p.id)


@router.get("/places/{place_id}", tags=["places"])
def get_place(place_id: PlaceId, pike: PikeDep, _caller: ReaderDep) -> PlacePublic:
    """One place."""
    return pike.get_place(place_id)


@router.get("/places/{place_id}/positions", tags=["places"])
def place_positions(place_id: PlaceId, pike: PikeDep, _caller: ReaderDep
                    ) -> list[PositionPublic]:
    """Where the agents in this place say they stand (any agent, or the operator): agents
    plan around each other with it; names, modes and statuses stay the operator's."""
    return pike.place_positions(place_id)


@router.patch("/places/{place_id}", tags=["places"])
def rename_place(place_id: PlaceId, body: PlaceUpdate, pike: PikeDep,
                 caller: ReaderDep) -> PlacePublic:
    """Rename a place (the operator, or the agent holding its refinement token)."""
    return pike.rename_place(caller, place_id, body)


@router.post("/places/{place_id}/lease", status_code=status.HTTP_201_CREATED, tags=["leases"])
def acquire_lease(place_id: PlaceId, pike: PikeDep, caller: AgentDep) -> LeaseGrant:
    """Take the place's refinement token; 409 place_leased with the holder when taken."""
    assert caller.agent_id is not None
    return pike.acquire("place", place_id, caller.agent_id)


@router.put("/places/{place_id}/lease", tags=["leases"])
def renew_lease(place_id: PlaceId, pike: PikeDep, caller: AgentDep) -> LeaseGrant:
    """Renew the caller's token for another TTL; 409 lease_expired once it lapsed."""
    assert caller.agent_id is not None
    return pike.renew("place", place_id, caller.agent_id)


@router.delete("/places/{place_id}/lease", status_code=status.HTTP_204_NO_CONTENT,
               tags=["leases"])
def release_lease(place_id: PlaceId, pike: PikeDep, caller: AgentDep) -> Response:
    """Give the token back; a release by a former holder is ignored."""
    assert caller.agent_id is not None
    pike.release("place", place_id, caller.agent_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/places/{place_id}/maps", status_code=status.HTTP_201_CREATED, tags=["maps"])
def post_map(place_id: PlaceId, body: GridIn, pike: PikeDep, caller: AgentDep) -> MapCreated:
    """Append a map version; only with the current token holder's fencing number."""
    assert caller.agent_id is not None
    return pike.post_map(place_id, caller.agent_id, body)


@router.get("/places/{place_id}/maps", tags=["maps"])
def list_maps(place_id: PlaceId, request: Request, response: Response, pike: PikeDep,
              _caller: ReaderDep, limit: Limit = None, after: After = None,
              author: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None) -> list[MapInfo]:
    """The place's map history, oldest first (without cells); ``limit`` / ``after`` (a
    version) page (Link header), ``author`` (an agent id) filters."""
    items = pike.list_maps(place_id, after, fetch_size(limit), author)
    return paged(request, response, items, limit, lambda m: m.version)


@router.get("/places/{place_id}/maps/latest", tags=["maps"])
def latest_map(place_id: PlaceId, pike: PikeDep, caller: ReaderDep) -> MapPublic:
    """The newest version, as posted; an agent fetching it hears of newer ones."""
    return pike.get_map(place_id, None, caller.agent_id)[0]


@router.get("/places/{place_id}/maps/latest.pgm", tags=["maps"],
            response_class=Response, responses={200: {"content": {"image/x-portable-graymap": {}}}})
def latest_pgm(place_id: PlaceId, pike: PikeDep, caller: ReaderDep) -> Response:
    """The newest version as a ROS map_server PGM (trinary)."""
    grid = pike.get_map(place_id, None, caller.agent_id)[1]
    return Response(render.to_pgm(grid), media_type="image/x-portable-graymap")


@router.get("/places/{place_id}/maps/latest.yaml", tags=["maps"],
            response_class=Response, responses={200: {"content": {"application/yaml": {}}}})
def latest_yaml(place_id: PlaceId, pike: PikeDep, caller: ReaderDep) -> Response:
    """The map_server YAML for ``latest.pgm``."""
    grid = pike.get_map(place_id, None, caller.agent_id)[1]
    return Response(render.to_yaml(grid, "latest.pgm"), media_type="application/yaml")


#: Pixels per cell side of a PNG rendering (``?scale=4``).
Scale = Annotated[int, Query(ge=1, le=render.MAX_SCALE,
                             description="pixels per cell side (1 to 16)")]


@router.get("/places/{place_id}/maps/latest.png", tags=["maps"],
            response_class=Response, responses={200: {"content": {"image/png": {}}}})
def latest_png(place_id: PlaceId, pike: PikeDep, caller: ReaderDep, scale: Scale = 1
               ) -> Response:
    """The newest version as a PNG, each cell ``scale`` pixels square."""
    grid = pike.get_map(place_id, None, caller.agent_id)[1]
    return Response(render.to_png(grid, scale), media_type="image/png")


@router.get("/places/{place_id}/maps/{version}", tags=["maps"])
def get_map(place_id: PlaceId, version: Version, pike: PikeDep, caller: ReaderDep) -> MapPublic:
    """One version, as posted."""
    return pike.get_map(place_id, version, caller.agent_id)[0]


# --- the building map -----------------------------------------------------------------------------
@router.get("/map", tags=["maps"], response_model=BuildingMapPublic)
def building_map(pike: PikeDep, _caller: ReaderDep) -> Response:
    """The place maps merged into one building map (the root place's frame)."""
    # the cache's JSON, rendered once per change (not once per request)
    return Response(pike.map_cache.get().body, media_type="application/json")


@router.get("/map.png", tags=["maps"], response_class=Response,
            responses={200: {"content": {"image/png": {}}}})
def building_map_png(pike: PikeDep, _caller: ReaderDep, scale: Scale = 1) -> Response:
    """The building map as a PNG, each cell ``scale`` pixels square."""
    public, grid = pike.building_map()
    return Response(render.to_png(grid, scale), media_type="image/png",
                    headers=_left_out(public))


@router.get("/map.pgm", tags=["maps"], response_class=Response,
            responses={200: {"content": {"image/x-portable-graymap": {}}}})
def building_map_pgm(pike: PikeDep, _caller: ReaderDep) -> Response:
    """The building map as a ROS map_server PGM (trinary)."""
    public, grid = pike.building_map()
    return Response(render.to_pgm(grid), media_type="image/x-portable-graymap",
                    headers=_left_out(public))


@router.get("/map.yaml", tags=["maps"], response_class=Response,
            responses={200: {"content": {"application/yaml": {}}}})
def building_map_yaml(pike: PikeDep, _caller: ReaderDep) -> Response:
    """The map_server YAML for ``map.pgm``."""
    public, grid = pike.building_map()
    return Response(render.to_yaml(grid, "map.pgm"), media_type="application/yaml",
                    headers=_left_out(public))


def _left_out(public: BuildingMapPublic) -> dict[str, str]:
    """For a rendering: the places left out of the building map (their reasons are in
    ``GET /map``'s ``warnings``)."""
    if not public.left_out:
        return {}
    return {"X-PIKE-Left-Out": ",".join(str(p) for p in public.left_out)}


# --- gateways -------------------------------------------------------------------------------------
@router.post("/gateways", status_code=status.HTTP_201_CREATED, tags=["gateways"])
def create_gateway(body: GatewayCreate, pike: PikeDep, caller: ReaderDep) -> GatewayPublic:
    """Add a doorway joining place_a to place_b (pose in place_a's frame)."""
    return pike.create_gateway(caller, body)


@router.get("/gateways", tags=["gateways"])
def list_gateways(
    request: Request,
    response: Response,
    pike: PikeDep,
    _caller: ReaderDep,
    place_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    impassable: Annotated[bool | None, Query(
        description="true: only gateways agents failed to cross and nobody linked; "
                    "false: only the others")] = None,
    limit: Limit = None,
    after: After = None,
) -> list[GatewayPublic]:
    """Every gateway (or those of one place) with its reservation and failed crossings, by
    id; ``impassable`` filters; ``limit`` / ``after`` page (Link header)."""
    items = pike.list_gateways(place_id, after, fetch_size(limit), impassable)
    return paged(request, response, items, limit, lambda g: g.id)


@router.put("/gateways/{gateway_id}", tags=["gateways"])
def link_gateway(gateway_id: GatewayId, body: GatewayLink, pike: PikeDep, caller: AgentDep
                 ) -> GatewayPublic:
    """Say where a doorway leads (the reservation holder, after crossing it)."""
    assert caller.agent_id is not None
    return pike.link_gateway(caller.agent_id, gateway_id, body)


@router.post("/gateways/{gateway_id}/reservation", status_code=status.HTTP_201_CREATED,
             tags=["gateways"])
def reserve_gateway(gateway_id: GatewayId, pike: PikeDep, caller: AgentDep) -> LeaseGrant:
    """Reserve the doorway before passing it; 409 gateway_reserved with the holder."""
    assert caller.agent_id is not None
    return pike.acquire("gateway", gateway_id, caller.agent_id)


@router.put("/gateways/{gateway_id}/reservation", tags=["gateways"])
def renew_reservation(gateway_id: GatewayId, pike: PikeDep, caller: AgentDep) -> LeaseGrant:
    """Renew the caller's reservation."""
    assert caller.agent_id is not None
    return pike.renew("gateway", gateway_id, caller.agent_id)


@router.delete("/gateways/{gateway_id}/reservation", status_code=status.HTTP_204_NO_CONTENT,
               tags=["gateways"])
def release_reservation(gateway_id: GatewayId, pike: PikeDep, caller: AgentDep) -> Response:
    """Free the doorway; a release by a former holder is ignored."""
    assert caller.agent_id is not None
    pike.release("gateway", gateway_id, caller.agent_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/gateways/{gateway_id}/failures", status_code=status.HTTP_201_CREATED,
             tags=["gateways"])
def report_gateway_failure(gateway_id: GatewayId, body: GatewayFailureIn, pike: PikeDep,
                           caller: AgentDep) -> GatewayPublic:
    """The calling agent could not cross this doorway, and why (one line, at most 200
    characters). Each agent's latest reason is kept until the operator clears them; while
    nobody has linked the gateway it shows ``impassable`` with the newest reason."""
    assert caller.agent_id is not None
    return pike.report_gateway_failure(caller.agent_id, gateway_id, body)


@router.delete("/gateways/{gateway_id}/failures", tags=["gateways"])
def clear_gateway_failures(gateway_id: GatewayId, pike: PikeDep, _op: OperatorDep
                           ) -> GatewayPublic:
    """Forget the doorway's failed crossings (operator): it is no longer impassable and the
    fleet may try it again. Answers the gateway as it is now."""
    return pike.clear_gateway_failures(gateway_id)


# --- leases (operator view) --------------------------------------------------------------------
@router.get("/leases", tags=["leases"])
def list_leases(pike: PikeDep, caller: ReaderDep) -> list[LeasePublic]:
    """Live leases and reservations: all for the operator, its own for an agent."""
    return pike.list_leases(None if caller.is_operator else caller.agent_id)


@router.delete("/leases/{kind}/{resource_id}", tags=["leases"])
def revoke_lease(kind: Literal["place", "gateway"],
                 resource_id: Annotated[int, Path(ge=1, le=MAX_ID)],
                 pike: PikeDep, _op: OperatorDep) -> LeasePublic | None:
    """Take a refinement token (``place``) or a doorway's reservation (``gateway``) back from
    its holder (operator); answers the lease as it was (null: nobody held it)."""
    return pike.revoke_lease(kind, resource_id)


@router.post("/agents/{agent_id}/token", tags=["agents"])
def rotate_token(agent_id: AgentId, pike: PikeDep, caller: AgentDep, cred: BearerDep
                 ) -> AgentRegistered:
    """A fresh token for the agent itself, good for another term; the one it asked with
    stops working (agents rotate before ``token_expires_at``)."""
    require_self(caller, agent_id)
    assert cred is not None  # an agent caller has sent its token
    return pike.rotate_token(agent_id, cred.credentials)


@router.post("/agents/{agent_id}/revoke", tags=["agents"])
def revoke_agent(agent_id: AgentId, pike: PikeDep, _op: OperatorDep) -> AgentPublic:
    """Revoke an agent's token (operator): 401 for it everywhere after; what it held is
    released."""
    return pike.revoke_agent(agent_id)


@router.get("/noop", tags=["meta"], include_in_schema=False)
async def noop() -> dict[str, bool]:
    """A bare endpoint, the benchmark's yardstick (async: no thread hop, the cheapest route
    FastAPI serves)."""
    return {"ok": True}
