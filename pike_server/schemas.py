"""Request and answer models, split by role: ``*Create``/``*In`` in, ``*Public`` out.

Every input model forbids unknown fields (a client never sets ``fencing``, ``holder`` or
``role``), bounds every string, number and list, and refuses NaN and infinities.
"""

from __future__ import annotations

import math
import unicodedata
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    model_validator,
)

MAX_INT = 2**53 - 1
MAX_ID = 2**31 - 1
MAX_COORD_M = 1e6
MAX_SIDE = 4000
MAX_DATA_CHARS = 4 * ((MAX_SIDE * MAX_SIDE + 2) // 3)

Name = Annotated[
    str,
    StringConstraints(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:\-]*$"),
]
Flag = Annotated[
    str, StringConstraints(min_length=1, max_length=40, pattern=r"^[A-Za-z0-9_.:\-]+$")
]
ShortText = Annotated[str, StringConstraints(max_length=200)]
Scalar = ShortText | int | float | bool | None
Id = Annotated[int, Field(ge=1, le=MAX_ID)]
Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]
Angle = Annotated[float, Field(ge=-1000.0, le=1000.0)]
Mode = Literal["exploring", "navigating", "refining", "idle"]
Shown = Literal["running", "paused", "halted", "lost"]


def clean_text(value: Any, where: str = "body") -> None:
    """Raise ValueError if any string in ``value`` (keys included) holds a NUL or a lone
    surrogate: neither can be stored (Postgres refuses both), so both are bad input."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, str):
            if "\x00" in v:
                raise ValueError(f"{where}: text may not hold a NUL character")
            try:
                if not v.isascii():
                    v.encode("utf-8")
            except UnicodeEncodeError:
                raise ValueError(f"{where}: text is not valid Unicode (a lone surrogate)"
                                 ) from None
        elif isinstance(v, dict):
            stack.extend(v.keys())
            stack.extend(v.values())
        elif isinstance(v, list | tuple):
            stack.extend(v)


class In(BaseModel):
    """Base of every input model: strict types (``true`` is no number, ``"1"`` no integer)
    and text that can be stored."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    @model_validator(mode="before")
    @classmethod
    def _storable_text(cls, data: Any) -> Any:
        clean_text(data)
        return data


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# --- agents ---------------------------------------------------------------------------------
#: An agent's name never reads as an id: not digits alone (``pike halt 1`` means agent "1"
#: only by name), and never with the CLI's ``#`` id prefix (the Name pattern refuses it).
def _not_digits_alone(name: str) -> str:
    if name.isdigit():
        raise ValueError("an agent name of digits alone reads as an id; add a letter")
    return name


AgentName = Annotated[Name, AfterValidator(_not_digits_alone)]


class AgentCreate(In):
    name: AgentName


class AgentRegistered(Out):
    id: int
    name: str
    token: str
    #: when the token stops working: rotate it before (POST /agents/{id}/token)
    token_expires_at: datetime | None = None


class AgentStateIn(In):
    mode: Mode
    place_id: Id | None = None
    x: Coord | None = None
    y: Coord | None = None
    theta: Angle | None = None
    battery: Annotated[float, Field(ge=0.0, le=100.0)] | None = None
    status: Annotated[dict[Annotated[str, StringConstraints(max_length=40)], Scalar], Field(
        max_length=32
    )] | None = None


class AgentPublic(Out):
    id: int
    name: str
    mode: str
    state: Shown
    commanded: Literal["running", "paused", "halted"]
    command_version: int
    #: the newest order's version (0: never given one).
    order_version: int = 0
    place_id: int | None
    x: float | None
    y: float | None
    theta: float | None
    battery: float | None
    status: dict[str, Any] | None
    last_seen: datetime | None


class PositionPublic(Out):
    """Where an agent in a place says it stands (in the place's frame): what another agent
    needs to keep off it, and no more."""

    agent_id: int
    state: Shown
    x: float
    y: float
    theta: float | None
    last_seen: datetime | None


class CommandIn(In):
    command: Literal["pause", "resume", "halt"]


class CommandPublic(Out):
    agent_id: int
    name: str
    command: str
    state: str
    command_version: int
    changed: bool


class CommandsPublic(Out):
    command: str
    agents: list[CommandPublic]


OrderMode = Literal["explore", "navigate", "refine"]


class OrderIn(In):
    """A new job: ``goal`` is a place's id (an integer) or its name (a string); navigate
    needs one, refine may name one (else any place), explore takes none."""

    mode: OrderMode
    goal: Annotated[int, Field(ge=1, le=MAX_ID, strict=True)] | Name | None = None


class OrderPublic(Out):
    agent_id: int
    name: str
    mode: OrderMode
    goal: int | None
    goal_name: str | None
    version: int
    #: the agent's commanded state after the order (an order lifts a halt).
    state: str


# --- places and maps -------------------------------------------------------------------------
class Gps(In):
    lat: Annotated[float, Field(ge=-90.0, le=90.0)]
    lon: Annotated[float, Field(ge=-180.0, le=180.0)]


class GpsPublic(Out):
    lat: float
    lon: float


class PlaceCreate(In):
    name: Name
    gps: Gps | None = None
    flags: Annotated[list[Flag], Field(max_length=16)] = []
    features: Annotated[
        dict[Annotated[str, StringConstraints(max_length=40)], Scalar], Field(max_length=64)
    ] = {}


class PlaceUpdate(In):
    """A new name for a place (operator, or the agent holding its refinement token)."""

    name: Name


class LeasePublic(Out):
    kind: Literal["place", "gateway"]
    resource_id: int
    holder: int | None
    holder_name: str | None
    fencing: int
    expires_at: datetime | None


class PlacePublic(Out):
    id: int
    name: str
    gps: GpsPublic | None
    flags: list[str]
    features: dict[str, Any]
    latest_version: int | None
    lease: LeasePublic | None
    created_at: datetime


class GridIn(In):
    """A grid on the wire (nav_msgs/OccupancyGrid) plus the writer's fencing number."""

    resolution: Annotated[float, Field(ge=0.005, le=10.0)]
    origin: Annotated[list[Coord], Field(min_length=3, max_length=3)]
    width: Annotated[int, Field(ge=1, le=MAX_SIDE)]
    height: Annotated[int, Field(ge=1, le=MAX_SIDE)]
    data: Annotated[str, StringConstraints(min_length=4, max_length=MAX_DATA_CHARS)]
    fencing: Annotated[int, Field(ge=0, le=MAX_INT)]


class MapCreated(Out):
    place_id: int
    version: int


class MapInfo(Out):
    place_id: int
    version: int
    resolution: float
    origin: list[float]
    width: int
    height: int
    author: str | None
    author_id: int | None
    fencing: int
    created_at: datetime


class MapPublic(MapInfo):
    data: str


class PlaceOffset(Out):
    place_id: int
    version: int
    x: float
    y: float


class BuildingMapPublic(Out):
    """The merged building map in the root place's frame, a nav_msgs-style grid."""

    root_place: int
    places: list[PlaceOffset]
    resolution: float
    origin: list[float]
    width: int
    height: int
    data: str
    #: places with maps that are not in this map (unreadable, too far out), and why.
    left_out: list[int] = []
    warnings: list[str] = []


# --- gateways ---------------------------------------------------------------------------------
class GatewayCreate(In):
    place_a: Id
    place_b: Id | None = None
    x: Coord
    y: Coord
    width: Annotated[float, Field(ge=0.1, le=5.0)]
    x_b: Coord | None = None
    y_b: Coord | None = None
    #: the heading across the doorway in place_a's frame (radians, CCW from east)
    direction: Annotated[float, Field(ge=-math.pi, le=math.pi)] | None = None
    #: how sure the detector is that this is a doorway (0..1)
    confidence: Annotated[float, Field(ge=0.0, le=1.0)] | None = None


class GatewayLink(In):
    """What lies beyond a doorway, once an agent has crossed it: the place and the doorway's
    pose in that place's frame."""

    place_b: Id
    x_b: Coord
    y_b: Coord


#: the longest reason for a failed crossing (``models.REASON_LEN``; the agent's client cuts
#: its reasons to it), and how many agents' failures a gateway shows (the newest first)
REASON_MAX_CHARS = 200
FAILURES_SHOWN = 5


def _one_line(text: str) -> str:
    if any(unicodedata.category(c) == "Cc" for c in text):
        raise ValueError("a reason is one line of text: no control characters (newline, tab)")
    return text


Reason = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=REASON_MAX_CHARS),
    AfterValidator(_one_line),
]


class GatewayFailureIn(In):
    """Why the calling agent could not cross a doorway (a short line: "blocked 0.3 m past
    the jambs", "no free space beyond")."""

    reason: Reason


class GatewayFailurePublic(Out):
    """One agent's failed crossings of a gateway since the last clear: the latest reason."""

    agent_id: int
    agent: str
    reason: str
    #: how many times this agent failed here since the operator last cleared the gateway
    count: int
    first_at: datetime
    at: datetime


class GatewayPublic(Out):
    id: int
    place_a: int
    place_b: int | None
    x: float
    y: float
    width: float
    x_b: float | None
    y_b: float | None
    #: the heading across the doorway in place_a's frame (radians, CCW from east), and the
    #: detector's confidence (0..1); None when the agent that found it did not say
    direction: float | None = None
    confidence: float | None = None
    reservation: LeasePublic | None
    #: failed by at least one agent and not linked (nobody has got through)
    impassable: bool = False
    #: the newest failure's reason while impassable, else None
    impassable_reason: str | None = None
    #: how many agents failed to cross it since the last clear
    failed_agents: int = 0
    #: those agents' latest failures, newest first, at most ``FAILURES_SHOWN``
    failures: list[GatewayFailurePublic] = []


class LeaseGrant(Out):
    kind: Literal["place", "gateway"]
    resource_id: int
    holder: int
    fencing: int
    expires_at: datetime
    ttl_s: float


class Health(Out):
    status: str
    database: str
    version: str


class ErrorPublic(Out):
    code: str
    detail: str
