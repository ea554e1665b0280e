"""The database tables (SQLAlchemy 2). Times are float seconds since the epoch (UTC).

One ``leases`` table serves both kinds of lease, refinement tokens (kind ``place``) and gateway
reservations (kind ``gateway``), so the rule that keeps them exclusive lives in one place
(``pike_server.services.leases``): a row per resource, claimed by a conditional UPDATE.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

NAME_LEN = 100
MODE_LEN = 16
#: the longest reason an agent gives for a failed gateway crossing (characters)
REASON_LEN = 200


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Agent(Base):
    __tablename__ = "agents"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LEN), unique=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    #: when the token stops working (epoch seconds); None: never (agents from before 0003)
    token_expires_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    mode: Mapped[str] = mapped_column(String(MODE_LEN), default="idle")
    place_id: Mapped[int | None] = mapped_column(ForeignKey("places.id"), nullable=True)
    x: Mapped[float | None] = mapped_column(Float, nullable=True)
    y: Mapped[float | None] = mapped_column(Float, nullable=True)
    theta: Mapped[float | None] = mapped_column(Float, nullable=True)
    battery: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    #: commanded state: running / paused / halted, with a version that grows on every change.
    commanded: Mapped[str] = mapped_column(String(MODE_LEN), default="running")
    command_version: Mapped[int] = mapped_column(Integer, default=0)
    #: the operator's latest order (a job: explore / navigate / refine, with a goal place),
    #: with a version that grows on every order; 0: never given one.
    order_mode: Mapped[str | None] = mapped_column(String(MODE_LEN), nullable=True)
    order_goal: Mapped[int | None] = mapped_column(Integer, nullable=True)
    order_version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    last_seen: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[float] = mapped_column(Float)


class Place(Base):
    __tablename__ = "places"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LEN), unique=True)
    gps_lat: Mapped[float | None] = mapped_column(Float, nullable=True)
    gps_lon: Mapped[float | None] = mapped_column(Float, nullable=True)
    flags: Mapped[list[str]] = mapped_column(JSON, default=list)
    features: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_by: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[float] = mapped_column(Float)


class MapVersion(Base):
    """One version of a place's map; never updated, never deleted (append-only)."""

    __tablename__ = "map_versions"
    __table_args__ = (
        UniqueConstraint("place_id", "version", name="uq_map_versions_place_version"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    place_id: Mapped[int] = mapped_column(ForeignKey("places.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    resolution: Mapped[float] = mapped_column(Float)
    origin_x: Mapped[float] = mapped_column(Float)
    origin_y: Mapped[float] = mapped_column(Float)
    yaw: Mapped[float] = mapped_column(Float)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    #: zlib of the int8 nav_msgs cells, row-major from the lower-left cell.
    cells: Mapped[bytes] = mapped_column(LargeBinary)
    author_id: Mapped[int | None] = mapped_column(ForeignKey("agents.id"), nullable=True)
    fencing: Mapped[int] = mapped_column(BigInteger)
    created_at: Mapped[float] = mapped_column(Float)


class Gateway(Base):
    """A doorway joining place_a to place_b (or to an unexplored space), posed in both frames."""

    __tablename__ = "gateways"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    place_a: Mapped[int] = mapped_column(ForeignKey("places.id"))
    place_b: Mapped[int | None] = mapped_column(ForeignKey("places.id"), nullable=True)
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    width: Mapped[float] = mapped_column(Float)
    x_b: Mapped[float | None] = mapped_column(Float, nullable=True)
    y_b: Mapped[float | None] = mapped_column(Float, nullable=True)
    #: the heading across the doorway in place_a's frame (radians, CCW from east, out of
    #: place_a when its detector knew), and the detector's confidence (0..1); None: not said
    direction: Mapped[float | None] = mapped_column(Float, nullable=True)
    confidence: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_by: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[float] = mapped_column(Float)


class GatewayFailure(Base):
    """An agent's failed crossing of a gateway, with its latest reason. One row per gateway
    and agent (a repeated report updates it), so what is kept stays bounded by agents x
    gateways whatever an agent sends; the operator clears a gateway's rows to have the fleet
    try it again."""

    __tablename__ = "gateway_failures"

    gateway_id: Mapped[int] = mapped_column(ForeignKey("gateways.id"), primary_key=True)
    agent_id: Mapped[int] = mapped_column(ForeignKey("agents.id"), primary_key=True)
    reason: Mapped[str] = mapped_column(String(REASON_LEN))
    #: how many failures this agent reported here since the last clear
    count: Mapped[int] = mapped_column(Integer, default=1)
    first_at: Mapped[float] = mapped_column(Float)
    #: the latest report (epoch seconds)
    at: Mapped[float] = mapped_column(Float)


class Lease(Base):
    """The lease on one resource; a row exists from the resource's creation, holder NULL = free."""

    __tablename__ = "leases"

    kind: Mapped[str] = mapped_column(String(8), primary_key=True)
    resource_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    holder_id: Mapped[int | None] = mapped_column(ForeignKey("agents.id"), nullable=True)
    #: grows by one on every grant, never reused: the fencing number.
    fencing: Mapped[int] = mapped_column(BigInteger, default=0)
    expires_at: Mapped[float] = mapped_column(Float, default=0.0)
    granted_at: Mapped[float] = mapped_column(Float, default=0.0)


class MapWatch(Base):
    """An agent that fetched a place's map, told when a newer version lands."""

    __tablename__ = "map_watches"

    agent_id: Mapped[int] = mapped_column(ForeignKey("agents.id"), primary_key=True)
    place_id: Mapped[int] = mapped_column(ForeignKey("places.id"), primary_key=True)
    #: the newest version this agent fetched.
    seen_version: Mapped[int] = mapped_column(Integer, default=0)


class RateBucket(Base):
    """One rate limit's token bucket (``pike_server.limits.SharedLimiter``): kept here, not in
    a process, so a limit holds across every server process on the database."""

    __tablename__ = "rate_buckets"

    what: Mapped[str] = mapped_column(String(32), primary_key=True)
    who: Mapped[str] = mapped_column(String(64), primary_key=True)
    #: what the bucket held at ``at`` (it refills at the allowance per minute)
    tokens: Mapped[float] = mapped_column(Float)
    at: Mapped[float] = mapped_column(Float)
