"""Request dependencies as module-level ``Annotated`` aliases: who is asking, and may they."""

from __future__ import annotations

import math
from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from pike_server.schemas import MAX_ID, clean_text
from pike_server.services import Caller, Pike
from shared.errors import Forbidden, InvalidInput, NotAuthorized, TooManyRequests

_bearer = HTTPBearer(auto_error=False, description="operator key, fleet key or agent token")
#: the bearer credential as sent (None without one)
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


# The dependencies are coroutines: they do no blocking I/O (authentication only reaches for the
# database in a worker thread, at most once a second per agent), and a sync dependency would
# cost a thread-pool hop per request.


async def get_pike(request: Request) -> Pike:
    """The app's service layer."""
    pike: Pike = request.app.state.pike
    return pike


PikeDep = Annotated[Pike, Depends(get_pike)]


async def clean_query(request: Request) -> None:
    """422 for a query or path that holds text no database can store (a NUL, say): refused
    here, alike on SQLite and Postgres, instead of failing in the database."""
    try:
        clean_text([*request.query_params.keys(), *request.query_params.values(),
                    *(str(v) for v in request.path_params.values())], "query")
    except ValueError as exc:
        raise InvalidInput(str(exc)) from None


async def get_caller(
    request: Request,
    pike: PikeDep,
    cred: BearerDep,
) -> Caller:
    """401 unless the bearer is the operator key, the fleet key or an agent's token; 429,
    unchecked, from an address that failed too often of late (guessing is slowed down)."""
    if cred is None or not cred.credentials:
        raise NotAuthorized("send Authorization: Bearer <key or token>")
    address = request.client.host if request.client else "unknown"
    per = pike.settings.rate_auth_failures_per_min
    wait = pike.limits.wait_s("failed authentications", address, per)
    if wait > 0:
        raise TooManyRequests(f"too many failed authentications from {address}; try again "
                              f"in {wait:.0f} s", retry_after_s=max(1, math.ceil(wait)))
    try:
        caller = pike.authenticate_fast(cred.credentials)
        if caller is None:
            caller = await run_in_threadpool(pike.authenticate, cred.credentials)
    except NotAuthorized:
        pike.limits.take("failed authentications", address, per)
        raise
    return caller


CallerDep = Annotated[Caller, Depends(get_caller)]


async def require_operator(caller: CallerDep) -> Caller:
    if not caller.is_operator:
        raise Forbidden("this route is for the operator key")
    return caller


async def require_fleet(caller: CallerDep) -> Caller:
    if caller.role != "fleet":
        raise Forbidden("agents are registered with the fleet key")
    return caller


async def require_agent(caller: CallerDep) -> Caller:
    if caller.role != "agent":
        raise Forbidden("this route is for an agent's own token")
    return caller


async def require_agent_or_operator(caller: CallerDep) -> Caller:
    if caller.role not in ("agent", "operator"):
        raise Forbidden("this route is for agents and the operator")
    return caller


OperatorDep = Annotated[Caller, Depends(require_operator)]
FleetDep = Annotated[Caller, Depends(require_fleet)]
AgentDep = Annotated[Caller, Depends(require_agent)]
ReaderDep = Annotated[Caller, Depends(require_agent_or_operator)]

AgentId = Annotated[int, Path(ge=1, le=MAX_ID, description="agent id")]
PlaceId = Annotated[int, Path(ge=1, le=MAX_ID, description="place id")]
GatewayId = Annotated[int, Path(ge=1, le=MAX_ID, description="gateway id")]
Version = Annotated[int, Path(ge=1, le=MAX_ID, description="map version")]


def require_self(caller: Caller, agent_id: int) -> int:
    """An agent acts only as itself."""
    if caller.agent_id != agent_id:
        raise Forbidden("an agent acts only as itself")
    return agent_id
