"""An in-process simulated Pioneer 1: seven sonars cast against a world, drift, collisions.

The sonar model (issue 2, pioneer-protocol.md): each sonar is a ~30 degree cone cast as a fan of
rays against the world at its own resolution (vectorised). A ray echoes only where it meets a
wall within ``INCIDENCE_LIMIT`` of the wall's normal (specular reflection); the reading is the
nearest echo in the cone. A cone with no echoing ray hears nothing or, sometimes, a long
multipath reading. Realistic noise adds range noise of 1 % + 1 cm and random dropouts.

Odometry drifts as a real Pioneer's does: each robot has a distance scale error of about 2 %
and a turn scale error of about 1 degree per full turn, both with a per-motion random part.
The simulated clock advances at Pioneer speeds (400 mm/s, 100 deg/s, a sonar cycle per sense).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from aike_agent.robot.base import (
    PIONEER1_RADIUS_M,
    SONAR_CONE_RAD,
    SONAR_MAX_RANGE_M,
    SONAR_MIN_RANGE_M,
    MoveResult,
    Pose,
    Robot,
    SonarReading,
    SonarSpec,
    normalize_angle,
)
from shared.world import World, WorldError

INCIDENCE_LIMIT_RAD = math.radians(25.0)
RAYS_PER_CONE = 9

MAX_SPEED_MPS = 0.4
MAX_TURN_RADPS = math.radians(100.0)
SONAR_CYCLE_S = 0.28  # seven sonars fired in sequence, ~40 ms each
MOTION_SETTLE_S = 0.4  # accelerate, decelerate and settle before sensing
TURN_INCREMENT_RAD = math.radians(5.0)


@dataclass(frozen=True)
class NoiseModel:
    """Sensor and odometry noise; ``none`` is exact, ``realistic`` is a harsh Pioneer 1."""

    range_frac: float = 0.0
    range_abs_m: float = 0.0
    dropout_p: float = 0.0
    multipath_p: float = 0.0
    dist_scale: float = 0.0  # systematic distance error (fraction), sign drawn per robot
    dist_jitter: float = 0.0  # per-move random distance error (fraction)
    turn_scale: float = 0.0  # systematic turn error (fraction of the turn), sign per robot
    turn_jitter: float = 0.0  # per-turn random error (fraction of the turn)

    @classmethod
    def named(cls, name: str) -> NoiseModel:
        """``realistic`` or ``none``."""
        if name == "none":
            return cls()
        if name == "realistic":
            return cls(
                range_frac=0.01,
                range_abs_m=0.01,
                dropout_p=0.03,
                multipath_p=0.5,
                dist_scale=0.02,
                dist_jitter=0.005,
                turn_scale=1.0 / 360.0,
                turn_jitter=0.3 / 360.0,
            )
        raise ValueError(f"unknown noise model {name!r} (use realistic or none)")


#: Other bodies in the world (for shared worlds): returns (x, y, radius) discs to avoid.
ObstacleFn = Callable[[], list[tuple[float, float, float]]]


class SimRobot(Robot):
    """A simulated Pioneer 1 in a ``World``; odometry starts at (0, 0) facing north."""

    def __init__(
        self,
        world: World,
        start: tuple[float, float] | None = None,
        noise: str | NoiseModel = "realistic",
        seed: int = 0,
        heading: float = math.pi / 2,
        others: ObstacleFn | None = None,
    ) -> None:
        self.world = world
        self.noise = NoiseModel.named(noise) if isinstance(noise, str) else noise
        self.rng = np.random.default_rng(seed)
        self.others = others
        start = start if start is not None else world.default_start
        if start is None:
            raise WorldError("the world has no default start; give a start position")
        res = world.resolution_m
        # metres from each world cell to the nearest occupied cell (or the world's edge)
        padded = np.pad(~world.occupied, 1, constant_values=False)
        self._clearance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * res - res / 2
        self.true_pose = Pose(float(start[0]), float(start[1]), heading)
        if not self._body_fits(self.true_pose.x, self.true_pose.y):
            raise WorldError(
                f"start ({start[0]:.2f}, {start[1]:.2f}) is inside a wall or off the map"
            )
        self._odo = Pose(0.0, 0.0, heading)
        self._start_heading = heading
        sign = self.rng.choice([-1.0, 1.0], size=2)
        self._dist_err = float(sign[0] * self.noise.dist_scale)
        self._turn_err = float(sign[1] * self.noise.turn_scale)
        self._clock = 0.0
        #: Checked during motion: when it returns True the robot stops at once.
        self.interrupt: Callable[[], bool] | None = None
        #: Simulated seconds per wall second (None: as fast as it computes).
        self.speed: float | None = None
        self._cast_cache: (
            tuple[tuple[Pose, tuple[SonarSpec, ...]], np.ndarray, np.ndarray, np.ndarray] | None
        ) = None
        offsets = np.linspace(-SONAR_CONE_RAD / 2, SONAR_CONE_RAD / 2, RAYS_PER_CONE)
        self._ray_offsets = offsets
        step = res * 0.98  # under a cell: a step crosses at most one row and one column
        self._samples = np.arange(step, SONAR_MAX_RANGE_M + step, step)

    # --- Robot interface -------------------------------------------------------------------
    @property
    def clock_s(self) -> float:
        return self._clock

    def odometry(self) -> Pose:
        return self._odo

    def sense(self) -> list[SonarReading]:
        """One reading per sonar at the true pose (a full sonar cycle of simulated time)."""
        self._advance(SONAR_CYCLE_S)
        return [SonarReading(i, r, self._clock) for i, r in enumerate(self.sonar_ranges())]

    def rotate(self, angle_rad: float) -> float:
        """Turn in place; the truth turns by the odometry's angle times the turn error.
        An ``interrupt`` (pause, halt) stops the turn short; returns the odometry's turn."""
        jitter = self.rng.normal(0.0, self.noise.turn_jitter) if self.noise.turn_jitter else 0.0
        scale = 1.0 + self._turn_err + jitter
        n = max(1, int(math.ceil(abs(angle_rad) / TURN_INCREMENT_RAD)))
        done = 0.0
        for _ in range(n):
            if self.interrupt is not None and self.interrupt():
                break
            inc = angle_rad / n
            p = self.true_pose
            self.true_pose = Pose(p.x, p.y, normalize_angle(p.theta + inc * scale))
            o = self._odo
            self._odo = Pose(o.x, o.y, normalize_angle(o.theta + inc))
            done += inc
            self._advance(abs(inc) / MAX_TURN_RADPS)
        self._advance(MOTION_SETTLE_S)
        return done

    def move(self, distance_m: float) -> MoveResult:
        """Drive straight; a blocked body stops short and reports a stall."""
        jitter = self.rng.normal(0.0, self.noise.dist_jitter) if self.noise.dist_jitter else 0.0
        scale = 1.0 + self._dist_err + jitter
        true_total = distance_m * scale
        n = max(1, int(math.ceil(abs(true_total) / 0.01)))
        p = self.true_pose
        c, s = math.cos(p.theta), math.sin(p.theta)
        done = 0.0
        stalled = False
        o = self._odo
        oc, os_ = math.cos(o.theta), math.sin(o.theta)
        for k in range(1, n + 1):
            if self.interrupt is not None and self.interrupt():
                break  # stopped at once, as a STOP command does
            d = true_total * k / n
            if not self._body_fits(p.x + c * d, p.y + s * d):
                stalled = True
                break
            step = abs(d - done)
            done = d
            # the pose moves increment by increment, so other robots see it move
            self.true_pose = Pose(p.x + c * done, p.y + s * done, p.theta)
            self._odo = Pose(o.x + oc * done / scale, o.y + os_ * done / scale, o.theta)
            self._advance(step / MAX_SPEED_MPS)
        self._advance(MOTION_SETTLE_S)
        return MoveResult(done / scale, stalled)

    def _advance(self, dt_s: float) -> None:
        """Advance the simulated clock; at a finite ``speed``, also wall time (dt / speed)."""
        self._clock += dt_s
        if self.speed is not None and self.speed > 0 and dt_s > 0:
            time.sleep(dt_s / self.speed)

    # --- continuous motion, for the Pioneer emulator --------------------------------------
    def step(self, v_mps: float, w_radps: float, dt_s: float) -> bool:
        """Integrate velocity commands for ``dt_s``; returns True when the body is blocked."""
        self._clock += dt_s
        p = self.true_pose
        scale = 1.0 + self._dist_err
        true_th = normalize_angle(p.theta + w_radps * (1.0 + self._turn_err) * dt_s)
        nx = p.x + math.cos(p.theta) * v_mps * scale * dt_s
        ny = p.y + math.sin(p.theta) * v_mps * scale * dt_s
        stalled = bool(v_mps) and not self._body_fits(nx, ny)
        if stalled:
            nx, ny = p.x, p.y
        self.true_pose = Pose(nx, ny, true_th)
        o = self._odo
        dist = 0.0 if stalled else v_mps * dt_s
        self._odo = Pose(
            o.x + math.cos(o.theta) * dist,
            o.y + math.sin(o.theta) * dist,
            normalize_angle(o.theta + w_radps * dt_s),
        )
        return stalled

    # --- sensing ---------------------------------------------------------------------------
    def sonar_ranges(self, specs: tuple[SonarSpec, ...] | None = None) -> list[float | None]:
        """One noisy reading per sonar at the current true pose (None: no echo); ``specs``
        casts another ring (a P2/P3's) than this robot's own."""
        echo, axis_hit, _ = self._cast(specs or self.sonars)
        nz = self.noise
        out: list[float | None] = []
        for i in range(len(echo)):
            r = float(echo[i])
            if not math.isfinite(r):
                # no echoing ray: silence or a long multipath reading
                if (
                    nz.multipath_p
                    and math.isfinite(axis_hit[i])
                    and self.rng.random() < nz.multipath_p
                ):
                    r = float(axis_hit[i]) * float(self.rng.uniform(1.3, 2.2))
                else:
                    out.append(None)
                    continue
            if nz.dropout_p and self.rng.random() < nz.dropout_p:
                out.append(None)
                continue
            if nz.range_frac or nz.range_abs_m:
                r += float(self.rng.normal(0.0, nz.range_frac * r + nz.range_abs_m))
            if r >= SONAR_MAX_RANGE_M:
                out.append(None)
            else:
                out.append(max(r, SONAR_MIN_RANGE_M))
        return out

    def _cast(self, specs: tuple[SonarSpec, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noise-free cone geometry at the true pose: nearest echo per sonar, axis hit range,
        and each ray's first hit range (the walls' part cached while the robot stands still;
        the other robots, who move on their own, looked at every time)."""
        p = self.true_pose
        c, s = math.cos(p.theta), math.sin(p.theta)
        sx = np.array([p.x + c * sp.x_m - s * sp.y_m for sp in specs])
        sy = np.array([p.y + s * sp.x_m + c * sp.y_m for sp in specs])
        heads = np.array([p.theta + sp.heading_rad for sp in specs])
        ang = heads[:, None] + self._ray_offsets[None, :]  # (S, R)
        key = (p, specs)
        if self._cast_cache is not None and self._cast_cache[0] == key:
            _, echo, axis, hit = self._cast_cache
        else:
            hit, echoes = cast_rays(self.world, sx, sy, ang, self._samples)
            echo = np.where(echoes, hit, np.inf).min(axis=1)
            axis = hit[:, RAYS_PER_CONE // 2]
            self._cast_cache = (key, echo, axis, hit)
        # other robots are round and always echo
        if self.others is not None:
            for ox, oy, orad in self.others():
                d = disc_hits(sx, sy, ang, ox, oy, orad)
                echo = np.minimum(echo, d.min(axis=1))
        return echo, axis, hit

    def _body_fits(self, x: float, y: float) -> bool:
        """Whether the round body at (x, y) clears the world's walls and the other robots."""
        r, c = self.world.cell_of(x, y)
        rows, cols = self._clearance.shape
        if not (0 <= r < rows and 0 <= c < cols):
            return False
        clear = self._clearance[r, c]
        if clear < PIONEER1_RADIUS_M - self.world.resolution_m:
            return False
        # near a wall the cell-centre distance is only a cell's width right: check exactly
        if clear < PIONEER1_RADIUS_M + self.world.resolution_m and not self.world.clearance_ok(
            x, y, PIONEER1_RADIUS_M
        ):
            return False
        if self.others is not None:
            for ox, oy, orad in self.others():
                if math.hypot(ox - x, oy - y) < orad + PIONEER1_RADIUS_M:
                    return False
        return True


def cast_rays(
    world: World, sx: np.ndarray, sy: np.ndarray, ang: np.ndarray, samples: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """March rays from sensor positions ``(sx, sy)`` (shape (S,)) at angles ``ang`` (S, R).

    Returns the first-hit range of each ray (inf when nothing within range) and whether that
    hit echoes: the ray meets the face of the wall within INCIDENCE_LIMIT of its normal, or
    hits a corner (a corner reflects back)."""
    res = world.resolution_m
    occ = world.occupied
    rows, cols = occ.shape
    dx, dy = np.cos(ang), np.sin(ang)
    px = sx[:, None, None] + dx[..., None] * samples  # (S, R, N)
    py = sy[:, None, None] + dy[..., None] * samples
    ci = np.floor((px - world.origin[0]) / res).astype(np.int64)
    ri = np.floor((py - world.origin[1]) / res).astype(np.int64)
    outside = (ci < 0) | (ci >= cols) | (ri < 0) | (ri >= rows)
    blocked = outside | occ[np.clip(ri, 0, rows - 1), np.clip(ci, 0, cols - 1)]
    any_hit = blocked.any(axis=2)
    first = np.argmax(blocked, axis=2)
    hit = np.where(any_hit, samples[first], np.inf)
    prev = np.maximum(first - 1, 0)
    take = np.take_along_axis
    r1, c1 = take(ri, first[..., None], 2)[..., 0], take(ci, first[..., None], 2)[..., 0]
    r0, c0 = take(ri, prev[..., None], 2)[..., 0], take(ci, prev[..., None], 2)[..., 0]
    crossed_col = c1 != c0
    crossed_row = r1 != r0
    sxx, syy = sx[:, None], sy[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        xf = world.origin[0] + np.where(c1 > c0, c1, c0) * res  # the column boundary crossed
        yf = world.origin[1] + np.where(r1 > r0, r1, r0) * res
        tx = np.where(crossed_col, (xf - sxx) / dx, np.inf)
        ty = np.where(crossed_row, (yf - syy) / dy, np.inf)
    # a sample step that crossed both boundaries passed through the neighbour entered first;
    # when that neighbour is wall, the ray hit its face
    both = crossed_col & crossed_row
    col_first = tx < ty
    mid_r = np.where(col_first, r0, r1)
    mid_c = np.where(col_first, c1, c0)
    mid_out = (mid_c < 0) | (mid_c >= cols) | (mid_r < 0) | (mid_r >= rows)
    mid_occ = mid_out | occ[np.clip(mid_r, 0, rows - 1), np.clip(mid_c, 0, cols - 1)]
    via_col = np.where(both, np.where(mid_occ, col_first, ~col_first), crossed_col)
    t_face = np.where(
        both,
        np.where(mid_occ, np.minimum(tx, ty), np.maximum(tx, ty)),
        np.where(crossed_col, tx, ty),
    )
    cos_inc = np.where(via_col, np.abs(dx), np.abs(dy))
    echoes = any_hit & (cos_inc >= math.cos(INCIDENCE_LIMIT_RAD))
    lo = np.where(first > 0, samples[prev], 0.0)
    ok = any_hit & np.isfinite(t_face) & (t_face >= lo - 1e-9) & (t_face <= hit + 1e-9)
    hit = np.where(ok, t_face, hit)
    return hit, echoes


def disc_hits(
    sx: np.ndarray, sy: np.ndarray, ang: np.ndarray, ox: float, oy: float, radius: float
) -> np.ndarray:
    """Range along each ray (S, R) to a disc at (ox, oy), inf where it misses."""
    dx, dy = np.cos(ang), np.sin(ang)
    fx, fy = (sx - ox)[:, None], (sy - oy)[:, None]
    b = fx * dx + fy * dy
    c = fx * fx + fy * fy - radius * radius
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)
