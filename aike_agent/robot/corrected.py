"""Dead reckoning with corrections: a robot whose odometry an agent can re-anchor.

Odometry drifts (paper 5.1). When the agent recognises where it is against a map, it moves
its belief with ``correct``; every pose the robot reports afterwards, and so every map built
from it, carries the correction. A rigid transform (a rotation about the origin, then a
translation) of the inner robot's odometry.

Its distance scale is calibrated too (``calibrate``): a wheel a little smaller or larger than
the odometry assumes (the Pioneer's tyres, its load) makes every distance a few percent long
or short, always the same way, and the drift grows with the way driven wherever no wall shows
it. The walls seen square-on before and after a move (``aike_agent.mapping.wall_odometry``)
show how far it truly went along their axis: the scale is the least-squares ratio of those
true distances to the odometry's, over every such move so far. It is the walls' measure of the
way, no better: a sonar whose range noise grows with the range sees a wall a little nearer the
farther it is (the nearest echoes are taken), and so measures every way short by that share
(1 to 1.5 % in the simulator's realistic noise); the belief then holds one scale all over
the place, where uncalibrated moves with no wall in view drifted by the wheel's error.
"""

from __future__ import annotations

import math
from typing import Any

from aike_agent.robot.base import MoveResult, Pose, Robot, SonarReading, normalize_angle

#: The scale is applied once the moves that measured it add up to this much way (m, summed
#: as squares over the axes: sixteen 0.5 m moves): a few moves' wall noise (a centimetre or
#: two each) says nothing about a 2 % error.
CALIBRATE_AFTER_M2 = 4.0
#: The scale stays within this of 1 (a wheel's error is a few percent: a larger one is a
#: stall or a wall mistaken for another).
MAX_SCALE_ERROR = 0.1
#: A wall's coordinate in one scan is good to about this (m): a slip larger than the scale's
#: largest error and this is something else (a stall, another wall) and is not counted.
SLIP_NOISE_M = 0.03


class CorrectedRobot(Robot):
    """Wraps a robot; ``odometry`` is the inner odometry under the current correction."""

    def __init__(self, inner: Robot) -> None:
        self.inner = inner
        self.sonars = inner.sonars
        self.radius_m = inner.radius_m
        self.max_range_m = inner.max_range_m
        self._fix = (0.0, 0.0, 0.0)  # dx, dy, dtheta
        self.scale = 1.0  # true distance per odometry distance
        self._true_raw = 0.0  # sums over measured moves: true x raw, raw x raw (per axis)
        self._raw_raw = 0.0

    def __getattr__(self, name: str) -> Any:
        # attributes of the inner robot (true_pose of a simulator, speed, ...) show through
        return getattr(self.inner, name)

    def _apply(self, p: Pose) -> Pose:
        dx, dy, dth = self._fix
        c, s = math.cos(dth), math.sin(dth)
        x, y = self.scale * p.x, self.scale * p.y
        return Pose(c * x - s * y + dx, s * x + c * y + dy, normalize_angle(p.theta + dth))

    def odometry(self) -> Pose:
        return self._apply(self.inner.odometry())

    def correct(self, dx: float, dy: float, dtheta: float = 0.0) -> None:
        """Move the current belief by (dx, dy) and turn it by ``dtheta`` about itself."""
        cur = self.odometry()
        self._anchor(cur.x + dx, cur.y + dy, self._fix[2] + dtheta)

    def _anchor(self, x: float, y: float, th: float) -> None:
        """The fix that puts the inner robot's pose, scaled and turned by ``th``, at (x, y)."""
        raw = self.inner.odometry()
        c, s = math.cos(th), math.sin(th)
        rx, ry = self.scale * raw.x, self.scale * raw.y
        self._fix = (x - (c * rx - s * ry), y - (s * rx + c * ry), th)

    def calibrate(
        self, moved: tuple[float, float], slip: tuple[float | None, float | None]
    ) -> None:
        """One move's evidence on the distance scale: ``moved``, the believed displacement
        (x, y) since the last scan (nothing else corrected the belief in between), and the
        slip the walls showed along each axis (believed minus true; None where no wall
        showed it). Once enough moves measured it, the scale is the least-squares ratio of
        true to raw distances (``CALIBRATE_AFTER_M2``, ``MAX_SCALE_ERROR``); the belief
        stands where it is, the moves after it are scaled."""
        for m, e in zip(moved, slip, strict=True):
            if e is None or abs(m) < 1e-6 or abs(e) > MAX_SCALE_ERROR * abs(m) + SLIP_NOISE_M:
                continue  # not shown, no way along it, or more than a scale error (a stall)
            raw = m / self.scale
            self._true_raw += (m - e) * raw
            self._raw_raw += raw * raw
        if self._raw_raw < CALIBRATE_AFTER_M2:
            return
        scale = min(max(self._true_raw / self._raw_raw, 1 - MAX_SCALE_ERROR), 1 + MAX_SCALE_ERROR)
        cur = self.odometry()
        self.scale = scale
        self._anchor(cur.x, cur.y, self._fix[2])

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
