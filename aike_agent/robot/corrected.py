"""Dead reckoning with corrections: a robot whose odometry an agent can re-anchor.

Odometry drifts (paper 5.1). When the agent recognises where it is against a map, it moves
its belief with ``correct``; every pose the robot reports afterwards, and so every map built
from it, carries the correction. A rigid transform (a rotation about the origin, then a
translation) of the inner robot's odometry.
"""

from __future__ import annotations

import math
from typing import Any

from aike_agent.robot.base import MoveResult, Pose, Robot, SonarReading, normalize_angle


class CorrectedRobot(Robot):
    """Wraps a robot; ``odometry`` is the inner odometry under the current correction."""

    def __init__(self, inner: Robot) -> None:
        self.inner = inner
        self.sonars = inner.sonars
        self.radius_m = inner.radius_m
        self.max_range_m = inner.max_range_m
        self._fix = (0.0, 0.0, 0.0)  # dx, dy, dtheta

    def __getattr__(self, name: str) -> Any:
        # attributes of the inner robot (true_pose of a simulator, speed, ...) show through
        return getattr(self.inner, name)

    def _apply(self, p: Pose) -> Pose:
        dx, dy, dth = self._fix
        c, s = math.cos(dth), math.sin(dth)
        return Pose(c * p.x - s * p.y + dx, s * p.x + c * p.y + dy, normalize_angle(p.theta + dth))

    def odometry(self) -> Pose:
        return self._apply(self.inner.odometry())

    def correct(self, dx: float, dy: float, dtheta: float = 0.0) -> None:
        """Move the current belief by (dx, dy) and turn it by ``dtheta`` about itself."""
        cur = self.odometry()
        raw = self.inner.odometry()
        th = self._fix[2] + dtheta
        c, s = math.cos(th), math.sin(th)
        self._fix = (
            cur.x + dx - (c * raw.x - s * raw.y),
            cur.y + dy - (s * raw.x + c * raw.y),
            th,
        )

    def sense(self) -> list[SonarReading]:
        return self.inner.sense()

    def move(self, distance_m: float) -> MoveResult:
        return self.inner.move(distance_m)

    def rotate(self, angle_rad: float) -> float:
        return self.inner.rotate(angle_rad)

    @property
    def clock_s(self) -> float:
        return self.inner.clock_s

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()
