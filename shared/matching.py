"""Place recognition (paper 2.3, navigation mode): where does a partial map lie in a place map?

Both maps are trinary grids at the same resolution, axis-aligned (the paper's orthogonal
walls, robots that start facing north). The partial map is tried at every translation, and in
the four quarter turns, over the place map; the score counts the partial map's known cells
that agree with the place (occupied on occupied, free on free) minus those that contradict it,
over the partial map's known cells. Correlations use FFTs, so a whole place costs milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, signal

from shared.grid import FREE, OCCUPIED, OccupancyGrid


@dataclass(frozen=True)
class Match:
    """The partial map's pose in the place map's frame and how well it fits (-1..1)."""

    dx: float  # add to a partial-map point to get the place-map point (after the rotation)
    dy: float
    quarter_turns: int  # counter-clockwise quarter turns applied to the partial map first
    score: float


#: ``match``'s prior near an estimate: score per metre (L1) away from it.
PRIOR_PER_M = 0.2


def planes(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A trinary grid's occupied and free cells as 0/1 planes (what the scores correlate)."""
    return (data == OCCUPIED).astype(np.float64), (data == FREE).astype(np.float64)


def match(
    partial: OccupancyGrid,
    place: OccupancyGrid,
    rotations: bool = True,
    near: tuple[float, float] | None = None,
    window_m: float = 0.5,
    prior_per_m: float = PRIOR_PER_M,
    free_at: tuple[float, float] | None = None,
) -> Match:
    """The best placement of ``partial`` in ``place`` (both on lattices of one resolution);
    with ``near``, only offsets within ``window_m`` of it (tracking a known pose), each
    costing ``prior_per_m`` of score per metre (L1) away from it. With ``free_at`` (a point
    of the partial map's frame: where the robot stands), only placements that put that point
    on or beside the place's free space (the robot is not inside a wall, nor out where the
    place was never seen); quarter turns are then not tried."""
    if abs(partial.resolution_m - place.resolution_m) > 1e-9:
        raise ValueError("maps must share a resolution")
    if free_at is not None:
        rotations = False
    res = place.resolution_m
    p_occ, p_free = planes(place.data)
    best = Match(0.0, 0.0, 0, -np.inf)
    for k in range(4 if rotations else 1):
        data = np.rot90(partial.data, k)
        q_occ, q_free = planes(data)
        n_known = q_occ.sum() + q_free.sum()
        if n_known == 0:
            continue
        # agreement - disagreement for each offset where the partial map lies over the place
        agree = signal.correlate(p_occ, q_occ, mode="full", method="fft")
        agree += signal.correlate(p_free, q_free, mode="full", method="fft")
        clash = signal.correlate(p_occ, q_free, mode="full", method="fft")
        clash += signal.correlate(p_free, q_occ, mode="full", method="fft")
        score = (agree - 2.0 * clash) / n_known
        h, w = data.shape
        # partial's rotated frame: its lower-left corner lies at the rotated origin
        ox, oy = rotated_origin(partial, k)
        if near is not None:
            # full-mode index (i, j) puts partial cell (0, 0) on place cell (i - h + 1, j - w + 1)
            dys = place.origin[1] + (np.arange(score.shape[0]) - h + 1) * res - oy
            dxs = place.origin[0] + (np.arange(score.shape[1]) - w + 1) * res - ox
            far = (np.abs(dys - near[1])[:, None] > window_m) | (
                np.abs(dxs - near[0])[None, :] > window_m
            )
            # an ambiguous fit (along a corridor, say) keeps the prior: distance costs score
            dist = np.hypot(dys - near[1], 0)[:, None] + np.abs(dxs - near[0])[None, :]
            score = np.where(far, -np.inf, score - prior_per_m * dist)
        if free_at is not None:
            score = np.where(_lands_free(partial, place, free_at, score.shape), score, -np.inf)
        if not np.isfinite(score).any():
            continue
        i, j = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[i, j] > best.score:
            r0, c0 = i - h + 1, j - w + 1
            px, py = place.origin[0] + c0 * res, place.origin[1] + r0 * res
            best = Match(float(px - ox), float(py - oy), k, float(score[i, j]))
    return best


#: How near the place's free space ``free_at`` must land (cells).
FREE_AT_CELLS = 3


def _lands_free(
    partial: OccupancyGrid, place: OccupancyGrid, point: tuple[float, float], shape: tuple[int, ...]
) -> np.ndarray:
    """For each full-mode correlation offset: whether ``point`` of the partial map lands
    within ``FREE_AT_CELLS`` of a free cell of the place."""
    res = place.resolution_m
    h, w = partial.data.shape
    pr = int(np.floor((point[1] - partial.origin[1]) / res))
    pc = int(np.floor((point[0] - partial.origin[0]) / res))
    near_free = ndimage.binary_dilation(place.data == FREE, iterations=FREE_AT_CELLS)
    near_free &= place.data != OCCUPIED
    rows = np.arange(shape[0]) - h + 1 + pr
    cols = np.arange(shape[1]) - w + 1 + pc
    ok_r = (rows >= 0) & (rows < place.rows)
    ok_c = (cols >= 0) & (cols < place.cols)
    out = np.zeros(shape, dtype=bool)
    sub = near_free[np.clip(rows, 0, place.rows - 1)][:, np.clip(cols, 0, place.cols - 1)]
    out[:] = sub & ok_r[:, None] & ok_c[None, :]
    return out


def rotated_origin(g: OccupancyGrid, k: int) -> tuple[float, float]:
    """Lower-left corner of ``g`` after rotating its frame by k quarter turns about (0, 0)."""
    res = g.resolution_m
    x0, y0 = g.origin
    x1, y1 = x0 + g.cols * res, y0 + g.rows * res
    corners = np.array([(x0, y0), (x1, y0), (x0, y1), (x1, y1)])
    c, s = np.round(np.cos(k * np.pi / 2)), np.round(np.sin(k * np.pi / 2))
    rot = corners @ np.array([[c, s], [-s, c]])
    return float(rot[:, 0].min()), float(rot[:, 1].min())


def transform_point(m: Match, x: float, y: float) -> tuple[float, float]:
    """A partial-map point in the place map's frame."""
    c = np.round(np.cos(m.quarter_turns * np.pi / 2))
    s = np.round(np.sin(m.quarter_turns * np.pi / 2))
    return float(c * x - s * y + m.dx), float(s * x + c * y + m.dy)
