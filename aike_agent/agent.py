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

Where each job lives (each rule of the paper in one place; ``FleetAgent`` puts them together):

- ``aike_agent.session``: the server session, state reports, commands and orders, leases and
  reservations and their renewal, what is reported to the library (``AgentBase``);
- ``aike_agent.place_map``: mapping the place around the robot (``PlaceMapping``);
- ``aike_agent.pose``: localisation: the pose kept against the place map, recovery by Monte
  Carlo localisation, global localisation over the library (``Localising``);
- ``aike_agent.crossing``: doorways and routes through known places (``Crossing``);
- ``aike_agent.modes.explore``, ``.navigate``, ``.refine``: one module per mode;
- ``aike_agent.place_graph``: goals and routes over the place graph.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from aike_agent.crossing import (  # noqa: F401 - importable from here as before
    APPROACH_M,
    BEYOND_M,
    CLOSED_DOOR_MARGIN_M,
    CROSSING_OFFSETS_M,
    DETOURS,
    DRIVE_ATTEMPTS,
    OTHER_ROBOT_M,
    RELOCALISE_EVERY_M,
    STALLS_BEFORE_DETOUR,
    Blocked,
    Crossing,
    crossing_axis,
    disc,
)
from aike_agent.guard import (
    Control,
    HaltedError,
    Preempted,
    Revoked,
    RightLost,
    Stop,
)
from aike_agent.modes.explore import (  # noqa: F401 - importable from here as before
    EMPTY_MAP_RETRIES,
    EMPTY_MAP_WAIT_S,
    LOCALISE_STEPS,
    ROUTE_ATTEMPTS,
    Exploring,
)
from aike_agent.modes.navigate import (  # noqa: F401 - importable from here as before
    NAVIGATION_ATTEMPTS,
    PLACE_CHECK_SCORE,
    Navigating,
)
from aike_agent.modes.refine import (  # noqa: F401 - importable from here as before
    Refining,
)
from aike_agent.place_graph import (  # noqa: F401 - importable from here as before
    describe,
    is_place,
    place_ref,
    plan_route,
)
from aike_agent.place_map import (  # noqa: F401 - importable from here as before
    FLEET_STRATEGY,
    PlaceMapping,
    PlaceResult,
    scan_cells,
    scan_map,
)
from aike_agent.pose import (  # noqa: F401 - importable from here as before
    HEADING_PRIOR_PER_RAD,
    MAP_WALL_M,
    RECOVER_MAX_STD_M,
    RECOVER_PARTICLES,
    RECOVER_SIGMA_M,
    RECOVER_SIGMA_RAD,
    RELOCALISE_HEADINGS_RAD,
    RELOCALISE_MIN_GAIN,
    RELOCALISE_MIN_SCORE,
    RELOCALISE_WINDOW_M,
    START_NEAR_M,
    Correction,
    Localising,
    scan_correction,
)
from aike_agent.robot.base import RobotError
from aike_agent.session import (  # noqa: F401 - importable from here as before
    ENTRY_SAME_M,
    RENEW_EVERY_S,
    SAME_GATEWAY_M,
    AgentBase,
    Here,
)
from shared.errors import (
    NotAuthorized,
    PikeError,
)

log = logging.getLogger(__name__)

#: How the ended modes are reported by ``run``.
MODES = {"explore": "exploring", "navigate": "navigating", "refine": "refining"}


class FleetAgent(Navigating, Refining):
    """One agent: a robot, a PIKE client acting as this agent, and its session; the modes it
    runs (explore, navigate, refine) and the operator's orders taken up between them."""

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
        except Revoked as exc:
            return f"revoked: {exc}"
        except NotAuthorized as exc:
            self._refused(str(exc))
            return f"revoked: {exc}"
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
            while order is None and stay and not should_exit() and not self.control.revoked:
                order = self.control.wait_for_order(0.2)
            if order is None:
                return outcome
            outcome = self.run(order.mode, order.goal)
            self.events.append({"mode": order.mode, "outcome": outcome, "order": order.version})



__all__ = [
    "APPROACH_M",
    "AgentBase",
    "BEYOND_M",
    "Blocked",
    "CLOSED_DOOR_MARGIN_M",
    "CROSSING_OFFSETS_M",
    "Control",
    "Correction",
    "Crossing",
    "DETOURS",
    "DRIVE_ATTEMPTS",
    "EMPTY_MAP_RETRIES",
    "EMPTY_MAP_WAIT_S",
    "ENTRY_SAME_M",
    "Exploring",
    "FLEET_STRATEGY",
    "FleetAgent",
    "HEADING_PRIOR_PER_RAD",
    "HaltedError",
    "Here",
    "LOCALISE_STEPS",
    "Localising",
    "MAP_WALL_M",
    "MODES",
    "NAVIGATION_ATTEMPTS",
    "Navigating",
    "OTHER_ROBOT_M",
    "PLACE_CHECK_SCORE",
    "PlaceMapping",
    "PlaceResult",
    "RECOVER_MAX_STD_M",
    "RECOVER_PARTICLES",
    "RECOVER_SIGMA_M",
    "RECOVER_SIGMA_RAD",
    "RELOCALISE_EVERY_M",
    "RELOCALISE_HEADINGS_RAD",
    "RELOCALISE_MIN_GAIN",
    "RELOCALISE_MIN_SCORE",
    "RELOCALISE_WINDOW_M",
    "RENEW_EVERY_S",
    "ROUTE_ATTEMPTS",
    "Refining",
    "SAME_GATEWAY_M",
    "STALLS_BEFORE_DETOUR",
    "START_NEAR_M",
    "Stop",
    "crossing_axis",
    "describe",
    "disc",
    "is_place",
    "place_ref",
    "plan_route",
    "scan_cells",
    "scan_correction",
    "scan_map",
]
