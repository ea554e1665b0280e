"""``shared.merge.refine_by_matching`` takes its two scores (the best within the window, and the
estimate's own) from one set of correlations; it answers exactly what two calls of
``shared.matching.match`` give (the refinement as it was written first, kept here as the
reference), on rooms with clutter, estimates on and off the lattice, grids of other corners
and sizes, and a part that knows nothing."""

from __future__ import annotations

import random

import numpy as np
import pytest

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.matching import match
from shared.merge import REFINE_MARGIN, fuse, own_part, refine_by_matching
from tests.test_merge import RES, box_map


def _two_matches(part: OccupancyGrid, base: OccupancyGrid, est: tuple[float, float],
                 window_m: float = 0.4, margin: float = REFINE_MARGIN) -> tuple[float, float]:
    """The refinement as two ``match`` calls: the best within ``window_m`` against the score
    within half a cell of the estimate."""
    m = match(part, base, rotations=False, near=est, window_m=window_m)
    here = match(part, base, rotations=False, near=est, window_m=part.resolution_m / 2)
    return (m.dx, m.dy) if m.score - here.score > margin else est


def _cluttered(rng: random.Random, x0: float, y0: float, x1: float, y1: float,
               lattice: tuple[float, float, float, float]) -> OccupancyGrid:
    """A walled room with a few walls inside and some cells unknown."""
    g = box_map(x0, y0, x1, y1, door_x=rng.choice([None, 0.0, 0.5]), lattice=lattice)
    for _ in range(rng.randrange(0, 6)):
        g.data[rng.randrange(g.rows), rng.randrange(g.cols)] = OCCUPIED
    for _ in range(rng.randrange(0, 40)):
        g.data[rng.randrange(g.rows), rng.randrange(g.cols)] = UNKNOWN
    return g


def _cases() -> list[tuple[OccupancyGrid, OccupancyGrid, tuple[float, float]]]:
    rng = random.Random(11)
    cases = []
    for k in range(60):
        # the lattices' corners on and off multiples of a cell
        jig = rng.choice([0.0, 0.05, 0.03]) if k % 3 else 0.0
        lat = (-2.0 + jig, -2.0, 2.0 + jig, 2.5)
        room = _cluttered(rng, -1.5, -1.5, 1.5, 1.5, lat)
        hall = _cluttered(rng, -1.8, -1.7, 1.6, 1.4, (-2.5, -2.4 + jig, 2.5, 2.5))
        part = own_part(room) if k % 2 else room
        base = fuse([(hall, (0.0, 0.0))])
        # the truth is (0, 0); the estimate off by whole cells, by fractions, or far
        est = rng.choice([
            (0.0, 0.0),
            (RES * rng.randrange(-4, 5), RES * rng.randrange(-4, 5)),
            (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)),
            (rng.uniform(-6, 6), rng.uniform(-6, 6)),
        ])
        cases.append((part, base, est))
    # a hall matched against itself, believed off: the refinement moves it
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    for est in ((0.3, 0.2), (-0.2, 0.1), (0.0, 0.35), (0.05, 0.05)):
        cases.append((own_part(hall), hall, est))
    # grids one row or one column thick (no transform along that axis)
    for shape in ((1, 30), (25, 1)):
        line = OccupancyGrid(np.full(shape, FREE, dtype=np.float32), RES, (-1.2, -0.05))
        line.data[0, 0] = OCCUPIED
        cases.append((line, hall, (0.1, 0.2)))
        cases.append((own_part(hall), line, (0.0, 0.0)))
    # a part that knows nothing
    blank = OccupancyGrid(np.full((10, 12), UNKNOWN, dtype=np.float32), RES, (-0.6, -0.5))
    cases.append((blank, hall, (0.0, 0.0)))
    return cases


def test_refine_answers_what_two_matches_answer() -> None:
    refine = refine_by_matching()
    moved = kept = 0
    for part, base, est in _cases():
        want = _two_matches(part, base, est)
        got = refine(part, base, est)
        assert got == want, (est, got, want)
        assert all(type(v) is float for v in got) or got is est
        moved += got != est
        kept += got == est
    # both outcomes are exercised
    assert moved >= 4 and kept >= 4


@pytest.mark.parametrize(("window_m", "margin"), [(0.2, 0.0), (0.6, 0.1), (0.05, -1.0)])
def test_refine_with_other_windows_and_margins(window_m: float, margin: float) -> None:
    refine = refine_by_matching(window_m, margin)
    for part, base, est in _cases()[::5]:
        assert refine(part, base, est) == _two_matches(part, base, est, window_m, margin)


def test_refine_moves_exactly_past_the_two_matches_score_difference() -> None:
    # the margin at which the refinement starts to move is the difference of the two
    # matches' scores, to the last bit: the scores are the same numbers, not close ones
    hall = box_map(-3.0, -1.0, 3.0, 1.0, door_x=0.0)
    part = own_part(hall)
    for est in ((0.3, 0.2), (-0.2, 0.1), (0.0, 0.35)):
        m = match(part, hall, rotations=False, near=est, window_m=0.4)
        here = match(part, hall, rotations=False, near=est, window_m=RES / 2)
        gain = m.score - here.score
        assert gain > 0
        assert refine_by_matching(0.4, gain)(part, hall, est) == est
        below = float(np.nextafter(gain, -np.inf))
        assert refine_by_matching(0.4, below)(part, hall, est) == (m.dx, m.dy) != est


def test_refine_refuses_maps_of_two_resolutions() -> None:
    part = OccupancyGrid(np.full((4, 4), FREE, dtype=np.float32), 0.05, (0.0, 0.0))
    base = OccupancyGrid(np.full((4, 4), FREE, dtype=np.float32), RES, (0.0, 0.0))
    with pytest.raises(ValueError):
        refine_by_matching()(part, base, (0.0, 0.0))
