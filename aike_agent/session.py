"""The agent's standing with the PIKE server: its session and state reports, the operator's
commands and orders as they arrive, the leases and reservations it holds (renewed in time, each
renewal the proof that lets the robot go on), and what it reports to the library: places,
their maps and gateways.

``AgentBase`` holds the agent's state; the behaviours (``aike_agent.place_map``,
``aike_agent.pose``, ``aike_agent.crossing``, ``aike_agent.modes``) build on it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from aike_agent.client import AgentSession, Lease, PikeClient
from aike_agent.doorway import DOOR_MAX_M
from aike_agent.guard import (
    Clock,
    Control,
    Deadlines,
    GuardedRobot,
    Order,
)
from aike_agent.naming import place_name
from aike_agent.robot.base import Robot, normalize_angle
from shared.errors import (
    Conflict,
    NotAuthorized,
    NotFound,
    PikeError,
    ServerUnavailable,
)
from shared.grid import OccupancyGrid
from shared.merge import place_offsets

if TYPE_CHECKING:  # the place mapping builds on this module
    from aike_agent.place_map import PlaceResult

log = logging.getLogger(__name__)

#: Gateways closer than this (m) in one place's frame are one doorway.
SAME_GATEWAY_M = 0.8
#: A gateway this near the doorway a place was entered by is that doorway seen again from
#: inside (its opening, or a gap in the sonar map beside a jamb): one doorway's reach
#: (``SAME_GATEWAY_M``) and half the widest doorway (``doorway.DOOR_MAX_M``) along its wall.
ENTRY_SAME_M = SAME_GATEWAY_M + DOOR_MAX_M / 2
#: Held leases and reservations are renewed at least this often (the server's TTLs are
#: longer), and thrice within each deadline of the right to move.
RENEW_EVERY_S = 3.0


@dataclass
class Here:
    """The place the agent is in and where that place's frame lies in its odometry."""

    place_id: int
    home_odom: tuple[float, float]


class AgentBase:
    """One agent's state and its dealings with the server: a robot, a PIKE client acting as
    this agent, and its session."""

    def __init__(
        self,
        client: PikeClient,
        agent_id: int,
        name: str,
        robot: Robot,
        session: AgentSession | None = None,
        state_period_s: float = 0.5,
        max_steps: int | None = None,
        seed: int = 0,
        handlers: dict[str, Callable[[Any, int], None]] | None = None,
        start_pose: tuple[float, float] | None = None,
        clock: Clock = time.monotonic,
        deadlines: Deadlines | None = None,
        order_seen: int = 0,
    ) -> None:
        self.client = client
        self.agent_id = agent_id
        self.name = name
        #: the agent's clock for the right to move (the simulator's clock in tests).
        self.clock = clock
        self.control = Control(clock=clock, deadlines=deadlines or Deadlines())
        self.robot = GuardedRobot(robot, self.control)
        self.session = session
        self.state_period_s = state_period_s
        #: each place's step budget: None is the explorer's automatic one (Explorer.budget,
        #: growing with the place's mapped area), so a hall or a long corridor is not cut short.
        self.max_steps = max_steps
        self.seed = seed
        self.handlers = handlers or {}
        #: Where the robot stands in the start place's frame when the operator knows it
        #: (robots set down at a dock of known layout, facing north): then the start place's
        #: frame is the dock's, whoever maps it, and nobody needs to localise in it.
        self.start_pose = start_pose
        self.mode = "idle"
        self.here: Here | None = None
        self.held_leases: set[int] = set()
        self.held_reservations: set[int] = set()
        self._fencing: dict[int, int] = {}
        #: gateways this agent gave up on without telling the server (it could not be
        #: reached): this agent leaves them on its own
        self.skipped: set[int] = set()
        #: gateways whose way there failed, and how often (see ``ROUTE_ATTEMPTS``).
        self.route_failures: dict[int, int] = {}
        #: gateways whose last failed crossing had another robot by: tried once more
        self.second_chance: set[int] = set()
        self.fault: str | None = None
        self._shortest_ttl = math.inf  # of the leases granted: renewals come thrice per TTL
        self.events: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._reporter: threading.Thread | None = None
        #: the newest order version this agent knows of (orders up to it are not taken up).
        self.order_seen = order_seen
        #: state messages sent over the session and not yet acknowledged: seq -> sent at.
        self._unacked: dict[int, float] = {}
        self._seq = 0
        self._last_acked_at: float | None = None
        self._renewed_at = -math.inf
        #: held while reporting and renewing, and while giving a lease or reservation back
        self._beat = threading.Lock()
        self._ack_lock = threading.Lock()  # acks come on the session's thread mid-heartbeat

    def on_message(self, msg: dict[str, Any]) -> None:
        """The session's callback: commands change the commanded state at once, an order
        ends the mode to start the one ordered, an ack proves the link was live."""
        kind = msg.get("type")
        if kind == "ack" and isinstance(msg.get("seq"), int):
            self._acked(int(msg["seq"]))
        elif kind == "revoked":
            self._refused(str(msg.get("detail") or "the server refuses this agent's token"))
        elif kind == "order":
            order = Order.from_message(msg)
            if order is not None and order.version > self.order_seen:
                self.order_seen = order.version
                log.info("%s: ordered to %s %s", self.name, order.mode, order.goal_name or "")
                self.control.order(order)
                self.robot.stop()
        if kind == "command":
            state = msg.get("state") or {
                "pause": "paused",
                "resume": "running",
                "halt": "halted",
            }.get(str(msg.get("command")))
            if state in ("running", "paused", "halted"):
                log.info("%s: commanded %s", self.name, state)
                self.control.set(str(state))
                if state != "running":
                    self.robot.stop()

    def _refused(self, why: str) -> None:
        """The server refuses the agent's token (revoked, expired): stop, for good."""
        if self.control.revoked is None:
            log.error("%s: %s; stopping for good", self.name, why)
        self.control.revoke(why)
        self.robot.stop()

    def start(self) -> None:
        """Start reporting state (over the session when connected, else over HTTP)."""
        self._reporter = threading.Thread(
            target=self._report_loop, daemon=True, name=f"aike-report-{self.name}"
        )
        self._reporter.start()

    def stop(self) -> None:
        """Stop reporting; the robot is stopped."""
        self._stop.set()
        self.robot.stop()
        if self._reporter is not None:
            self._reporter.join(5.0)

    def pose_in_place(self) -> tuple[float, float, float]:
        """The pose in the current place's frame."""
        o = self.robot.odometry()
        hx, hy = self.here.home_odom if self.here else (0.0, 0.0)
        return o.x - hx, o.y - hy, o.theta

    def _report_loop(self) -> None:
        while not self._stop.wait(self.state_period_s):
            self.heartbeat()

    def heartbeat(self) -> None:
        """Report the state, and renew what is held when due (the report thread calls this
        every ``state_period_s``; a test may call it on simulated time instead)."""
        with self._beat:
            self.report()
            d = self.control.deadlines
            every = min(RENEW_EVERY_S, self._shortest_ttl / 3, d.lease_s / 3)
            if self.held_reservations:
                every = min(every, d.doorway_s / 3)
            if self.clock() - self._renewed_at >= every:
                self.renew_all()

    def renew_all(self) -> None:
        """Renew every held lease and reservation. Each answer proves the right to go on;
        one the server refuses (lapsed, taken by another) is lost, and the mode ends."""
        self._renewed_at = self.clock()
        for kind, held, renew in (
            ("place", self.held_leases, self.client.renew_lease),
            ("gateway", self.held_reservations, self.client.renew_reservation),
        ):
            for rid in list(held):
                sent_at = self.clock()
                try:
                    renew(rid)
                except NotAuthorized as exc:
                    self._refused(f"renewal refused: {exc}")
                    return
                except (NotFound, Conflict) as exc:
                    # gone for good: stop now, and the mode ends at its next checkpoint
                    log.warning("%s: %s %d lost: %s", self.name, kind, rid, exc)
                    held.discard(rid)
                    self.control.heard(sent_at)
                    self.control.lost(kind, rid, str(exc))
                    self.robot.stop()
                except PikeError as exc:  # no answer: the deadline stops the robot
                    log.info("%s: %s %d not renewed: %s", self.name, kind, rid, exc)
                else:
                    if rid in held:  # not released meanwhile
                        self.control.held(kind, rid, sent_at)

    def _acked(self, seq: int) -> None:
        """The server acknowledged state message ``seq`` (and, in order, every one before)."""
        with self._ack_lock:
            sent_at = self._unacked.pop(seq, None)
            for old in [k for k in self._unacked if k < seq]:
                del self._unacked[old]
            if sent_at is not None:
                self._last_acked_at = sent_at
        if sent_at is not None:
            self.control.heard(sent_at)

    def report(self) -> None:
        """Send the state once. Over the session it carries a ``seq`` whose ``ack`` proves
        the link (a send that succeeds proves nothing); when the session is down, or has
        not been acknowledged for half the link deadline, over HTTP, whose answer does."""
        x, y, th = self.pose_in_place()
        place = self.here.place_id if self.here else None
        status: dict[str, Any] = {"fault": self.fault} if self.fault else {}
        still = self.control.holding
        if still is not None:
            status["still"] = still[:200]  # why the robot is held still, for the operator
        status_or_none = status or None
        now = self.clock()
        over_session = self.session is not None and self.session.connected.is_set()
        if over_session and self.session is not None:
            with self._ack_lock:
                self._seq += 1
                seq = self._seq
                self._unacked[seq] = now
                if len(self._unacked) > 64:  # never answered: forget the oldest
                    del self._unacked[min(self._unacked)]
                acked = self._last_acked_at
            over_session = self.session.send_state(
                self.mode, place_id=place, x=x, y=y, theta=th, status=status_or_none, seq=seq
            )
            half = self.control.deadlines.link_s / 2
            if acked is None or now - acked > half:
                over_session = False  # the session may be dead: ask over HTTP too
        if not over_session:
            try:
                self.client.put_state(
                    self.agent_id, self.mode, place_id=place, x=x, y=y, theta=th,
                    status=status_or_none,
                )
            except ServerUnavailable as exc:
                log.debug("state not delivered: %s", exc)
            except NotAuthorized as exc:  # an answer, and it takes the right away
                self._refused(f"state refused: {exc}")
            except PikeError as exc:  # refused, but an answer: the server is there
                log.warning("%s: state refused: %s", self.name, exc)
                self.control.heard(now)
            else:
                self.control.heard(now)

    def release_all(self) -> None:
        """Give back every lease and reservation (halt, end of mode, shutdown)."""
        for pid in list(self.held_leases):
            self._release_lease(pid)
        for gid in list(self.held_reservations):
            self._release_gateway(gid)

    @staticmethod
    def _quiet(fn: Callable[[], object]) -> None:
        try:
            fn()
        except PikeError as exc:
            log.info("ignored: %s", exc)

    def _odom_xy(self) -> tuple[float, float]:
        o = self.robot.odometry()
        return (o.x, o.y)

    def _upload(
        self,
        here: Here,
        result: PlaceResult,
        keep_lease: bool,
        entry: tuple[float, float] | None = None,
    ) -> None:
        """Upload the place map under its lease and register its gateways (not the one we
        came in through, nor one already known)."""
        pid = here.place_id
        fencing = self._fencing[pid] if pid in self.held_leases else self._lease(pid).fencing
        self.client.post_map(pid, result.grid_place_frame, fencing)
        known = [
            (float(g["x"]), float(g["y"]))
            if int(g["place_a"]) == pid
            else (float(g.get("x_b") or 0.0), float(g.get("y_b") or 0.0))
            for g in self.client.gateways(pid)
        ]
        everywhere = self.client.gateways() if result.gateways_place_frame else []
        for gw in result.gateways_place_frame:
            if any(math.hypot(gw.x - kx, gw.y - ky) < SAME_GATEWAY_M for kx, ky in known):
                continue
            if entry is not None and math.hypot(gw.x - entry[0], gw.y - entry[1]) < ENTRY_SAME_M:
                continue  # the doorway it came in by, seen again a little along its wall
            twin = self._twin_elsewhere(pid, (gw.x, gw.y), everywhere)
            if twin is None:
                self.client.create_gateway(pid, gw.x, gw.y, gw.width,
                                           direction=normalize_angle(gw.direction),
                                           confidence=min(max(gw.confidence, 0.0), 1.0))
            else:
                log.info("%s: a doorway of place %d at (%.2f, %.2f) is gateway %d, from its far "
                         "side: not registered again", self.name, pid, gw.x, gw.y, twin)
            known.append((gw.x, gw.y))
        if not keep_lease:
            self._release_lease(pid)

    def _twin_elsewhere(
        self, pid: int, at: tuple[float, float], gateways: list[dict[str, Any]]
    ) -> int | None:
        """An unexplored gateway of another place that lies where a doorway of place ``pid``
        at ``at`` (its frame) does (within ``SAME_GATEWAY_M``, the places laid out by their
        links): the same doorway seen from its far side, or None. It is not registered again:
        two gateways for one doorway are two reservations, and two robots could cross it at
        once from its two sides. Nor are the two linked: only a crossing proves a doorway
        joins two places (two gaps in the sonar map either side of one wall would not)."""
        offsets = place_offsets(
            sorted({int(g[k]) for g in gateways for k in ("place_a", "place_b")
                    if g.get(k) is not None} | {pid}), gateways, root=pid)
        for g in gateways:
            a = int(g["place_a"])
            if g.get("place_b") is not None or a == pid or a not in offsets:
                continue
            ox, oy = offsets[a]
            if math.hypot(float(g["x"]) + ox - at[0], float(g["y"]) + oy - at[1]) < SAME_GATEWAY_M:
                return int(g["id"])
        return None

    def _lease(self, place_id: int) -> Lease:
        sent_at = self.clock()
        lease = self.client.acquire_lease(place_id)
        self._shortest_ttl = min(self._shortest_ttl, lease.ttl_s)
        self.held_leases.add(place_id)
        self._fencing[place_id] = lease.fencing
        self.control.held("place", place_id, sent_at)
        return lease

    def _reserve(self, gid: int) -> Lease:
        sent_at = self.clock()
        grant = self.client.reserve_gateway(gid)
        self._shortest_ttl = min(self._shortest_ttl, grant.ttl_s)
        self.held_reservations.add(gid)
        self.control.held("gateway", gid, sent_at)
        return grant

    def _release_lease(self, place_id: int) -> None:
        # after any renewal in flight: a renewal answered "lapsed" because this release got
        # there first would be taken for a lease lost, and end the mode
        with self._beat:
            self.held_leases.discard(place_id)
            self.control.released("place", place_id)
            self._quiet(lambda: self.client.release_lease(place_id))

    def _release_gateway(self, gid: int) -> None:
        with self._beat:  # after any renewal in flight (see ``_release_lease``)
            self.held_reservations.discard(gid)
            self.control.released("gateway", gid)
            self._quiet(lambda: self.client.release_gateway(gid))

    def _place_id_by_name(self, name: str) -> int | None:
        for p in self.client.places():
            if p["name"] == name:
                return int(p["id"])
        return None

    def _name_place(self, place_id: int, grid: OccupancyGrid) -> None:
        """Name a newly mapped place for people ("room-4"), while holding its token; a name
        someone else took first leaves the provisional one."""
        name = place_name(grid, place_id)
        try:
            self.client.rename_place(place_id, name)
        except PikeError as exc:
            log.info("%s: place %d keeps its name (%s)", self.name, place_id, exc)

    def _create_place(self, name: str) -> int:
        try:
            return int(self.client.create_place(name)["id"])
        except PikeError:
            found = self._place_id_by_name(name)
            if found is None:
                raise
            return found

