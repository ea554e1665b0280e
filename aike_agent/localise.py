"""Monte Carlo localisation against place maps: a pose *with its uncertainty*, all the time.

Method: Dellaert, Fox, Burgard and Thrun, "Monte Carlo Localization for Mobile Robots" (ICRA
1999), first shown on sonar robots like the paper's Pioneer 1; the models follow Thrun, Burgard
and Fox, *Probabilistic Robotics* (2005): the odometry motion model (5.4), the beam model of a
range finder (6.3) and low-variance resampling (4.3). Global localisation from a uniform prior
over several maps tempers the first scan in (annealed importance sampling, Neal 2001), so a few
thousand particles find a robot in a few hundred square metres.

**The beam model is the simulator's sonar, cast on the map.** A Polaroid sonar is a 30 degree
cone that echoes only off a wall met within 25 degrees of its normal (specular), and reads the
nearest such echo; a cone with no echoing ray is silent or, often, hears a long multipath echo
(``aike_agent.robot.sim``). A likelihood field (distance from the beam's end to the nearest
wall) would score an oblique wall that a sonar never hears as a match, and a reading from the
edge of the cone as a miss, so the expected reading is cast instead: per map cell and per
bearing bin, ``cast_rays`` (the simulator's own geometry, on the map's occupied cells) gives
the nearest echo in the cone and the range along its axis. Tables are filled lazily, only for
the cells particles stand in, so a growing map (exploration) costs a few hundred cells a scan.
The reading's likelihood is a mixture: a Gaussian about the expected echo (1 % + noise), a
uniform for anything else, something nearer than the wall (another robot), the multipath band
(1.3 to 2.2 times the axis range) where no echo is expected; silence is likely where no echo is
expected and rare where one is. Beams of one scan are far from independent (neighbouring
headings see the same wall, the map has 10 cm cells), so the scan's log-likelihood is tempered
by ``BEAM_TEMPER`` (as AMCL's beam skipping and Probabilistic Robotics 6.3.4 advise).

Interface (narrow, nav2/AMCL style)::

    loc = Localiser({place_id: grid, ...}, seed=1)
    loc.start_global()                      # woken up somewhere unknown: uniform over all maps
    loc.start_at(place_id, x, y, theta)     # or: a known start (the dock, a crossing)
    est = loc.update(rays, robot.odometry())  # after each full-turn scan (rays: scan_full_turn)
    loc.predict(robot.odometry())           # after a move, when no scan follows (optional)
    est.ambiguous, est.hypotheses           # several places or poses fit: do not act on it
    move = loc.propose_move()               # a move that tells the hypotheses apart

Poses: (x, y) metres and theta radians in the place map's frame; odometry is the robot's own
dead-reckoned pose (any frame), of which only differences are used.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from aike_agent.robot.base import (
    PIONEER1_RADIUS_M,
    PIONEER1_SONARS,
    SONAR_CONE_RAD,
    SONAR_MAX_RANGE_M,
    Pose,
    ScanRay,
)
from aike_agent.robot.sim import cast_rays
from shared.grid import FREE, OCCUPIED, OccupancyGrid
from shared.world import World

# --- the sonar beam model -------------------------------------------------------------------
#: Bearing bins of the expected-range tables (5 degrees: the cone spans 7 bins).
BEARING_BINS = 72
#: Expected readings are no echo beyond this (the sonar's reach).
MAX_RANGE_M = SONAR_MAX_RANGE_M
#: Range noise of an echo: the sonar's 1 % + 1 cm, plus the map's 10 cm cells and wall offsets.
SIGMA_ABS_M = 0.06
SIGMA_FRAC = 0.02
#: The sonar's own range noise (the simulator's ``realistic``, pioneer-protocol.md) and how
#: short the lowest of a scan's three readings reads on average (the mean of the least of
#: three normal draws is 0.85 standard deviations below the mean).
SONAR_NOISE_FRAC = 0.01
SONAR_NOISE_ABS_M = 0.01
READ_SHORT = 0.85
W_HIT = 0.80  # an echo where the map has its wall
W_SHORT = 0.08  # something nearer than the wall (another robot, a person, a chair)
W_RAND = 0.12  # anything in range (multipath, cross-talk)
#: Multipath: where the cone hears no echo, a long reading 1.3 to 2.2 times the axis range.
MULTIPATH_LO, MULTIPATH_HI = 1.25, 2.3
W_MULTIPATH = 0.75
#: Silence where an echo is expected (dropouts, a wall the map has but the cone misses).
P_SILENT_ECHO = 0.06
#: Silence where nothing can echo (nothing within reach along the axis either).
P_SILENT_OPEN = 0.9
#: Silence where the cone hears no echo but its axis meets a wall within reach.
P_SILENT_MULTIPATH = 0.2
#: The scan's log-likelihood is multiplied by this (its beams are strongly correlated).
BEAM_TEMPER = 0.05
#: A particle whose body would overlap a wall (or stands off the map) gets this log-weight.
LOG_INSIDE_WALL = -12.0
#: One standing on an unknown cell (beyond the mapped part) gets this.
LOG_ON_UNKNOWN = -3.0

# --- the motion model (odometry, Probabilistic Robotics 5.4) ------------------------------
#: Rotation noise: per radian turned, and per metre driven (rad).
ALPHA_ROT_ROT = 0.02
ALPHA_ROT_TRANS = 0.03
#: Translation noise: per metre driven (a Pioneer's 2 % scale error), per radian turned (m).
ALPHA_TRANS_TRANS = 0.04
ALPHA_TRANS_ROT = 0.005
#: Noise added to every motion update that moved at all (keeps the cloud from collapsing).
FLOOR_XY_M = 0.01
FLOOR_THETA_RAD = math.radians(0.5)
#: Roughening after a resampling (Gordon et al. 1993): keeps duplicates apart.
ROUGHEN_XY_M = 0.015
ROUGHEN_THETA_RAD = math.radians(0.7)

# --- particles, hypotheses, confidence --------------------------------------------------------
N_GLOBAL = 3000
N_TRACK = 400
#: Particles per square metre of free space for a global start (at most N_GLOBAL).
GLOBAL_PER_M2 = 30.0
#: Tempering of the first scan of a global start: each step keeps this share of the particles
#: effective; Metropolis moves per step, their jitter (scaled by 1/sqrt(exponent), capped).
ANNEAL_ESS = 0.8
ANNEAL_MAX_STEPS = 40
ANNEAL_MOVES = 2
ANNEAL_JITTER_M = 0.03
ANNEAL_JITTER_MAX_M = 0.3
ANNEAL_JITTER_RAD = math.radians(2.0)
ANNEAL_JITTER_MAX_RAD = math.radians(20.0)
#: Particles within this of a hypothesis's centre (and on its map) belong to it.
CLUSTER_XY_M = 0.6
CLUSTER_THETA_RAD = math.radians(35.0)
MAX_HYPOTHESES = 6
#: Groups the between-mode update tells apart (the rest are weighed as plain MCL).
MAX_GROUPS = 12
#: A mode's peak is the mean log-likelihood of this many of its best particles.
PEAK_OF = 5
#: A hypothesis below this weight is not reported.
MIN_HYPOTHESIS_WEIGHT = 0.02
#: The best hypothesis must hold this share of the weight, or the answer is ambiguous.
CONFIDENT = 0.85
#: Expected ranges that differ by more than this tell hypotheses apart (each beam counts up
#: to 1 m); a metre more of driving must buy this much more separation.
CLEAR_DIFF_M = 0.2
MOVE_COST_PER_M = 0.01
#: Tracking particle count once the cloud is one confident, compact hypothesis.
TRACK_SPREAD_M = 0.4


@dataclass(frozen=True)
class Hypothesis:
    """One mode of the belief: a place, a pose in its map, and the share of weight it holds."""

    place: Hashable
    x: float
    y: float
    theta: float
    weight: float


@dataclass(frozen=True)
class Estimate:
    """The localiser's answer: the best hypothesis's pose and covariance (3 x 3 over x, y,
    theta; m², rad²), ``confidence`` = its share of the weight (0..1), every hypothesis best
    first. ``ambiguous`` answers are not to be acted on: tell them apart first."""

    x: float
    y: float
    theta: float
    cov: np.ndarray
    confidence: float
    place: Hashable
    hypotheses: tuple[Hypothesis, ...] = field(default=())
    threshold: float = CONFIDENT

    @property
    def ambiguous(self) -> bool:
        return self.confidence < self.threshold

    @property
    def std_xy_m(self) -> float:
        """The position's standard deviation (m, the root of the covariance's trace in x, y)."""
        return float(math.sqrt(max(self.cov[0, 0] + self.cov[1, 1], 0.0)))


@dataclass(frozen=True)
class Move:
    """A move to tell hypotheses apart: turn by ``turn_rad`` (CCW), then drive ``distance_m``;
    ``separation_m`` is how much the hypotheses' expected sonar readings differ there."""

    turn_rad: float
    distance_m: float
    separation_m: float


class LocaliseError(ValueError):
    """Bad input to the localiser (no maps, a map with no free space, an unknown place)."""


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class SonarMap:
    """One place map and its lazily filled expected-sonar tables (float32, 2 x 72 per cell)."""

    def __init__(self, grid: OccupancyGrid) -> None:
        self.grid = grid
        res = grid.resolution_m
        occ = grid.data == OCCUPIED
        self.occupied = occ
        self.free = grid.data == FREE
        self.unknown = ~occ & ~self.free
        # the map's walls as a world, for the simulator's cone geometry
        self._world = World(occ, res, grid.origin, name="map")
        step = res * 0.98  # under a cell: a step crosses at most one row and one column
        self._samples = np.arange(step, MAX_RANGE_M + step, step)
        # metres from each cell centre to the nearest occupied cell (the map's edge counts)
        padded = np.pad(~occ, 1, constant_values=False)
        self.clearance_m = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * res
        shape = (grid.rows, grid.cols, BEARING_BINS)
        self._echo = np.zeros(shape, dtype=np.float32)
        self._axis = np.zeros(shape, dtype=np.float32)
        self._done = np.zeros((grid.rows, grid.cols), dtype=bool)
        half = int(round(SONAR_CONE_RAD / 2 / (2 * math.pi / BEARING_BINS)))
        self._cone = np.arange(-half, half + 1)

    def standing(self) -> np.ndarray:
        """Cells a robot's centre can stand on: free, the body clear of every wall."""
        return self.free & (self.clearance_m >= PIONEER1_RADIUS_M)

    def _fill(self, cells: np.ndarray, chunk: int = 96) -> None:
        """Cast the tables of ``cells`` (flat indices not yet done)."""
        g = self.grid
        res = g.resolution_m
        bins = np.arange(BEARING_BINS) * (2 * math.pi / BEARING_BINS)
        for k in range(0, len(cells), chunk):
            flat = cells[k : k + chunk]
            r, c = np.divmod(flat, g.cols)
            sx = g.origin[0] + (c + 0.5) * res
            sy = g.origin[1] + (r + 0.5) * res
            ang = np.broadcast_to(bins, (len(flat), BEARING_BINS))
            hit, echoes = cast_rays(self._world, sx, sy, ang, self._samples)
            echo = np.where(echoes, hit, np.inf)
            idx = (np.arange(BEARING_BINS)[:, None] + self._cone[None, :]) % BEARING_BINS
            cone = echo[:, idx].min(axis=2)  # (n, bins): the nearest echo in the cone
            self._echo[r, c] = np.where(cone < MAX_RANGE_M, cone, np.inf)
            self._axis[r, c] = np.where(hit < MAX_RANGE_M, hit, np.inf)
            self._done[r, c] = True

    def expected(
        self, sx: np.ndarray, sy: np.ndarray, bearing: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Expected (echo, axis) readings of sonars at (sx, sy) pointing ``bearing`` (any
        equal shapes), each corrected for where the sensor lies inside its cell; and whether
        the sensor is on the map, off the walls. Ranges are inf where nothing echoes within
        reach, 0 for a sensor inside a wall or off the map."""
        g = self.grid
        res = g.resolution_m
        fc = (sx - g.origin[0]) / res
        fr = (sy - g.origin[1]) / res
        c = np.floor(fc).astype(np.int64)
        r = np.floor(fr).astype(np.int64)
        inside = (r >= 0) & (r < g.rows) & (c >= 0) & (c < g.cols)
        np.clip(r, 0, g.rows - 1, out=r)
        np.clip(c, 0, g.cols - 1, out=c)
        cell = r * g.cols + c
        inside &= ~self.occupied.ravel()[cell]  # a sensor inside a wall hears the wall at once
        todo = inside & ~self._done.ravel()[cell]
        if todo.any():
            self._fill(np.unique(cell[todo]))
        # linear between the two nearest bearing bins where both echo, else the nearer bin
        bf = bearing * (BEARING_BINS / (2 * math.pi))
        b0 = np.floor(bf)
        frac = bf - b0
        i0 = b0.astype(np.int64) % BEARING_BINS
        i1 = i0 + 1
        i1[i1 == BEARING_BINS] = 0
        base = cell * BEARING_BINS
        # the table holds the cell centre's ranges: move them by the sensor's offset along
        # the beam (exact for a wall square to it, close for the rest)
        along = ((fc - c - 0.5) * np.cos(bearing) + (fr - r - 0.5) * np.sin(bearing)) * res
        flat = self._echo.reshape(-1)
        v0 = np.take(flat, base + i0)
        v1 = np.take(flat, base + i1)
        with np.errstate(invalid="ignore"):
            echo = v0 + (v1 - v0) * frac
        near1 = frac >= 0.5
        echo = np.where(np.isfinite(echo), echo, np.where(near1, v1, v0))
        # the axis range only places the multipath band: the nearer bin will do
        axis = np.take(self._axis.reshape(-1), base + np.where(near1, i1, i0))
        out = []
        for v in (echo, axis):
            v = v - along
            np.maximum(v, 0.0, out=v)
            v[~inside] = 0.0
            out.append(v)
        return out[0], out[1], inside


def peak(ll: np.ndarray) -> float:
    """A mode's peak log-likelihood: the mean of its PEAK_OF best particles' (steadier than
    the single best)."""
    k = min(PEAK_OF, len(ll))
    return float(np.partition(ll, len(ll) - k)[len(ll) - k :].mean())


def as_sonar_map(m: OccupancyGrid | SonarMap) -> SonarMap:
    """A ``SonarMap`` of a grid (or the one given: its tables, once cast, are shared)."""
    return m if isinstance(m, SonarMap) else SonarMap(m)


def beam_log_likelihood(z: np.ndarray, echo: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Per-beam log-likelihood of readings ``z`` (nan: silence) given expected ``echo`` and
    ``axis`` ranges (inf: none within reach), all broadcast to one shape."""
    heard = np.isfinite(z)
    zz = np.where(heard, z, 0.0)
    has_echo = np.isfinite(echo)
    e = np.where(has_echo, echo, 0.0)
    e = e - READ_SHORT * (SONAR_NOISE_FRAC * e + SONAR_NOISE_ABS_M)
    sig = SIGMA_ABS_M + SIGMA_FRAC * e
    p_hit = np.exp(-0.5 * ((zz - e) / sig) ** 2) / (math.sqrt(2 * math.pi) * sig)
    p_short = np.where(zz < e, 1.0 / np.maximum(e, 0.1), 0.0)
    p_rand = 1.0 / MAX_RANGE_M
    p_echo = W_HIT * p_hit + W_SHORT * p_short + W_RAND * p_rand
    has_axis = np.isfinite(axis)
    a = np.where(has_axis, axis, 1.0)
    lo, hi = MULTIPATH_LO * a, np.minimum(MULTIPATH_HI * a, MAX_RANGE_M)
    band = has_axis & (zz >= lo) & (zz <= hi) & (hi > lo)
    p_mp = np.where(band, 1.0 / np.maximum(hi - lo, 0.05), 0.0)
    p_quiet = W_MULTIPATH * p_mp + (1.0 - W_MULTIPATH) * p_rand
    p_heard = np.where(has_echo, p_echo, p_quiet)
    p_silent = np.where(
        has_echo, P_SILENT_ECHO, np.where(has_axis, P_SILENT_MULTIPATH, P_SILENT_OPEN)
    )
    # densities and probabilities mix on a 10 cm bin: a reading is known to about a cell
    p = np.where(heard, p_heard * 0.1, p_silent)
    return np.log(np.maximum(p, 1e-12))


def rays_relative(rays: Sequence[ScanRay], odom: Pose) -> tuple[np.ndarray, ...]:
    """The scan's rays in the robot's body frame at ``odom`` (forward, left, bearing, range
    with nan for silence)."""
    c, s = math.cos(odom.theta), math.sin(odom.theta)
    dx = np.array([r.x - odom.x for r in rays])
    dy = np.array([r.y - odom.y for r in rays])
    fwd = c * dx + s * dy
    left = -s * dx + c * dy
    bear = wrap(np.array([r.bearing for r in rays]) - odom.theta)
    z = np.array([np.nan if r.range_m is None else r.range_m for r in rays], dtype=np.float64)
    return fwd, left, bear, z


class Localiser:
    """A particle filter over one or several place maps (keys: the places' ids)."""

    def __init__(
        self,
        maps: Mapping[Hashable, OccupancyGrid | SonarMap] | OccupancyGrid,
        seed: int = 0,
        n_global: int = N_GLOBAL,
        n_track: int = N_TRACK,
        confident: float = CONFIDENT,
    ) -> None:
        if isinstance(maps, OccupancyGrid):
            maps = {0: maps}
        if not maps:
            raise LocaliseError("no maps to localise in")
        self.keys: list[Hashable] = list(maps)
        self.maps = [as_sonar_map(maps[k]) for k in self.keys]
        self.rng = np.random.default_rng(seed)
        self.n_global = int(n_global)
        self.n_track = int(n_track)
        self.confident = float(confident)
        self._odom: Pose | None = None
        self.x = np.zeros(0)
        self.y = np.zeros(0)
        self.th = np.zeros(0)
        self.m = np.zeros(0, dtype=np.int64)
        self.logw = np.zeros(0)
        self._fresh_global = False

    # --- the prior ------------------------------------------------------------------------
    def set_map(self, place: Hashable, grid: OccupancyGrid | SonarMap) -> None:
        """Replace (or add) a place's map, say a newer version; its tables are cast anew
        (unless given a ``SonarMap`` of it, whose tables are shared)."""
        sm = as_sonar_map(grid)
        if place in self.keys:
            self.maps[self.keys.index(place)] = sm
        else:
            self.keys.append(place)
            self.maps.append(sm)

    def start_at(
        self,
        place: Hashable,
        x: float,
        y: float,
        theta: float,
        sigma_xy_m: float = 0.1,
        sigma_theta_rad: float = math.radians(5.0),
        odom: Pose | None = None,
    ) -> None:
        """A Gaussian prior about a known pose in ``place`` (the dock, the far side of a
        doorway); ``odom`` is the odometry at that pose (else the next update's)."""
        k = self._index(place)
        n = self.n_track
        self.x = x + self.rng.normal(0.0, sigma_xy_m, n)
        self.y = y + self.rng.normal(0.0, sigma_xy_m, n)
        self.th = wrap(theta + self.rng.normal(0.0, sigma_theta_rad, n))
        self.m = np.full(n, k, dtype=np.int64)
        self.logw = np.zeros(n)
        self._odom = odom
        self._fresh_global = False

    def start_global(self, places: Sequence[Hashable] | None = None) -> None:
        """A uniform prior over every standing cell of the maps (or of ``places``) and every
        heading: the robot was woken up somewhere unknown."""
        idx = [self._index(p) for p in places] if places is not None else range(len(self.maps))
        cells = []
        for k in idx:
            sm = self.maps[k]
            rr, cc = np.nonzero(sm.standing())
            cells.append((k, rr, cc))
        total = sum(len(rr) for _, rr, _ in cells)
        if total == 0:
            raise LocaliseError("the maps have no free space a robot fits in")
        area = total * self.maps[0].grid.resolution_m ** 2
        n = int(min(self.n_global, max(self.n_track, GLOBAL_PER_M2 * area)))
        pick = self.rng.integers(0, total, n)
        xs, ys, ms = np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)
        start = 0
        for k, rr, cc in cells:
            sel = (pick >= start) & (pick < start + len(rr))
            j = pick[sel] - start
            g = self.maps[k].grid
            res = g.resolution_m
            xs[sel] = g.origin[0] + (cc[j] + self.rng.random(len(j))) * res
            ys[sel] = g.origin[1] + (rr[j] + self.rng.random(len(j))) * res
            ms[sel] = k
            start += len(rr)
        self.x, self.y, self.m = xs, ys, ms
        self.th = self.rng.uniform(-math.pi, math.pi, n)
        self.logw = np.zeros(n)
        self._odom = None
        self._fresh_global = True

    def _index(self, place: Hashable) -> int:
        try:
            return self.keys.index(place)
        except ValueError:
            raise LocaliseError(f"no map of place {place!r}") from None

    @property
    def started(self) -> bool:
        return len(self.x) > 0

    def rebase(self, odom: Pose) -> None:
        """The odometry's frame moved without the robot moving (a ``CorrectedRobot.correct``
        after an estimate): take ``odom`` as the current reading, with no motion."""
        self._odom = odom

    # --- motion ---------------------------------------------------------------------------
    def predict(self, odom: Pose, turned_rad: float = 0.0) -> None:
        """Move the particles by the odometry's change since the last call (or the start);
        ``turned_rad`` is turning the change does not show (a full-turn scan: 2 pi)."""
        if not self.started:
            raise LocaliseError("start the localiser first (start_at or start_global)")
        last, self._odom = self._odom, odom
        if last is None:
            return
        dx, dy = odom.x - last.x, odom.y - last.y
        trans = math.hypot(dx, dy)
        rot1 = float(wrap(np.array(math.atan2(dy, dx) - last.theta))) if trans > 1e-4 else 0.0
        rot2 = float(wrap(np.array(odom.theta - last.theta - rot1)))
        turned = abs(rot1) + abs(rot2) + abs(turned_rad)
        if trans < 1e-6 and turned < 1e-6:
            return
        n = len(self.x)
        rng = self.rng
        sd_rot = ALPHA_ROT_ROT * turned + ALPHA_ROT_TRANS * trans + FLOOR_THETA_RAD
        sd_trans = ALPHA_TRANS_TRANS * trans + ALPHA_TRANS_ROT * turned + FLOOR_XY_M
        r1 = rot1 + rng.normal(0.0, sd_rot / math.sqrt(2), n)
        t = trans + rng.normal(0.0, sd_trans, n)
        r2 = rot2 + rng.normal(0.0, sd_rot / math.sqrt(2), n)
        heading = self.th + r1
        self.x = self.x + t * np.cos(heading) + rng.normal(0.0, FLOOR_XY_M, n)
        self.y = self.y + t * np.sin(heading) + rng.normal(0.0, FLOOR_XY_M, n)
        self.th = wrap(heading + r2)

    # --- sensing --------------------------------------------------------------------------
    def _log_likelihood(self, rel: tuple[np.ndarray, ...]) -> np.ndarray:
        """The tempered log-likelihood of the scan for each particle."""
        return self.pose_log_likelihood(rel, self.x, self.y, self.th, self.m)

    def pose_log_likelihood(
        self,
        rel: tuple[np.ndarray, ...],
        x: np.ndarray,
        y: np.ndarray,
        th: np.ndarray,
        m: np.ndarray,
        chunk: int = 2048,
    ) -> np.ndarray:
        """The tempered log-likelihood of a scan (``rays_relative``) at poses (x, y, th) on
        maps ``m`` (indices), body prior included."""
        if len(x) > chunk:
            return np.concatenate(
                [
                    self.pose_log_likelihood(
                        rel,
                        x[k : k + chunk],
                        y[k : k + chunk],
                        th[k : k + chunk],
                        m[k : k + chunk],
                        chunk,
                    )
                    for k in range(0, len(x), chunk)
                ]
            )
        fwd, left, bear, z = rel
        out = np.empty(len(x))
        for k, sm in enumerate(self.maps):
            on = m == k
            if not on.any():
                continue
            px, py, pt = x[on][:, None], y[on][:, None], th[on][:, None]
            c, s = np.cos(pt), np.sin(pt)
            sx = px + c * fwd[None, :] - s * left[None, :]
            sy = py + s * fwd[None, :] + c * left[None, :]
            echo, axis, _ = sm.expected(sx, sy, pt + bear[None, :])
            ll = beam_log_likelihood(z[None, :], echo, axis).sum(axis=1) * BEAM_TEMPER
            out[on] = ll + self._body_log_prior(sm, x[on], y[on])
        return out

    @staticmethod
    def _body_log_prior(sm: SonarMap, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        g = sm.grid
        res = g.resolution_m
        c = np.floor((x - g.origin[0]) / res).astype(np.int64)
        r = np.floor((y - g.origin[1]) / res).astype(np.int64)
        inside = (r >= 0) & (r < g.rows) & (c >= 0) & (c < g.cols)
        rc, cc = np.clip(r, 0, g.rows - 1), np.clip(c, 0, g.cols - 1)
        # a cell's clearance is from its centre: allow a cell of slack
        blocked = ~inside | (sm.clearance_m[rc, cc] < PIONEER1_RADIUS_M - res)
        unknown = sm.unknown[rc, cc]
        return np.where(blocked, LOG_INSIDE_WALL, np.where(unknown, LOG_ON_UNKNOWN, 0.0))

    def update(
        self, rays: Sequence[ScanRay], odom: Pose, scan_turn_rad: float = 2.0 * math.pi
    ) -> Estimate:
        """Weigh the particles by a full-turn scan (``scan_full_turn``'s rays, in the odometry
        frame) taken ending at odometry ``odom``: motion update first (the scan turned
        ``scan_turn_rad``), then the beam model, then low-variance resampling when the
        weights have degenerated. Returns the estimate."""
        if not rays:
            raise LocaliseError("an empty scan")
        self.predict(odom, turned_rad=scan_turn_rad if self._odom is not None else 0.0)
        self._odom = odom
        rel = rays_relative(rays, odom)
        if self._fresh_global:
            self._anneal(rel)
            self._fresh_global = False
        else:
            self._weigh(self._log_likelihood(rel))
            if self.ess() < 0.5 * len(self.x):
                self._resample(len(self.x))
        est = self.estimate()
        if (
            len(self.x) > self.n_track
            and not est.ambiguous
            and est.confidence > 0.97
            and est.std_xy_m < TRACK_SPREAD_M
        ):
            self._resample(self.n_track)
        return est

    def _anneal(self, rel: tuple[np.ndarray, ...]) -> None:
        """The first scan of a global start, tempered in by steps (an SMC sampler, Del Moral,
        Doucet and Jasra 2006): each step raises the likelihood's exponent as far as keeps
        half the particles effective, resamples, and moves each particle by a Metropolis
        step that keeps the tempered belief, so the cloud gathers where the scan fits
        without losing one of two equally good places to a single draw."""
        n = len(self.x)
        ll = self._log_likelihood(rel)
        beta = 0.0
        for _ in range(ANNEAL_MAX_STEPS):
            if beta >= 1.0:
                break
            step = self._tempering_step(ll, 1.0 - beta, n)
            beta = min(1.0, beta + step)
            self.logw = step * ll
            self._normalise()
            idx = self._resample(n, roughen=False)
            ll = ll[idx]
            # Metropolis move at the current temperature, its jitter shrinking as it rises
            jxy = min(ANNEAL_JITTER_MAX_M, ANNEAL_JITTER_M / math.sqrt(beta))
            jth = min(ANNEAL_JITTER_MAX_RAD, ANNEAL_JITTER_RAD / math.sqrt(beta))
            for _ in range(ANNEAL_MOVES):
                nx = self.x + self.rng.normal(0.0, jxy, n)
                ny = self.y + self.rng.normal(0.0, jxy, n)
                nt = wrap(self.th + self.rng.normal(0.0, jth, n))
                nll = self.pose_log_likelihood(rel, nx, ny, nt, self.m)
                take = np.log(self.rng.random(n)) < beta * (nll - ll)
                self.x = np.where(take, nx, self.x)
                self.y = np.where(take, ny, self.y)
                self.th = np.where(take, nt, self.th)
                ll = np.where(take, nll, ll)
        # the modes found, weighed by their peaks (see ``_weigh``), from a flat start
        self.logw = np.zeros(n)
        flat = self.weights()
        for mask in self._clusters(flat):
            self.logw[mask] = peak(ll[mask]) - math.log(int(mask.sum()))
        self._normalise()
        self._resample(n)  # each mode as many particles as its weight

    @staticmethod
    def _tempering_step(ll: np.ndarray, most: float, n: int) -> float:
        """The largest rise of the exponent (up to ``most``) that keeps the effective sample
        size of the incremental weights at ANNEAL_ESS of ``n`` (bisection)."""

        def ess(d: float) -> float:
            w = np.exp(d * (ll - ll.max()))
            return float(w.sum() ** 2 / np.sum(w * w))

        if ess(most) >= ANNEAL_ESS * n:
            return most
        lo, hi = 0.0, most
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if ess(mid) >= ANNEAL_ESS * n:
                lo = mid
            else:
                hi = mid
        return max(lo, 1e-6)

    def _normalise(self) -> None:
        self.logw = self.logw - self.logw.max()

    def weights(self) -> np.ndarray:
        """Normalised particle weights."""
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    def ess(self) -> float:
        """The effective sample size."""
        w = self.weights()
        return float(1.0 / np.sum(w * w))

    def _resample(self, n: int, roughen: bool = True) -> np.ndarray:
        """Low-variance (systematic) resampling to ``n`` particles (Probabilistic Robotics
        table 4.4), then roughening."""
        w = self.weights()
        u = (self.rng.random() + np.arange(n)) / n
        idx = np.minimum(np.searchsorted(np.cumsum(w), u), len(w) - 1)
        self.x, self.y, self.th, self.m = self.x[idx], self.y[idx], self.th[idx], self.m[idx]
        self.logw = np.zeros(n)
        if roughen:
            self.x = self.x + self.rng.normal(0.0, ROUGHEN_XY_M, n)
            self.y = self.y + self.rng.normal(0.0, ROUGHEN_XY_M, n)
            self.th = wrap(self.th + self.rng.normal(0.0, ROUGHEN_THETA_RAD, n))
        return idx

    # --- the answer -----------------------------------------------------------------------
    def _clusters(self, w: np.ndarray, most: int = MAX_GROUPS) -> list[np.ndarray]:
        """Disjoint particle masks, heaviest seed first: greedy clustering about the heaviest
        remaining particle (same map, within CLUSTER_XY_M and CLUSTER_THETA_RAD), recentred
        once on the group's mean so the seed's luck does not cut it. Particles beyond
        ``most`` groups belong to none."""
        left = np.ones(len(w), dtype=bool)
        out: list[np.ndarray] = []
        while left.any() and len(out) < most:
            i = int(np.argmax(np.where(left, w, -1.0)))
            same = left & (self.m == self.m[i])
            near = same & self._near(self.x[i], self.y[i], self.th[i])
            mx, my, mt = self._mean(w, near)
            near = same & self._near(mx, my, mt)
            near[i] = True
            left &= ~near
            out.append(near)
        return out

    def _near(self, x: float, y: float, th: float) -> np.ndarray:
        return (np.hypot(self.x - x, self.y - y) < CLUSTER_XY_M) & (
            np.abs(wrap(self.th - th)) < CLUSTER_THETA_RAD
        )

    def _mean(self, w: np.ndarray, mask: np.ndarray) -> tuple[float, float, float]:
        ww = w[mask]
        tot = float(ww.sum())
        if tot <= 0:
            ww = np.ones(len(ww))
            tot = float(len(ww))
        mx = float(np.sum(ww * self.x[mask]) / tot)
        my = float(np.sum(ww * self.y[mask]) / tot)
        t = self.th[mask]
        mt = float(math.atan2(np.sum(ww * np.sin(t)), np.sum(ww * np.cos(t))))
        return mx, my, mt

    def hypotheses(self) -> list[tuple[Hypothesis, np.ndarray]]:
        """The belief's modes, heaviest first, each with the mask of its particles (those
        under MIN_HYPOTHESIS_WEIGHT are left out, but for the heaviest)."""
        w = self.weights()
        out: list[tuple[Hypothesis, np.ndarray]] = []
        for mask in self._clusters(w, MAX_HYPOTHESES):
            tot = float(w[mask].sum())
            if tot < MIN_HYPOTHESIS_WEIGHT and out:
                continue
            mx, my, mt = self._mean(w, mask)
            k = int(self.m[mask][0])
            out.append((Hypothesis(self.keys[k], mx, my, mt, tot), mask))
        out.sort(key=lambda hm: -hm[0].weight)
        return out

    def _weigh(self, ll: np.ndarray) -> None:
        """Bayes' rule in two levels. Between the belief's modes, a mode's weight is
        multiplied by the likelihood of its best-fitting particles (``peak``) (the peak, which a
        handful of particles near it finds alike for two equally good modes, where their
        mean likelihood swings with which particles each mode happened to draw); within a
        mode, each particle by its own likelihood, as plain MCL."""
        w = self.weights()
        logw = np.log(np.maximum(w, 1e-300)) + ll
        for mask in self._clusters(w):
            mass = float(w[mask].sum())
            lw = logw[mask]
            top = lw.max()
            lw = lw - (top + math.log(np.exp(lw - top).sum()))
            logw[mask] = lw + math.log(max(mass, 1e-300)) + peak(ll[mask])
        self.logw = logw
        self._normalise()

    def estimate(self) -> Estimate:
        """The best hypothesis's pose, its covariance, its share of the weight, and all the
        hypotheses."""
        if not self.started:
            raise LocaliseError("start the localiser first (start_at or start_global)")
        hyps = self.hypotheses()
        best, mask = hyps[0]
        w = self.weights()[mask]
        w = w / w.sum()
        d = np.stack(
            [self.x[mask] - best.x, self.y[mask] - best.y, wrap(self.th[mask] - best.theta)]
        )
        cov = (d * w) @ d.T
        return Estimate(
            best.x,
            best.y,
            best.theta,
            cov,
            best.weight,
            best.place,
            tuple(h for h, _ in hyps),
            self.confident,
        )

    # --- telling hypotheses apart ---------------------------------------------------------
    def expected_scan(self, place: Hashable, x: float, y: float, theta: float) -> np.ndarray:
        """What a full-turn scan would meet at a pose (24 headings x 7 sonars): the range to
        the map's first wall along each beam's axis, beyond reach as MAX_RANGE_M. The axis,
        not the echo: whether an oblique wall echoes flips with a degree of heading, and two
        hypotheses a few centimetres apart would look different where they are not."""
        sm = self.maps[self._index(place)]
        heads = theta + np.arange(24) * (2 * math.pi / 24)
        fwd = np.array([s.x_m for s in PIONEER1_SONARS])
        left = np.array([s.y_m for s in PIONEER1_SONARS])
        hd = np.array([s.heading_rad for s in PIONEER1_SONARS])
        c, s = np.cos(heads)[:, None], np.sin(heads)[:, None]
        sx = x + c * fwd - s * left
        sy = y + s * fwd + c * left
        _, axis, _ = sm.expected(sx, sy, heads[:, None] + hd)
        return np.minimum(axis, MAX_RANGE_M).ravel()

    def _path_clear(self, place: Hashable, x: float, y: float, heading: float, dist: float) -> bool:
        sm = self.maps[self._index(place)]
        g = sm.grid
        t = np.arange(0.0, dist + 1e-9, g.resolution_m / 2)
        px, py = x + t * math.cos(heading), y + t * math.sin(heading)
        c = np.floor((px - g.origin[0]) / g.resolution_m).astype(np.int64)
        r = np.floor((py - g.origin[1]) / g.resolution_m).astype(np.int64)
        if (r < 0).any() or (r >= g.rows).any() or (c < 0).any() or (c >= g.cols).any():
            return False
        # free cells only, with the body and a margin clear of the walls
        return bool((sm.free[r, c] & (sm.clearance_m[r, c] >= PIONEER1_RADIUS_M + 0.1)).all())

    def propose_move(
        self,
        estimate: Estimate | None = None,
        distances_m: Sequence[float] = (0.5, 1.0, 1.5, 2.0),
        turns: int = 8,
    ) -> Move | None:
        """The move (a turn from the robot's heading, then a straight drive) after which the
        top hypotheses' expected scans differ most (the mean over beams of the range
        differences beyond CLEAR_DIFF_M, each capped at 1 m; pairs weighted by the
        hypotheses' weights), among the moves clear in every hypothesis's map; a
        shorter move wins a near tie. None when no move is clear in all of them, or there is
        only one hypothesis."""
        est = estimate if estimate is not None else self.estimate()
        hyps = [h for h in est.hypotheses if h.weight >= 0.05][:4]
        if len(hyps) < 2:
            return None
        best: Move | None = None
        best_score = -math.inf
        for k in range(turns):
            turn = float(wrap(np.array(k * 2 * math.pi / turns)))
            for d in distances_m:
                ends = []
                for h in hyps:
                    hd = h.theta + turn
                    if not self._path_clear(h.place, h.x, h.y, hd, d):
                        break
                    ends.append((h, h.x + d * math.cos(hd), h.y + d * math.sin(hd), hd))
                else:
                    scans = [self.expected_scan(h.place, x, y, t) for h, x, y, t in ends]
                    sep = 0.0
                    tot = 0.0
                    for i in range(len(hyps)):
                        for j in range(i + 1, len(hyps)):
                            wij = hyps[i].weight * hyps[j].weight
                            diff = np.abs(scans[i] - scans[j])
                            clear = np.where(diff > CLEAR_DIFF_M, np.minimum(diff, 1.0), 0.0)
                            sep += wij * float(np.mean(clear))
                            tot += wij
                    sep /= tot
                    score = sep - MOVE_COST_PER_M * d
                    if score > best_score:
                        best_score = score
                        best = Move(turn, d, sep)
        return best


def map_of_world(world: World, resolution_m: float = 0.1) -> OccupancyGrid:
    """The place map a perfect mapper would make of ``world``: its walls rasterised onto the
    library's lattice (a cell is occupied when any world pixel in it is), the rest free."""
    from shared.accuracy import rasterize

    rows = int(math.ceil(world.height_m / resolution_m - 1e-9))
    cols = int(math.ceil(world.width_m / resolution_m - 1e-9))
    occ = rasterize(world, resolution_m, world.origin, (rows, cols))
    return OccupancyGrid(np.where(occ, OCCUPIED, FREE), resolution_m, world.origin)
