"""Finding a doorway with the sonars before going through it.

Dead reckoning brings the robot to a doorway give or take a few decimetres along the wall, and
a Pioneer is only half a metre wide: a doorway is found by looking, as a person feels along a
wall in the dark. The robot drives along the doorway's wall with its side sonar square to it.
A square-on wall always echoes (a sonar misses a wall only at a glancing angle); the beam reads
far while its whole cone passes through the opening. The cone narrows the run of far readings
by the same amount at both jambs, so the run's middle is the doorway's centre.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from aike_agent.robot.base import Robot

#: How far apart along the wall the side sonar is read.
STEP_M = 0.06
#: An echo this much farther than the wall came through the opening.
THROUGH_M = 0.5
#: Readings nearer than this are the wall beside the robot.
WALL_MAX_M = 1.5
#: The narrowest run of far readings that is an opening. A sonar misses a square-on wall's echo
#: now and then, one to three readings in a row (up to 0.18 m of run): with two readings
#: enough, 6 of 60 runs of the realistic model along a plain wall of the office felt such an
#: "opening", and a robot that took one for its doorway put its belief that far off (0.94 m,
#: seen in the office fleet). A doorway of 0.6 m, felt from 0.65 m off its wall line, still
#: reads far over 0.6 m less the 30 degree cone's spread on the wall (0.35 m): 0.25 m.
MIN_OPENING_M = 0.24

#: How far off along the wall the belief may be when feeling for a doorway up to
#: ``DOOR_MAX_M`` wide and still find it, either way. Along a corridor, where only its ends pin
#: the belief down, a robot far from both can be this far off.
BELIEF_OFF_M = 0.7
DOOR_MAX_M = 1.0
#: Where the wall leaves room, the side sonar's run reaches this far before and beyond the
#: doorway's centre: past the far jamb by the belief's error, the half width of the sonar's
#: cone on the wall and a reading or two.
FEEL_REACH_M = BELIEF_OFF_M + DOOR_MAX_M / 2 + 0.25
#: The robot's run reaches at least this far either side of the doorway's centre, or the wall
#: is not felt along at all (in a room the walls pin the belief down to less than this).
FEEL_MIN_M = 1.0
#: An opening felt farther than this from where the map has the doorway is another one
#: (doorways along one wall stand 2 m and more apart, centre to centre).
FEEL_MAX_SLIP_M = 0.95


def side_sonar(robot: Robot, left: bool) -> int:
    """The index of the sonar pointing most squarely to the robot's left (or right)."""
    want = math.pi / 2 if left else -math.pi / 2
    return min(robot.sonars, key=lambda s: abs(s.heading_rad - want)).index


def feel_along_wall(
    robot: Robot,
    run_m: float,
    expected_along_m: float,
    left: bool,
    keep_going: Callable[[], bool] | None = None,
) -> tuple[float | None, bool]:
    """Drive straight ahead up to ``run_m``, reading the side sonar on the wall's side, and
    find the opening in the wall whose centre is nearest ``expected_along_m`` (measured along
    the drive from where the robot started). Returns the opening's centre in the same measure
    (the sonar's own offset taken into account), or None when no opening was bounded by wall
    on both sides; and whether the drive went its whole way (a stall, on a robot in the way,
    or ``keep_going`` turning false ends it early). Stops early once an opening has been
    passed."""
    felt = feel_openings(robot, run_m, expected_along_m, left, keep_going)
    return felt.nearest(expected_along_m), felt.whole


@dataclass(frozen=True)
class Felt:
    """What one run along a wall felt: the centres of the openings bounded by wall on both
    sides, the stretch of wall the side sonar read (both measured along the drive from where
    the robot started), whether the drive went its whole way, and whether a stall ended it
    (something in the way: a robot, or a wall where the belief has none)."""

    openings: tuple[float, ...]
    read_from: float
    read_to: float
    whole: bool
    stalled: bool = False

    def nearest(self, along: float) -> float | None:
        """The opening whose centre is nearest ``along``; None without one."""
        return min(self.openings, key=lambda c: abs(c - along), default=None)

    def read(self, lo: float, hi: float) -> bool:
        """Whether the run read the whole stretch from ``lo`` to ``hi``."""
        return self.read_from <= lo and hi <= self.read_to


def feel_openings(
    robot: Robot,
    run_m: float,
    expected_along_m: float,
    left: bool,
    keep_going: Callable[[], bool] | None = None,
    read_to_m: float | None = None,
) -> Felt:
    """``feel_along_wall``'s run, with every opening it felt: it stops early once the opening
    nearest ``expected_along_m`` has been passed (and, given ``read_to_m``, once the sonar has
    read the wall that far)."""
    idx = side_sonar(robot, left)
    forward = robot.sonars[idx].x_m
    start = robot.odometry()
    c, s = math.cos(start.theta), math.sin(start.theta)
    samples: list[tuple[float, float | None]] = []

    def along() -> float:
        p = robot.odometry()
        return (p.x - start.x) * c + (p.y - start.y) * s + forward

    def read() -> None:
        rd = robot.sense()[idx]
        samples.append((along(), rd.range_m))

    def felt(whole: bool, stalled: bool = False) -> Felt:
        return Felt(tuple(_openings(samples)), samples[0][0], samples[-1][0], whole, stalled)

    read()
    while along() - forward < run_m:
        if keep_going is not None and not keep_going():
            return felt(False)
        if robot.move(STEP_M).stalled:
            return felt(False, stalled=True)
        read()
        centre = felt(True).nearest(expected_along_m)
        if (centre is not None and along() > centre + 0.5
                and (read_to_m is None or along() >= read_to_m)):
            break  # the opening is behind us and closed by wall
    return felt(True)


def _openings(samples: list[tuple[float, float | None]]) -> list[float]:
    """The centres of the runs of far readings bounded by near ones (the wall) on both sides."""
    near = [r for _, r in samples if r is not None and r < WALL_MAX_M]
    if not near:
        return []
    wall = sorted(near)[len(near) // 2]
    far = [r is None or r > wall + THROUGH_M for _, r in samples]
    out: list[float] = []
    k = 0
    while k < len(samples):
        if not far[k]:
            k += 1
            continue
        j = k
        while j + 1 < len(samples) and far[j + 1]:
            j += 1
        if k > 0 and j + 1 < len(samples):
            lo = (samples[k - 1][0] + samples[k][0]) / 2
            hi = (samples[j][0] + samples[j + 1][0]) / 2
            if hi - lo >= MIN_OPENING_M - 1e-9:
                out.append((lo + hi) / 2)
        k = j + 1
    return out


def feel_run(fits: Callable[[float], bool], forward_m: float, step_m: float,
             reach_before_m: float = FEEL_REACH_M, reach_beyond_m: float = FEEL_REACH_M,
             ) -> tuple[float, float] | None:
    """How far before and beyond a doorway the robot's run along its wall goes: as far as
    ``fits(t)`` (the robot's centre may stand ``t`` metres along the wall from square before
    the doorway, negative before it) holds, up to where the side sonar (``forward_m`` ahead
    of the centre) reaches ``reach_before_m`` before and ``reach_beyond_m`` beyond the
    doorway (``FEEL_REACH_M`` either side unless told); None when the robot
    cannot run ``FEEL_MIN_M`` both ways."""

    def extent(sign: float, most: float) -> float:
        t = 0.0
        while t + step_m <= most + 1e-9 and fits(sign * (t + step_m)):
            t += step_m
        if t + 1e-9 < most and most - t < step_m and fits(sign * most):
            t = most
        return t

    if not fits(0.0):
        return None
    before = extent(-1.0, reach_before_m + forward_m)
    beyond = extent(1.0, reach_beyond_m - forward_m)
    if before + 1e-9 < FEEL_MIN_M or beyond + 1e-9 < FEEL_MIN_M:
        return None
    return before, beyond
