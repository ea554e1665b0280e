"""The robot interface that the simulator and the Pioneer serial driver both implement.

Poses are (x, y, theta): metres east and north, theta in radians counter-clockwise from +x
(east). A robot that starts facing north has theta = pi/2. Odometry is the robot's own
dead-reckoned belief, not the truth.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass


@dataclass(frozen=True)
class Pose:
    """A planar pose: x, y in metres, theta in radians (CCW from east)."""

    x: float
    y: float
    theta: float


@dataclass(frozen=True)
class SonarSpec:
    """Where a sonar sits on the body: forward / left offsets (m) and heading (rad, CCW)."""

    index: int
    x_m: float
    y_m: float
    heading_rad: float


#: The Pioneer 1's seven sonars (pioneer-protocol.md, "Pioneer 1 body and sonars").
PIONEER1_SONARS: tuple[SonarSpec, ...] = tuple(
    SonarSpec(i, x / 1000.0, y / 1000.0, math.radians(h))
    for i, (x, y, h) in enumerate(
        [
            (100, 100, 90),
            (120, 80, 30),
            (130, 40, 15),
            (130, 0, 0),
            (130, -40, -15),
            (120, -80, -30),
            (100, -100, -90),
        ]
    )
)

#: Beam width of a Polaroid sonar (full angle) and its usable range.
SONAR_CONE_RAD = math.radians(30.0)
SONAR_MIN_RANGE_M = 0.1
SONAR_MAX_RANGE_M = 5.0

PIONEER1_RADIUS_M = 0.22


@dataclass(frozen=True)
class SonarReading:
    """One sonar echo: ``range_m`` is None when the sonar heard no echo."""

    index: int
    range_m: float | None
    time_s: float


@dataclass(frozen=True)
class MoveResult:
    """What a straight move achieved by odometry, and whether the wheels stalled."""

    distance_m: float
    stalled: bool


class RobotError(RuntimeError):
    """The robot failed: lost connection, no answer, a fault it reported."""


class Robot(ABC):
    """A differential-drive robot with a ring of sonars and dead reckoning."""

    sonars: tuple[SonarSpec, ...] = PIONEER1_SONARS
    radius_m: float = PIONEER1_RADIUS_M
    max_range_m: float = SONAR_MAX_RANGE_M
    #: The direction of the last full-turn scan: the next turns the other way.
    last_scan_clockwise: bool = True

    @abstractmethod
    def sense(self) -> list[SonarReading]:
        """Fire the sonars once and return one fresh reading per sonar."""

    @abstractmethod
    def move(self, distance_m: float) -> MoveResult:
        """Drive straight by ``distance_m`` (negative: backwards); stop short on a stall."""

    @abstractmethod
    def rotate(self, angle_rad: float) -> float:
        """Turn in place by ``angle_rad`` (CCW positive); return the odometry-measured turn."""

    @abstractmethod
    def odometry(self) -> Pose:
        """The dead-reckoned pose in the robot's own frame."""

    @property
    @abstractmethod
    def clock_s(self) -> float:
        """Seconds since the robot started (simulated time for a simulator)."""

    def stop(self) -> None:  # noqa: B027 - optional hook, default does nothing
        """Stop all motion at once."""

    def close(self) -> None:  # noqa: B027 - optional hook, default does nothing
        """Stop and release the robot (idempotent)."""

    def __enter__(self) -> Robot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class ScanRay:
    """One consolidated reading of a full-turn scan, in the odometry frame."""

    x: float  # sensor position
    y: float
    bearing: float  # beam axis, radians in the odometry frame
    range_m: float | None  # lowest valid reading, None when nothing echoed


def normalize_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def turn_rays(
    rays: list[ScanRay], ox: float, oy: float, dtheta: float, dx: float = 0.0, dy: float = 0.0
) -> list[ScanRay]:
    """The rays turned by ``dtheta`` about (ox, oy), then shifted by (dx, dy)."""
    c, s = math.cos(dtheta), math.sin(dtheta)
    return [
        ScanRay(
            ox + c * (r.x - ox) - s * (r.y - oy) + dx,
            oy + s * (r.x - ox) + c * (r.y - oy) + dy,
            normalize_angle(r.bearing + dtheta),
            r.range_m,
        )
        for r in rays
    ]


def scan_full_turn(
    robot: Robot, steps: int = 24, readings: int = 3, clockwise: bool | None = None
) -> list[ScanRay]:
    """The paper's scan (section 3): a full turn in place, keeping per sonar and heading the
    lowest valid of ``readings`` readings. Returns rays in the odometry frame. Unless told,
    each scan turns the other way from the robot's last, so a turn scale error cancels
    instead of building up a heading error scan after scan."""
    if clockwise is None:
        clockwise = not robot.last_scan_clockwise
    robot.last_scan_clockwise = clockwise
    rays: list[ScanRay] = []
    step = (-1.0 if clockwise else 1.0) * 2.0 * math.pi / steps
    for _ in range(steps):
        best: dict[int, float] = {}
        for _ in range(readings):
            for rd in robot.sense():
                if rd.range_m is None or rd.range_m < SONAR_MIN_RANGE_M:
                    continue
                if rd.index not in best or rd.range_m < best[rd.index]:
                    best[rd.index] = rd.range_m
        pose = robot.odometry()
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        for spec in robot.sonars:
            rays.append(
                ScanRay(
                    x=pose.x + c * spec.x_m - s * spec.y_m,
                    y=pose.y + s * spec.x_m + c * spec.y_m,
                    bearing=normalize_angle(pose.theta + spec.heading_rad),
                    range_m=best.get(spec.index),
                )
            )
        robot.rotate(step)  # the last step closes the full turn
    return rays
