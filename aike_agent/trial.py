"""One scored exploration of a known world: the piece shared by ``aike explore`` and the
benchmarks. Scoring follows the paper (section 5.2): the best-fit translation is found on the
final map, and the acquisition curve is scored at that translation."""

from __future__ import annotations

import time
from dataclasses import dataclass

from aike_agent.explorer import ExplorationResult, Explorer, StepRecord
from aike_agent.robot.base import Robot
from aike_agent.robot.sim import SimRobot
from aike_agent.strategies import make_strategy
from shared.accuracy import Scorer
from shared.world import World


@dataclass
class Trial:
    """A finished, scored exploration."""

    result: ExplorationResult
    accuracy: float | None
    coverage: float | None
    wall_time_s: float

    @property
    def trace(self) -> list[StepRecord]:
        return self.result.trace


def run_trial(
    world: World | None,
    start: tuple[float, float] | None,
    strategy: str = "aike",
    seed: int = 0,
    noise: str = "realistic",
    max_steps: int | None = 150,
    robot: Robot | None = None,
    on_step: object = None,
) -> Trial:
    """Explore with a simulated robot in ``world`` (or the given ``robot``) and score it
    against ``world`` when there is one."""
    t0 = time.perf_counter()
    if robot is None:
        if world is None:
            raise ValueError("a simulated robot needs a world")
        robot = SimRobot(world, start, noise=noise, seed=seed)
    scorer = None
    if world is not None:
        start_xy = start if start is not None else world.default_start
        if start_xy is None:
            raise ValueError("scoring needs the start position")
        res, origin, shape = Explorer.lattice()
        scorer = Scorer(world, res, origin, shape, start_xy)
    truth_pose = getattr(robot, "true_pose", None)
    explorer = Explorer(
        robot,
        make_strategy(strategy),
        max_steps=max_steps,
        seed=seed,
        truth_pose=(lambda: robot.true_pose) if truth_pose is not None else None,  # type: ignore[attr-defined]
        on_step=on_step,  # type: ignore[arg-type]
    )
    result = explorer.run()
    acc = cov = None
    if scorer is not None:
        # the cleaned map is cropped on the explorer's lattice: put it back to score it
        full = explorer.grid.copy()
        full.data[:] = 0.5
        r0, c0 = full.world_to_cell(result.grid.origin[0] + 1e-6, result.grid.origin[1] + 1e-6)
        full.data[r0 : r0 + result.grid.rows, c0 : c0 + result.grid.cols] = result.grid.data
        shift = scorer.best_shift(full.data)
        acc, cov = scorer.score(full.data, shift)
        for rec, snap in zip(result.trace, explorer.snapshots, strict=True):
            rec.accuracy, rec.coverage = scorer.score(snap, shift)
    return Trial(result, acc, cov, time.perf_counter() - t0)
