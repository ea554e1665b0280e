"""The AIKE fleet agent (paper 2.3, 2.4): exploration, refinement and navigation under PIKE.

An agent holds its websocket session, streams its state, and obeys the operator: *pause* stops
motion at once and holds, *resume* carries on, *halt* stops, releases every lease and
reservation and leaves the mode; an *order* ends the mode and starts the one ordered, without
a restart. The robot moves only while the agent holds the right to (``aike_agent.guard``): a
server that answered within a deadline, and, for each token and reservation held, a renewal
the server confirmed within its deadline. A lease or reservation the server says is gone ends
the mode; the agent never crosses a doorway without a reservation.

Frames: each place has its own frame, that of the map first uploaded for it (origin where its
mapper started). The agent knows where a place's frame lies in its own odometry
(``home_odom``) for the place it is in; crossing a gateway re-anchors it, because a linked
gateway carries its pose in both places' frames.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from aike_agent.client import AgentSession, Lease, PikeClient
from aike_agent.doorway import FEEL_MAX_SLIP_M, feel_along_wall, feel_run, side_sonar
from aike_agent.explorer import ExplorationResult, Explorer
from aike_agent.guard import (
    Clock,
    Control,
    Deadlines,
    GuardedRobot,
    HaltedError,
    Order,
    Preempted,
    RightLost,
    Stop,
)
from aike_agent.mapping.cleanup import crop_known
from aike_agent.mapping.gateways import Gateway
from aike_agent.mapping.local_grid import LOCAL_SIZE_M, apply_scan
from aike_agent.mapping.planning import CLEARANCE_M, astar, free_space, reachable, simplify
from aike_agent.mapping.wall_odometry import (
    map_walls,
    shift_walls,
    slip_between,
    wall_coordinates,
)
from aike_agent.naming import place_name
from aike_agent.robot.base import (
    Robot,
    RobotError,
    ScanRay,
    normalize_angle,
    scan_full_turn,
    turn_rays,
)
from aike_agent.strategies import make_strategy
from aike_agent.strategies.base import anchor_cell
from shared.errors import (
    Conflict,
    GatewayBusy,
    NotFound,
    PikeError,
    PlaceLeased,
    ServerUnavailable,
)
from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.matching import Match, match
from shared.merge import fill_unknown

log = logging.getLogger(__name__)

#: The fleet explores each place by the paper's rule: the wider gateways and the place
#: bounds of issue 9's ``aike`` rule are not yet as good on buildings (held-out building
#: runs found no gateway to follow; docs/REALMAPS.md, issue 16's note), and the fleet's
#: doorway crossing was built for doorways of the paper's width.
FLEET_STRATEGY = "paper"

#: Gateways closer than this (m) in one place's frame are one doorway.
SAME_GATEWAY_M = 0.8
#: How far before and beyond a doorway's centre the crossing starts and ends.
APPROACH_M = 0.6
BEYOND_M = 0.7
#: How far a pose correction may reach, and how good a match it needs.
RELOCALISE_WINDOW_M = 0.6
RELOCALISE_MIN_SCORE = 0.5
RELOCALISE_HEADINGS_RAD = tuple(math.radians(d) for d in (-4, -3, -2, -1, 0, 1, 2, 3, 4))
HEADING_PRIOR_PER_RAD = 1.0
RELOCALISE_MIN_GAIN = 0.08
#: A wall seen this near to where the map has it is that wall (the belief is that far off).
MAP_WALL_M = 0.5
#: A place whose map fits what the robot sees at least this well is the place it believes.
PLACE_CHECK_SCORE = 0.55
NAVIGATION_ATTEMPTS = 3
#: Exploration steps mapped around the robot before matching it against a place's map: a
#: corridor's end looks like much else until enough of it is seen.
LOCALISE_STEPS = 20
#: Robots set down together stand within this of the first one.
START_NEAR_M = 2.0
#: Before a leg longer than this the pose is corrected first.
RELOCALISE_EVERY_M = 1.5
#: The doorway a place was entered by is shut this far past its jambs while it is mapped.
CLOSED_DOOR_MARGIN_M = 0.3
#: Sideways offsets tried, in turn, when a doorway's jamb is in the way.
CROSSING_OFFSETS_M = (0.0, 0.12, -0.12, 0.24, -0.24, 0.36, -0.36)
DRIVE_ATTEMPTS = 20
#: A new place mapped without a single step (the way in was blocked) is mapped again after
#: a pause, this many times.
EMPTY_MAP_RETRIES = 2
EMPTY_MAP_WAIT_S = 1.0
#: Stalls on one leg before planning around the other robots, and how often to do that.
STALLS_BEFORE_DETOUR = 4
DETOURS = 2
#: How far around another robot's reported position a path keeps off (the robot's centre:
#: both bodies' radii, a little more).
OTHER_ROBOT_M = 0.55
#: Held leases and reservations are renewed at least this often (the server's TTLs are
#: longer), and thrice within each deadline of the right to move.
RENEW_EVERY_S = 3.0
#: How the ended modes are reported by ``run``.
MODES = {"explore": "exploring", "navigate": "navigating", "refine": "refining"}


class Blocked(ValueError):
    """The way stays blocked (another robot, most likely)."""


@dataclass
class Here:
    """The place the agent is in and where that place's frame lies in its odometry."""

    place_id: int
    home_odom: tuple[float, float]


class FleetAgent:
    """One agent: a robot, a PIKE client acting as this agent, and its session."""

    def __init__(
        self,
        client: PikeClient,
        agent_id: int,
        name: str,
        robot: Robot,
        session: AgentSession | None = None,
        state_period_s: float = 0.5,
        max_steps: int = 150,
        seed: int = 0,
        handlers: dict[str, Callable[[FleetAgent, int], None]] | None = None,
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
        self.skipped: set[int] = set()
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
        self._beat = threading.Lock()
        self._ack_lock = threading.Lock()  # acks come on the session's thread mid-heartbeat

    # --- commands and state --------------------------------------------------------------
    def on_message(self, msg: dict[str, Any]) -> None:
        """The session's callback: commands change the commanded state at once, an order
        ends the mode to start the one ordered, an ack proves the link was live."""
        kind = msg.get("type")
        if kind == "ack" and isinstance(msg.get("seq"), int):
            self._acked(int(msg["seq"]))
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
            except PikeError as exc:  # refused, but an answer: the server is there
                log.warning("%s: state refused: %s", self.name, exc)
                self.control.heard(now)
            else:
                self.control.heard(now)

    # --- the modes -------------------------------------------------------------------------
    def run(self, mode: str, goal: int | str | None = None) -> str:
        """Run one mode to its end; returns how it ended: done, halted, preempted (a new
        order waits), or failed: why (a lease or reservation lost, a robot fault, ...).
        ``goal``: a place id (int, or ``#3``) or name."""
        self.mode = MODES.get(mode, mode)
        self.control.new_mode()
        try:
            self.heartbeat()  # the first proof of the link, before anything moves
            if mode == "explore":
                self.explore_building()
            elif mode == "refine":
                self.refine(goal)
            elif mode == "navigate":
                if goal is None:
                    raise ValueError("navigate needs a goal place")
                self.navigate(goal)
            else:
                raise ValueError(f"unknown mode {mode!r}")
            return "done"
        except HaltedError:
            return "halted"
        except Preempted:
            return "preempted"
        except RightLost as exc:
            log.warning("%s: %s; mode ended", self.name, exc)
            return f"failed: {exc}"
        except PikeError as exc:  # e.g. a map upload with a stale fencing number
            log.warning("%s: %s; mode ended", self.name, exc)
            return f"failed: {exc.code}: {exc.detail}"
        except ValueError as exc:  # no such place, no route, a doorway not passable ...
            log.warning("%s: %s; mode ended", self.name, exc)
            return f"failed: {exc}"
        except RobotError as exc:
            # the robot failed (no answer, a fault it reported): motion is stopped; say so
            log.error("%s: robot fault: %s", self.name, exc)
            self.fault = str(exc)
            self.report()
            return f"failed: robot fault: {exc}"
        finally:
            self.robot.stop()
            self.release_all()
            self.mode = "idle"

    def serve(self, mode: str, goal: int | str | None = None, stay: bool = False,
              should_exit: Callable[[], bool] = lambda: False) -> str:
        """Run ``mode``, then every order the operator gives, each taken up without a
        restart (the current mode ends first). Without ``stay`` this returns when a mode
        ends other than by a new order (done, halted, failed); with it, the agent waits,
        holding nothing and not moving, for the next order until ``should_exit()``.
        Returns the last mode's outcome."""
        outcome = self.run(mode, goal)
        self.events.append({"mode": mode, "outcome": outcome})
        while True:
            order = self.control.take_order() if outcome == "preempted" else None
            while order is None and stay and not should_exit():
                order = self.control.wait_for_order(0.2)
            if order is None:
                return outcome
            outcome = self.run(order.mode, order.goal)
            self.events.append({"mode": order.mode, "outcome": outcome, "order": order.version})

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

    # --- exploration across places -------------------------------------------------------
    def explore_building(self) -> None:
        """Map the start place (or find it in the library), then follow unexplored gateways
        one by one, going through known places to reach them, until none is left (paper
        Figure 3). A gateway another agent holds is its work; one that cannot be crossed is
        skipped."""
        self.here = self.enter_start_place()
        while True:
            self.control.checkpoint()
            plan = self.next_unexplored()
            if plan is None:
                if self._others_still_mapping():
                    self.control.sleep(0.5)  # what they find may leave work for us
                    continue
                log.info("%s: no unexplored gateway left", self.name)
                return
            route, g = plan
            try:
                self.traverse(route)
            except ValueError as exc:
                log.warning("%s: cannot get to gateway %s: %s", self.name, g["id"], exc)
                self.skipped.add(int(g["id"]))
                continue
            fresh = self.claim(g)
            if fresh is None:
                continue
            try:
                self.cross_into_new_place(fresh)
            except ValueError as exc:
                log.warning("%s: gateway %s is not passable: %s", self.name, g["id"], exc)
                self.skipped.add(int(g["id"]))
                self._release_gateway(int(g["id"]))

    def next_unexplored(self) -> tuple[list[tuple[dict[str, Any], int]], dict[str, Any]] | None:
        """The nearest unexplored gateway (fewest places to cross) that nobody else holds."""
        assert self.here is not None
        gateways = self.client.gateways()
        best: tuple[int, float, list[tuple[dict[str, Any], int]], dict[str, Any]] | None = None
        x, y, _ = self.pose_in_place()
        for g in gateways:
            gid = int(g["id"])
            if g.get("place_b") is not None or gid in self.skipped:
                continue
            held = g.get("reservation")
            if held and held.get("holder") not in (None, self.agent_id):
                continue
            route = plan_route(self.here.place_id, int(g["place_a"]), gateways)
            if route is None:
                continue
            d = math.hypot(float(g["x"]) - x, float(g["y"]) - y) if not route else 0.0
            key = (len(route), d)
            if best is None or key < (best[0], best[1]):
                best = (len(route), d, route, g)
        return None if best is None else (best[2], best[3])

    def _others_still_mapping(self) -> bool:
        """Whether another agent holds a place's token or a doorway now (what it maps may
        leave work for us). Places and gateways show their holders to every agent."""
        held = [p.get("lease") for p in self.client.places()]
        held += [g.get("reservation") for g in self.client.gateways()]
        return any(h and h.get("holder") not in (None, self.agent_id) for h in held)

    def claim(self, g: dict[str, Any]) -> dict[str, Any] | None:
        """Reserve an unexplored gateway: PIKE's reservation is the claim, whoever holds it
        maps what lies beyond. None when another agent got there first."""
        gid = int(g["id"])
        try:
            self._reserve(gid)
        except GatewayBusy:
            return None
        fresh = next((x for x in self.client.gateways() if int(x["id"]) == gid), None)
        if fresh is None or fresh.get("place_b") is not None:
            self._release_gateway(gid)  # crossed by someone between our look and our claim
            return None
        return fresh

    def enter_start_place(self) -> Here:
        """Whoever gets the start place's lease maps it; the others wait for its map and
        localise in it by matching what they see (or, given ``start_pose``, know where they
        are in it)."""
        place_id = self._place_id_by_name("start") or self._create_place("start")
        home = self._odom_xy()
        if self.start_pose is not None:
            home = (home[0] - self.start_pose[0], home[1] - self.start_pose[1])
        try:
            self._lease(place_id)
            mapped = bool(self.client.maps(place_id))
            if mapped:
                self._release_lease(place_id)
        except PlaceLeased:
            mapped = True  # another agent maps it now
        if mapped:
            if self.start_pose is None:
                return self._localise_in(place_id)
            self.here = Here(place_id, home)
            self._survey_dock(place_id)
            return self.here
        here = Here(place_id, home)
        self.here = here
        result = self._map_place(here)
        self._upload(here, result, keep_lease=False)
        return here

    def _await_turn(self, place_id: int) -> None:
        """Wait for the place's first map, then for its token: robots that start together
        look around one at a time (one moving among the others sees them as walls)."""
        while not self.client.maps(place_id):
            self.control.checkpoint()
            self.control.sleep(0.2)
        while True:
            self.control.checkpoint()
            try:
                self._lease(place_id)
                return
            except PlaceLeased:
                self.control.sleep(0.3)

    def _survey_dock(self, place_id: int) -> None:
        """A docked robot's look around before it leaves. The start place was mapped with the
        other robots standing behind its mapper: they hid the floor they stand on and what
        lies behind them. One full-turn scan from the known dock pose fills in what the map
        does not know (it changes no known cell; what lies near another robot is left out,
        a robot is not a wall), uploaded as this agent's version of the place."""
        self._await_turn(place_id)
        try:
            stored = self.client.map(place_id).grid
            seen = self._scan_on(stored, scan_full_turn(self.robot))
            x, y, _ = self.pose_in_place()
            seen.data[self._others_mask(seen, self.robot.radius_m + seen.resolution_m)] = UNKNOWN
            seen.data[disc(seen, x, y, self.robot.radius_m)] = FREE  # where it stands
            survey = fill_unknown(stored, seen)
            gained = int((survey.data != UNKNOWN).sum() - (stored.data != UNKNOWN).sum())
            if gained > 0:
                self.client.post_map(place_id, crop_known(survey), self._fencing[place_id])
            self.events.append({"surveyed": place_id, "cells": gained})
        finally:
            self._release_lease(place_id)

    def _scan_on(self, grid: OccupancyGrid, rays: list[ScanRay]) -> OccupancyGrid:
        """A scan (odometry frame) mapped on its own, around the robot, on ``grid``'s lattice
        and in its frame (the current place's)."""
        assert self.here is not None
        o = self.robot.odometry()
        res = grid.resolution_m
        half = scan_cells(res) * res / 2
        hx, hy = self.here.home_odom
        c0 = round((o.x - hx - half - grid.origin[0]) / res)
        r0 = round((o.y - hy - half - grid.origin[1]) / res)
        corner = (grid.origin[0] + c0 * res + hx, grid.origin[1] + r0 * res + hy)
        return scan_map(rays, (o.x, o.y), corner, res, (hx, hy))

    def _localise_in(self, place_id: int) -> Here:
        """Wait for the place's first map, then map around and match against it."""
        self._await_turn(place_id)
        stored = self.client.map(place_id)
        try:
            # a fleet is set down together: whoever waits for the start place's first map
            # stands near where its mapper began, the place frame's origin
            m, probe = self._match_here(stored.grid, steps=LOCALISE_STEPS, near=(0.0, 0.0))
        finally:
            self._release_lease(place_id)
        home = (probe[0] - m.dx, probe[1] - m.dy)
        log.info("%s: localised in place %d (score %.2f)", self.name, place_id, m.score)
        self.events.append({"localised": place_id, "score": m.score})
        return Here(place_id, home)

    def cross_into_new_place(self, g: dict[str, Any]) -> None:
        """Drive through a reserved gateway, map the place beyond, link the two places."""
        assert self.here is not None
        gid = int(g["id"])
        stored = self.client.map(self.here.place_id)
        door = (float(g["x"]), float(g["y"]))
        ux, uy = self._cross(stored.grid, door, gid)
        # the new place's frame starts where the robot stands; the doorway lies where it was
        # relative to the robot in the old frame (the frames share their axes)
        x_old, y_old, _ = self.pose_in_place()
        new_id = self._create_place(f"{self.name}-{gid}")
        here = Here(new_id, self._odom_xy())
        gx, gy = door[0] - x_old, door[1] - y_old
        self.client.link_gateway(gid, new_id, gx, gy)
        self._release_gateway(gid)
        self.here = here
        self._lease(new_id)
        # the doorway behind leads to a mapped place: shut it while mapping this one
        hx, hy = here.home_odom
        half = float(g.get("width") or 1.0) / 2 + CLOSED_DOOR_MARGIN_M
        dx, dy = gx + hx, gy + hy
        behind = (dx + uy * half, dy - ux * half, dx - uy * half, dy + ux * half)
        result = self._map_place(here, closed=[behind])
        for _ in range(EMPTY_MAP_RETRIES):
            if result.result.steps > 0:
                break
            # not one step from the doorway: something stood in the way (a robot in the
            # doorway or just beyond it); give it a moment and map again
            log.info("%s: no way into place %d yet; mapping it again", self.name, new_id)
            self.control.sleep(EMPTY_MAP_WAIT_S)
            result = self._map_place(here, closed=[behind])
        self._name_place(new_id, result.result.grid)
        self._upload(here, result, keep_lease=False, entry=(gx, gy))

    # --- refinement ------------------------------------------------------------------------
    def refine(self, goal: int | str | None) -> None:
        """Take a place's token, re-map it, upload a new version with the fencing number,
        release; when refused, wait for the token (a given place) or try another."""
        places = self.client.places()
        if goal is not None:
            candidates = [p for p in places if is_place(p, goal)]
            if not candidates:
                raise ValueError(f"no place {describe(goal)}")
        else:
            candidates = places
        for p in candidates:
            pid = int(p["id"])
            while True:
                self.control.checkpoint()
                try:
                    self._lease(pid)
                    break
                except PlaceLeased:
                    if goal is None:
                        pid = -1
                        break
                    self.control.sleep(0.5)
            if pid < 0:
                continue
            here = self.here if self.here and self.here.place_id == pid else None
            if here is None:
                here = self._localise_in_held(pid)
            self.here = here
            result = self._map_place(here)
            self._upload(here, result, keep_lease=False)
            return
        raise ValueError("every place is being refined by another agent")

    def _localise_in_held(self, place_id: int) -> Here:
        m, probe = self._match_here(self.client.map(place_id).grid, steps=4)
        return Here(place_id, (probe[0] - m.dx, probe[1] - m.dy))

    def _match_here(
        self, place: OccupancyGrid, steps: int, near: tuple[float, float] | None = None
    ) -> tuple[Match, tuple[float, float]]:
        """Map a little around the robot and match it against ``place``. Returns the match
        and the odometry point that is the partial map's origin (place point = partial
        point + (dx, dy), so that point lies at (dx, dy) in the place's frame). With ``near``:
        the robot is known to have started within ``START_NEAR_M`` of that place point."""
        probe = Here(-1, self._odom_xy())
        partial = self._map_place(probe, max_steps=steps)
        # the robot stands in the place's free space (not in a wall, nor where nobody saw)
        o = self.robot.odometry()
        here = (o.x - probe.home_odom[0], o.y - probe.home_odom[1])
        prior: dict[str, Any] = (
            {} if near is None else {"near": near, "window_m": START_NEAR_M, "prior_per_m": 0.02}
        )
        return match(partial.raw_place_frame, place, free_at=here, **prior), probe.home_odom

    # --- navigation ------------------------------------------------------------------------
    def navigate(self, goal: int | str) -> None:
        """Localise, plan over the place graph, traverse gateway by gateway (reserving each),
        and check the place after each gateway. In an unknown building (no place mapped
        yet) the agent explores it first, then looks for the goal among what it mapped."""
        places = {int(p["id"]): p for p in self.client.places()}
        if not any(self.client.maps(pid) for pid in places):
            log.info("%s: nothing mapped yet: exploring first", self.name)
            self.explore_building()
            places = {int(p["id"]): p for p in self.client.places()}
        goal_ids = [pid for pid, p in places.items() if is_place(p, goal)]
        if not goal_ids:
            raise ValueError(f"no place {describe(goal)}")
        gateways = self.client.gateways()
        for _attempt in range(NAVIGATION_ATTEMPTS):
            self.here = self.here or self.localise(places)
            if self.here.place_id == goal_ids[0] and self._place_checks():
                return
            route = plan_route(self.here.place_id, goal_ids[0], gateways)
            if route is None:
                raise ValueError(f"no known route to {goal!r}")
            try:
                self.traverse(route, places)
            except ValueError as exc:
                # a doorway not where the map has it: most likely not in the place believed
                log.info("%s: %s; localising again", self.name, exc)
                self.here = None
                continue
            if self._place_checks():
                return
            # the place beyond the last gateway is not the one the map says: lost; look again
            log.info("%s: lost after the route; localising again", self.name)
            self.here = None
        raise ValueError(f"could not make sure of reaching {goal!r}")

    def _place_checks(self) -> bool:
        """Whether what the robot sees here fits the map of the place it believes it is in."""
        assert self.here is not None
        stored = self.client.map(self.here.place_id)
        return self.relocalise(stored.grid) >= PLACE_CHECK_SCORE

    def traverse(
        self,
        route: list[tuple[dict[str, Any], int]],
        places: dict[int, dict[str, Any]] | None = None,
    ) -> None:
        """Cross linked gateways one by one: reserve (waiting while another agent holds it),
        cross, re-anchor in the place entered, release. A flagged place's handler runs before
        the agent leaves it."""
        for g, into in route:
            self.control.checkpoint()
            assert self.here is not None
            flags = (places or {}).get(self.here.place_id, {}).get("flags") or []
            for flag in flags:
                if flag in self.handlers:
                    self.handlers[flag](self, self.here.place_id)
            at_a = int(g["place_a"]) == self.here.place_id
            gx, gy = (float(g["x"]), float(g["y"])) if at_a else (float(g["x_b"]), float(g["y_b"]))
            ex, ey = (float(g["x_b"]), float(g["y_b"])) if at_a else (float(g["x"]), float(g["y"]))
            gid = int(g["id"])
            while True:
                self.control.checkpoint()
                try:
                    self._reserve(gid)
                    break
                except GatewayBusy:
                    self.control.sleep(0.3)
            try:
                stored = self.client.map(self.here.place_id)
                self._cross(stored.grid, (gx, gy), gid, known=True)
                # re-anchor: where the robot stands relative to the doorway carries over
                x_old, y_old, _ = self.pose_in_place()
                px, py = ex + (x_old - gx), ey + (y_old - gy)
                o = self.robot.odometry()
                self.here = Here(into, (o.x - px, o.y - py))
            finally:
                self._release_gateway(gid)
            # the re-anchoring carries the errors of both places' maps: look around and
            # correct the pose against the map of the place entered
            try:
                self.relocalise(self.client.map(into).grid)
            except PikeError as exc:
                log.info("%s: no map to check the pose against: %s", self.name, exc)

    def localise(self, places: dict[int, dict[str, Any]]) -> Here:
        """Map part of the place around and match it against every place in the library."""
        probe = Here(-1, self._odom_xy())
        # the whole place: a corner of a room, or a stretch of a corridor, is too alike to
        # others to tell where one is
        partial = self._map_place(probe).raw_place_frame
        best: tuple[float, int, float, float] | None = None
        for pid in places:
            try:
                stored = self.client.map(pid)
            except PikeError:
                continue
            m = match(partial, stored.grid, rotations=False)
            if best is None or m.score > best[0]:
                best = (m.score, pid, m.dx, m.dy)
        if best is None:
            raise ValueError("the library holds no maps to localise in")
        score, pid, dx, dy = best
        self.events.append({"localised": pid, "score": score})
        return Here(pid, (probe.home_odom[0] - dx, probe.home_odom[1] - dy))

    # --- pieces ----------------------------------------------------------------------------
    def _odom_xy(self) -> tuple[float, float]:
        o = self.robot.odometry()
        return (o.x, o.y)

    def _map_place(
        self,
        here: Here,
        max_steps: int | None = None,
        closed: list[tuple[float, float, float, float]] | None = None,
    ) -> PlaceResult:
        """Explore the place around the robot (stopping at its gateways, and at the
        ``closed`` doorways)."""
        explorer = Explorer(
            self.robot,
            make_strategy(FLEET_STRATEGY),
            max_steps=max_steps or self.max_steps,
            seed=self.seed,
            should_stop=self._should_stop,
            closed=closed,
        )
        result = explorer.run()
        self.control.checkpoint()  # a halt (or an order, a lost lease) ends the mode here
        return PlaceResult(result, here)

    def _should_stop(self) -> bool:
        """The explorer's check between steps: holds while the robot may not move, and
        stops the run when the mode must end (the robot's guard stops it within a step)."""
        try:
            self.control.checkpoint()
        except Stop:
            return True
        return False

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
        if entry is not None:
            known.append(entry)
        for gw in result.gateways_place_frame:
            if any(math.hypot(gw.x - kx, gw.y - ky) < SAME_GATEWAY_M for kx, ky in known):
                continue
            self.client.create_gateway(pid, gw.x, gw.y, gw.width)
            known.append((gw.x, gw.y))
        if not keep_lease:
            self._release_lease(pid)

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
        self.held_leases.discard(place_id)
        self.control.released("place", place_id)
        self._quiet(lambda: self.client.release_lease(place_id))

    def _release_gateway(self, gid: int) -> None:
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

    def _cross(
        self, grid: OccupancyGrid, gateway_xy: tuple[float, float], gid: int, known: bool = False
    ) -> tuple[float, float]:
        """Drive to the near side of a reserved gateway, then through it. The side is the one
        the robot can reach; the direction is across the doorway, and is returned."""
        assert self.here is not None
        assert gid in self.held_reservations, "never cross without a reservation"
        x, y, _ = self.pose_in_place()
        gx, gy = gateway_xy
        grid = self._standing_room(grid)
        space = free_space(grid)
        start = anchor_cell(space, grid.world_to_cell(x, y), grid) or grid.world_to_cell(x, y)
        # the crossing runs across the doorway's wall, from the side the robot can reach
        best: tuple[float, tuple[float, float], tuple[float, float]] | None = None
        reach = reachable(space, start) if grid.in_bounds(*start) else np.zeros_like(space)
        for ux, uy in (crossing_axis(grid, gx, gy),):
            for sgn in (-1.0, 1.0):
                ax, ay = gx - sgn * ux * APPROACH_M, gy - sgn * uy * APPROACH_M
                bx, by = gx + sgn * ux * BEYOND_M, gy + sgn * uy * BEYOND_M
                cell = anchor_cell(reach, grid.world_to_cell(ax, ay), grid)
                if cell is None:
                    continue
                d = math.hypot(ax - x, ay - y)
                if best is None or d < best[0]:
                    best = (d, (ax, ay), (bx, by))
        if best is None:
            raise ValueError(f"cannot reach gateway {gid}")
        _, (ax, ay), (bx, by) = best
        ux, uy = (bx - ax), (by - ay)
        norm = math.hypot(ux, uy)
        ux, uy = ux / norm, uy / norm
        # feel along the doorway's wall for the opening: it puts the robot square before the
        # doorway whatever dead reckoning says; failing that, match a scan against the map
        found = self._feel_for_door(grid, reach, (gx, gy), (ux, uy), known=known)
        if not found:
            self._go_to(grid, reach, (ax, ay))
        windows = (None,) if found else (RELOCALISE_WINDOW_M,)
        for window in (*windows, 2 * RELOCALISE_WINDOW_M):
            self._drive_place(ax, ay, give_up_on_stall=True)
            if window is not None:
                self.relocalise(grid, window)
            # then go through: a bump on a jamb (a stall) backs off and tries a little to the
            # side, as a careful driver does
            for lateral in CROSSING_OFFSETS_M:
                lx, ly = -uy * lateral, ux * lateral
                if not self._drive_place(ax + lx, ay + ly, give_up_on_stall=True):
                    continue
                if self._drive_place(bx + lx, by + ly, give_up_on_stall=True):
                    return ux, uy
                self._drive_place(ax + lx, ay + ly, give_up_on_stall=True)  # back out
        raise ValueError(f"gateway {gid}: blocked at every offset")

    def _standing_room(self, grid: OccupancyGrid) -> OccupancyGrid:
        """The map with the robot's own footprint free: where it stands is free, whatever
        the map says (another robot may have mapped it standing there, as an obstacle)."""
        x, y, _ = self.pose_in_place()
        out = grid.copy()
        out.data[disc(out, x, y, self.robot.radius_m + CLEARANCE_M)] = FREE
        return out

    def _go_to(
        self,
        grid: OccupancyGrid,
        reach: np.ndarray,
        target: tuple[float, float],
    ) -> None:
        """Drive a planned path through the known place (``reach``: where the body fits) to
        ``target``; long legs go in pieces, the pose corrected against the map before each."""
        space = reach
        for detour in range(DETOURS + 1):
            cells = self._plan(grid, space, target)
            if cells is None and space is not reach:
                self.control.sleep(1.0)  # no way round them now: give them time to move on
                space = reach
                cells = self._plan(grid, space, target)
            if cells is None:
                raise ValueError(f"no path to ({target[0]:.2f}, {target[1]:.2f})")
            try:
                for r, c in simplify(cells, space)[1:]:
                    self._drive_leg(grid, grid.cell_to_world(r, c), last=detour == DETOURS)
                return
            except Blocked:
                if detour == DETOURS:
                    tx, ty = target
                    raise ValueError(f"could not reach ({tx:.2f}, {ty:.2f})") from None
                # a wall where the belief says there is none (the pose is off), or another
                # robot in the way (robots are not on the map): correct the pose against the
                # map, and plan around where the others say they are
                log.info("%s: blocked on the way; looking around, planning again", self.name)
                self.relocalise(grid)
                space = reach & ~self._others_mask(grid)

    def _plan(
        self, grid: OccupancyGrid, space: np.ndarray, target: tuple[float, float]
    ) -> list[tuple[int, int]] | None:
        """Cells from the robot to ``target`` through ``space``; a target a little off the
        body's free space (by the map) counts as its nearest cell there."""
        x, y, _ = self.pose_in_place()
        start = anchor_cell(space, grid.world_to_cell(x, y), grid) or grid.world_to_cell(x, y)
        goal = anchor_cell(space, grid.world_to_cell(*target), grid)
        return astar(space, start, goal) if goal is not None else None

    def _drive_leg(self, grid: OccupancyGrid, to: tuple[float, float], last: bool) -> None:
        """One straight leg, in pieces with the pose corrected before each; Blocked when it
        keeps stalling (unless ``last``: then it keeps trying as long as ``_drive_place``)."""
        wx, wy = to
        attempts = DRIVE_ATTEMPTS if last else STALLS_BEFORE_DETOUR
        while True:
            px, py, _ = self.pose_in_place()
            d = math.hypot(wx - px, wy - py)
            if d <= RELOCALISE_EVERY_M:
                break
            f = RELOCALISE_EVERY_M / d
            if not self._drive_place(px + (wx - px) * f, py + (wy - py) * f, attempts=attempts):
                raise Blocked()
            self.relocalise(grid)
        if not self._drive_place(wx, wy, attempts=attempts):
            raise Blocked()

    def _others_mask(self, grid: OccupancyGrid, radius_m: float = OTHER_ROBOT_M) -> np.ndarray:
        """Cells within ``radius_m`` of where the other agents in this place report they
        are."""
        assert self.here is not None
        mask = np.zeros(grid.data.shape, dtype=bool)
        try:
            agents = self.client.agents()
        except PikeError:
            return mask
        for a in agents:
            if a["id"] == self.agent_id or a.get("place_id") != self.here.place_id:
                continue
            if a.get("x") is None or a.get("y") is None:
                continue
            mask |= disc(grid, float(a["x"]), float(a["y"]), radius_m)
        return mask

    def _feel_for_door(
        self,
        grid: OccupancyGrid,
        reach: np.ndarray,
        door: tuple[float, float],
        axis: tuple[float, float],
        known: bool = False,
    ) -> bool:
        """Drive along the doorway's wall, ``APPROACH_M`` off it, reading the side sonar
        (``aike_agent.doorway``), and correct the belief along the wall by where the opening
        is. False when there is no room for the run; when no opening showed, ValueError
        (or False for a ``known`` doorway, one crossed before)."""
        gx, gy = door
        ux, uy = axis
        ax, ay = gx - ux * APPROACH_M, gy - uy * APPROACH_M
        for sgn in (1.0, -1.0):  # the wall on the robot's left, then on its right
            vx, vy = sgn * uy, -sgn * ux

            def fits(t: float, vx: float = vx, vy: float = vy) -> bool:
                r, c = grid.world_to_cell(ax + vx * t, ay + vy * t)
                return grid.in_bounds(r, c) and bool(reach[r, c])

            # as long a run as the wall leaves room for (``aike_agent.doorway.feel_run``)
            forward = self.robot.sonars[side_sonar(self.robot, sgn > 0)].x_m
            extents = feel_run(fits, forward, grid.resolution_m)
            if extents is None:
                continue
            before, beyond = extents
            sx, sy = ax - vx * before, ay - vy * before
            try:
                self._go_to(grid, reach, (sx, sy))
            except ValueError:
                return False  # the map and the belief disagree here: leave it to the fallback
            if not self._drive_place(sx, sy, give_up_on_stall=True):
                continue
            _, _, th = self.pose_in_place()
            self.robot.rotate(normalize_angle(math.atan2(vy, vx) - th))
            px, py, _ = self.pose_in_place()
            expected = (gx - px) * vx + (gy - py) * vy
            found, whole = feel_along_wall(
                self.robot,
                before + beyond,
                expected,
                left=sgn > 0,
                keep_going=lambda: not self.control.interrupt(),
            )
            self.control.checkpoint()
            if not whole and found is None:
                return False  # cut short (a robot in the way?): no evidence either way
            if found is None or abs(found - expected) > FEEL_MAX_SLIP_M:
                if known:
                    return False  # crossed before: the belief is off, not the doorway
                # the wall runs on where the map has an opening: a gap in the sonar map, not a
                # doorway (a real doorway felt along its whole wall shows)
                raise ValueError(f"no doorway felt at ({gx:.2f}, {gy:.2f})")
            slip = expected - found
            self.robot.correct(vx * slip, vy * slip)
            self.events.append({"felt_door": door, "slip": slip})
            return True
        return False

    def relocalise(self, grid: OccupancyGrid, window_m: float = RELOCALISE_WINDOW_M) -> float:
        """A full-turn scan here, matched against the place map near the believed pose and
        over small heading errors; a good match corrects the robot's dead reckoning (position
        and heading). Returns the match score."""
        assert self.here is not None
        rays = scan_full_turn(self.robot)
        # the walls square to the axes first: where the scan sees them against where the map
        # has them (no ambiguity along a room; along a corridor only near its ends)
        x, y, _ = self.pose_in_place()
        hx, hy = self.here.home_odom
        seen = shift_walls(wall_coordinates(rays), hx, hy)
        slip = slip_between(map_walls(grid, x, y), seen, (0.0, 0.0), same_wall_m=MAP_WALL_M)
        if slip is not None:
            self.robot.correct(-slip.dx, -slip.dy)
            rays = turn_rays(rays, 0.0, 0.0, 0.0, -slip.dx, -slip.dy)
        fix = scan_correction(self.robot, rays, grid, self.here.home_odom, window_m)
        if fix.accepted:
            self.robot.correct(fix.dx, fix.dy, fix.dtheta)
        return fix.score

    def _drive_place(
        self,
        tx: float,
        ty: float,
        give_up_on_stall: bool = False,
        attempts: int | None = None,
    ) -> bool:
        """Drive to (tx, ty) in the current place's frame, holding on pause. A stall (a wall,
        or another robot in the way) waits and retries, or with ``give_up_on_stall`` returns
        False at once. After ``attempts`` stalls it returns False (without: raises)."""
        for _ in range(attempts or DRIVE_ATTEMPTS):
            self.control.checkpoint()
            x, y, th = self.pose_in_place()
            dist = math.hypot(tx - x, ty - y)
            if dist < 0.05:
                return True
            turn = normalize_angle(math.atan2(ty - y, tx - x) - th)
            if abs(turn) > 1e-3:
                self.robot.rotate(turn)
                if self.control.interrupt():
                    continue
            res = self.robot.move(dist)
            if res.stalled:
                self.robot.move(-0.1)
                if give_up_on_stall:
                    return False
                self.control.sleep(0.2)  # someone in the way: wait and try again
        if give_up_on_stall or attempts is not None:
            return False
        raise ValueError(f"could not reach ({tx:.2f}, {ty:.2f})")


@dataclass(frozen=True)
class Correction:
    """How far a scan says the belief is off, and whether that is worth acting on."""

    score: float
    dx: float
    dy: float
    dtheta: float
    accepted: bool


def scan_cells(resolution_m: float) -> int:
    """Cells along a side of the grid one scan is mapped on: the local grid and a margin."""
    return int(round(LOCAL_SIZE_M / resolution_m)) + 4


def scan_map(
    rays: list[ScanRay],
    at: tuple[float, float],
    corner: tuple[float, float],
    resolution_m: float,
    frame_origin: tuple[float, float],
) -> OccupancyGrid:
    """One scan (odometry frame, taken at ``at``) mapped on its own grid, whose corner lies at
    ``corner`` in odometry; returned in the frame whose origin lies at ``frame_origin``."""
    n = scan_cells(resolution_m)
    local = OccupancyGrid.unknown(n, n, resolution_m, corner)
    apply_scan(local, at[0], at[1], rays)
    return OccupancyGrid(
        local.data, resolution_m, (corner[0] - frame_origin[0], corner[1] - frame_origin[1])
    )


def scan_correction(
    robot: Robot,
    rays: list[ScanRay],
    grid: OccupancyGrid,
    frame_origin: tuple[float, float],
    window_m: float,
) -> Correction:
    """Match one full-turn scan (odometry frame) against ``grid`` (whose frame lies at
    ``frame_origin`` in odometry) over small heading errors and translations within
    ``window_m``. Accepted only for a clearly better fit than staying put: in a corridor or
    near a doorway that shows the next place, a shifted fit can look as good as the true one."""
    o = robot.odometry()
    res = grid.resolution_m
    half = scan_cells(res) * res / 2
    cx, cy = round(o.x / res) * res, round(o.y / res) * res
    hx, hy = frame_origin
    # the part of the map that can overlap: keeps each correlation small
    reach = LOCAL_SIZE_M / 2 + window_m + 0.5
    r0, c0 = grid.world_to_cell(o.x - hx - reach, o.y - hy - reach)
    r1, c1 = grid.world_to_cell(o.x - hx + reach, o.y - hy + reach)
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1 + 1, grid.rows), min(c1 + 1, grid.cols)
    if r1 <= r0 or c1 <= c0:
        return Correction(-math.inf, 0.0, 0.0, 0.0, False)
    area = OccupancyGrid(
        grid.data[r0:r1, c0:c1], res, (grid.origin[0] + c0 * res, grid.origin[1] + r0 * res)
    )
    best = Correction(-math.inf, 0.0, 0.0, 0.0, False)
    stay_score = -math.inf
    for dth in RELOCALISE_HEADINGS_RAD:
        turned = turn_rays(rays, o.x, o.y, dth)
        partial = scan_map(turned, (o.x, o.y), (cx - half, cy - half), res, frame_origin)
        m = match(partial, area, rotations=False, near=(0.0, 0.0), window_m=window_m)
        score = m.score - HEADING_PRIOR_PER_RAD * abs(dth)
        if score > best.score:
            best = Correction(score, m.dx, m.dy, dth, False)
        if dth == 0.0:
            stay = match(partial, area, rotations=False, near=(0.0, 0.0), window_m=res / 2)
            stay_score = stay.score
    accepted = best.score >= RELOCALISE_MIN_SCORE and best.score - stay_score >= RELOCALISE_MIN_GAIN
    return Correction(best.score, best.dx, best.dy, best.dtheta, accepted)


@dataclass
class PlaceResult:
    """An exploration result expressed in a place's frame."""

    result: ExplorationResult
    here: Here

    @property
    def grid_place_frame(self) -> OccupancyGrid:
        g = self.result.grid
        hx, hy = self.here.home_odom
        return OccupancyGrid(g.data, g.resolution_m, (g.origin[0] - hx, g.origin[1] - hy))

    @property
    def raw_place_frame(self) -> OccupancyGrid:
        g = crop_known(self.result.raw)
        hx, hy = self.here.home_odom
        return OccupancyGrid(g.data, g.resolution_m, (g.origin[0] - hx, g.origin[1] - hy))

    @property
    def gateways_place_frame(self) -> list[Gateway]:
        hx, hy = self.here.home_odom
        return [Gateway(g.x - hx, g.y - hy, g.width, g.axis) for g in self.result.gateways]


def disc(grid: OccupancyGrid, x: float, y: float, radius_m: float) -> np.ndarray:
    """The cells of ``grid`` whose centres lie within ``radius_m`` of (x, y)."""
    rows, cols = np.indices(grid.data.shape)
    r, c = grid.world_to_cell(x, y)
    return np.asarray(np.hypot(rows - r, cols - c) * grid.resolution_m <= radius_m)


def crossing_axis(grid: OccupancyGrid, gx: float, gy: float) -> tuple[float, float]:
    """The unit direction across the doorway at (gx, gy): perpendicular to the wall that
    holds it, i.e. to the line through the doorway where the map has more wall."""
    res = grid.resolution_m
    ts = np.arange(0.45, 1.2, res)
    best, axis = -1, (0.0, 1.0)
    for ux, uy in ((0.0, 1.0), (1.0, 0.0)):
        px, py = -uy, ux  # along the wall
        walls = 0
        for t in np.concatenate([ts, -ts]):
            r, c = grid.world_to_cell(gx + px * t, gy + py * t)
            if grid.in_bounds(r, c) and grid.data[r, c] == OCCUPIED:
                walls += 1
        if walls > best:
            best, axis = walls, (ux, uy)
    return axis


def place_ref(goal: int | str) -> int | str:
    """A goal as given: an int or ``#3`` is a place id; any other text is a name."""
    if isinstance(goal, str) and goal.startswith("#") and goal[1:].isdigit():
        return int(goal[1:])
    return goal


def is_place(place: dict[str, Any], goal: int | str) -> bool:
    """Whether ``place`` (as the server lists it) is the one ``goal`` means."""
    ref = place_ref(goal)
    return bool(place["id"] == ref) if isinstance(ref, int) else bool(place["name"] == ref)


def describe(goal: int | str) -> str:
    ref = place_ref(goal)
    return f"with id {ref}" if isinstance(ref, int) else f"named {ref!r}"


def plan_route(
    start: int, goal: int, gateways: list[dict[str, Any]]
) -> list[tuple[dict[str, Any], int]] | None:
    """Breadth-first route over the place graph: (gateway, place entered) pairs."""
    if start == goal:
        return []
    edges: dict[int, list[tuple[dict[str, Any], int]]] = {}
    for g in gateways:
        a, b = g.get("place_a"), g.get("place_b")
        if a is None or b is None or g.get("x_b") is None:
            continue
        edges.setdefault(int(a), []).append((g, int(b)))
        edges.setdefault(int(b), []).append((g, int(a)))
    prev: dict[int, tuple[int, dict[str, Any]]] = {}
    q = deque([start])
    seen = {start}
    while q:
        p = q.popleft()
        if p == goal:
            route = []
            while p != start:
                src, g = prev[p]
                route.append((g, p))
                p = src
            return route[::-1]
        for g, nxt in edges.get(p, []):
            if nxt not in seen:
                seen.add(nxt)
                prev[nxt] = (p, g)
                q.append(nxt)
    return None


__all__ = ["Control", "FleetAgent", "HaltedError", "Stop", "plan_route"]
