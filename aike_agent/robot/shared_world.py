"""One simulated building for several robots: each sees the others as obstacles (sonar and
collisions), so a doorway conflict is a physical one. Thread-safe: each agent runs its robot
in its own thread."""

from __future__ import annotations

import math
import threading

from aike_agent.robot.base import PIONEER1_RADIUS_M, Pose
from aike_agent.robot.sim import NoiseModel, SimRobot
from shared.world import World


class SharedWorld:
    """A world with several SimRobots in it."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.robots: dict[str, SimRobot] = {}
        self._lock = threading.Lock()

    def add(
        self,
        name: str,
        start: tuple[float, float],
        noise: str | NoiseModel = "realistic",
        seed: int = 0,
        heading: float = math.pi / 2,
    ) -> SimRobot:
        """A new robot at ``start`` that sees every other robot of this world."""
        with self._lock:
            if name in self.robots:
                raise ValueError(f"a robot named {name!r} is already in the world")
            for other in self.robots.values():
                p = other.true_pose
                if math.hypot(p.x - start[0], p.y - start[1]) < 2 * PIONEER1_RADIUS_M + 0.05:
                    raise ValueError(f"start {start} overlaps another robot")
            robot = SimRobot(
                self.world,
                start,
                noise=noise,
                seed=seed,
                heading=heading,
                others=lambda: self._others(name),
            )
            self.robots[name] = robot
            return robot

    def _others(self, name: str) -> list[tuple[float, float, float]]:
        return [
            (r.true_pose.x, r.true_pose.y, r.radius_m)
            for n, r in list(self.robots.items())
            if n != name
        ]

    def poses(self) -> dict[str, Pose]:
        """Every robot's true pose (for checks and the dashboard)."""
        return {n: r.true_pose for n, r in list(self.robots.items())}
