"""The paper's map accuracy (section 5.2) and coverage, against a ground-truth world.

The truth is rasterised on the map's own lattice (a cell is occupied when any part of it is
wall, as a sonar sees a wall's face). The baseline is the place the robot started in: its
free interior (doorways are cut where free space narrows below ``GATEWAY_MAX_M``) and the ring
of wall cells around it. Accuracy = cells whose class (free / occupied / unknown) equals the
truth's, over baseline cells, at the best-fit translation; coverage = known baseline cells.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from shared.grid import FREE, OCCUPIED, OccupancyGrid
from shared.world import World

GATEWAY_MAX_M = 1.1
EIGHT = np.ones((3, 3), dtype=bool)
#: (truth occupied cells, lattice origin, lattice shape, start cell) -> the place's free cells.
Interior = Callable[[np.ndarray, tuple[float, float], tuple[int, int], tuple[int, int]], np.ndarray]


@dataclass(frozen=True)
class Truth:
    """Ground truth on a map lattice: ``occupied`` and the ``baseline`` place mask."""

    occupied: np.ndarray
    baseline: np.ndarray


def rasterize(
    world: World, resolution_m: float, origin: tuple[float, float], shape: tuple[int, int]
) -> np.ndarray:
    """Occupied cells of ``world`` on the lattice (origin, resolution, shape): a cell is
    occupied when any world pixel that overlaps it is occupied; outside the world is wall."""
    rows, cols = shape
    wr, wc = world.occupied.shape
    wres = world.resolution_m
    eps = 1e-9

    def spans(o: float, wo: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        lo = o + np.arange(n) * resolution_m
        first = np.floor((lo - wo) / wres + eps).astype(np.int64)
        last = np.ceil((lo + resolution_m - wo) / wres - eps).astype(np.int64) - 1
        return first, last

    c0, c1 = spans(origin[0], world.origin[0], cols)
    r0, r1 = spans(origin[1], world.origin[1], rows)
    # a summed-area table answers "any occupied pixel in this rectangle" per cell
    sat = np.zeros((wr + 1, wc + 1), dtype=np.int64)
    sat[1:, 1:] = world.occupied.astype(np.int64).cumsum(0).cumsum(1)
    cr0, cr1 = np.clip(r0, 0, wr), np.clip(r1 + 1, 0, wr)
    cc0, cc1 = np.clip(c0, 0, wc), np.clip(c1 + 1, 0, wc)
    total = (
        sat[cr1[:, None], cc1[None, :]]
        - sat[cr0[:, None], cc1[None, :]]
        - sat[cr1[:, None], cc0[None, :]]
        + sat[cr0[:, None], cc0[None, :]]
    )
    outside_r = (r0 < 0) | (r1 >= wr)
    outside_c = (c0 < 0) | (c1 >= wc)
    return (total > 0) | outside_r[:, None] | outside_c[None, :]


def place_mask(occupied: np.ndarray, start_rc: tuple[int, int], resolution_m: float) -> np.ndarray:
    """The free interior of the place containing ``start_rc``: free space is cut where it
    narrows below GATEWAY_MAX_M (an opening then dilation restricted to free cells)."""
    free = ~occupied
    clearance = ndimage.distance_transform_edt(free) * resolution_m
    core = clearance > GATEWAY_MAX_M / 2
    labels, n = ndimage.label(core, structure=EIGHT)
    r, c = start_rc
    if n == 0:
        lab = 0
    elif labels[r, c]:
        lab = int(labels[r, c])
    else:  # the start is near a wall: take the nearest core component
        dist, (ir, ic) = ndimage.distance_transform_edt(~core, return_indices=True)
        lab = int(labels[ir[r, c], ic[r, c]])
    if lab == 0:
        region = np.zeros_like(free)
        region[r, c] = True
    else:
        region = labels == lab
    near = (
        ndimage.distance_transform_edt(~region) * resolution_m <= GATEWAY_MAX_M / 2 + resolution_m
    )
    interior = near & free
    lab2, _ = ndimage.label(interior)
    keep = lab2 == lab2[r, c] if lab2[r, c] else interior
    return keep


class Scorer:
    """Scores maps on one fixed lattice (robot frame, origin at the start) against a world.

    The truth and the baseline are computed once; ``score`` then costs a few array ops, so a
    run can record its accuracy after every step."""

    def __init__(
        self,
        world: World,
        resolution_m: float,
        origin: tuple[float, float],
        shape: tuple[int, int],
        start_world: tuple[float, float],
        search: int = 2,
        building: bool = False,
        interior: Interior | None = None,
    ) -> None:
        """``interior``, when given, says which free cells are the place instead of the start's
        place (or, with ``building``, every place connected to the start): it is called with the
        truth's occupied cells, the padded lattice's origin and shape, and the start's cell."""
        self.resolution_m = resolution_m
        self.origin = origin
        self.shape = shape
        self.search = search
        res = resolution_m
        pad = search
        world_origin = (
            origin[0] + start_world[0] - pad * res,
            origin[1] + start_world[1] - pad * res,
        )
        big = (shape[0] + 2 * pad, shape[1] + 2 * pad)
        occ = rasterize(world, res, world_origin, big)
        sr = int(np.floor((start_world[1] - world_origin[1]) / res))
        sc = int(np.floor((start_world[0] - world_origin[0]) / res))
        if not (0 <= sr < big[0] and 0 <= sc < big[1]):
            raise ValueError("the start lies outside the scoring lattice")
        if interior is not None:
            inside = interior(occ, world_origin, big, (sr, sc))
        elif building:  # every free cell connected to the start: all places together
            labels, _ = ndimage.label(~occ)
            inside = labels == labels[sr, sc]
        else:
            inside = place_mask(occ, (sr, sc), res)
        ring = occ & ndimage.binary_dilation(inside, structure=EIGHT)
        base = inside | ring
        rr, cc = np.nonzero(base)
        # work on the baseline's bounding box only
        self._r0, self._r1 = int(rr.min()), int(rr.max()) + 1
        self._c0, self._c1 = int(cc.min()), int(cc.max()) + 1
        box = (slice(self._r0, self._r1), slice(self._c0, self._c1))
        self.baseline = base[box]
        self.truth_cls = np.where(occ[box], OCCUPIED, FREE).astype(np.float32)
        self.n_base = int(self.baseline.sum())
        self.truth = Truth(occ, base)

    def _window(self, data: np.ndarray, dr: int, dc: int) -> np.ndarray:
        """The map cells that fall on the baseline box when the map is shifted by (dr, dc)."""
        pad = self.search
        out = np.full(self.baseline.shape, 0.5, dtype=np.float32)
        # box cell (i, j) <- map cell (r0 + i - pad - dr, c0 + j - pad - dc)
        mr0 = self._r0 - pad - dr
        mc0 = self._c0 - pad - dc
        h, w = self.baseline.shape
        r_lo, c_lo = max(0, -mr0), max(0, -mc0)
        r_hi = min(h, data.shape[0] - mr0)
        c_hi = min(w, data.shape[1] - mc0)
        if r_hi > r_lo and c_hi > c_lo:
            out[r_lo:r_hi, c_lo:c_hi] = data[mr0 + r_lo : mr0 + r_hi, mc0 + c_lo : mc0 + c_hi]
        return out

    def score(self, data: np.ndarray, shift: tuple[int, int] = (0, 0)) -> tuple[float, float]:
        """(accuracy, coverage) of lattice-aligned cells ``data`` shifted by ``shift`` cells."""
        cls = self._window(data, *shift)
        match = (cls == self.truth_cls) & self.baseline
        known = (cls != 0.5) & self.baseline
        return float(match.sum()) / self.n_base, float(known.sum()) / self.n_base

    def best_shift(self, data: np.ndarray) -> tuple[int, int]:
        """The translation (rows, cols) within ``search`` that maximises accuracy."""
        best, arg = -1.0, (0, 0)
        for dr in range(-self.search, self.search + 1):
            for dc in range(-self.search, self.search + 1):
                acc = self.score(data, (dr, dc))[0]
                if acc > best + 1e-12:
                    best, arg = acc, (dr, dc)
        return arg


def accuracy(
    grid: OccupancyGrid,
    world: World,
    start_world: tuple[float, float],
    search: int = 2,
    building: bool = False,
) -> tuple[float, float]:
    """(accuracy, coverage) of ``grid`` (robot frame, origin at the start) against ``world``,
    at the best translation within ``search`` cells; ``building`` scores against every place
    connected to the start (a merged building map) instead of the start's place."""
    margin = int(np.ceil(max(world.width_m, world.height_m) / grid.resolution_m))
    origin = (
        grid.origin[0] - margin * grid.resolution_m,
        grid.origin[1] - margin * grid.resolution_m,
    )
    shape = (grid.rows + 2 * margin, grid.cols + 2 * margin)
    scorer = Scorer(world, grid.resolution_m, origin, shape, start_world, search, building)
    data = np.full(shape, 0.5, dtype=np.float32)
    data[margin : margin + grid.rows, margin : margin + grid.cols] = grid.data
    return scorer.score(data, scorer.best_shift(data))
