"""Frontiers (Yamauchi 1998) and the paper's increasing spiral search for one (section 4.1).

A frontier cell is a known free cell with an unknown 4-neighbour. Frontiers are grouped into
8-connected clusters; clusters smaller than ``MIN_CLUSTER`` cells are sensor speckle.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy import ndimage

from shared.grid import FREE, UNKNOWN

MIN_CLUSTER = 3


def frontier_cells(data: np.ndarray, blocked: np.ndarray | None = None) -> np.ndarray:
    """Bool mask of free cells that touch an unknown cell (4-neighbourhood)."""
    free = data == FREE
    if blocked is not None:
        free &= ~blocked
    unknown = np.pad(data == UNKNOWN, 1, constant_values=True)
    touch = unknown[:-2, 1:-1] | unknown[2:, 1:-1] | unknown[1:-1, :-2] | unknown[1:-1, 2:]
    return free & touch


def frontier_clusters(mask: np.ndarray, min_cells: int = MIN_CLUSTER) -> list[np.ndarray]:
    """Clusters of frontier cells, each an (N, 2) array of (row, col), at least min_cells big."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    out = []
    for k in range(1, n + 1):
        cells = np.argwhere(labels == k)
        if len(cells) >= min_cells:
            out.append(cells)
    return out


def spiral(center: tuple[int, int], shape: tuple[int, int]) -> Iterator[tuple[int, int]]:
    """Cells in an increasing square spiral (ring by ring) around ``center``, inside ``shape``."""
    r0, c0 = center
    rows, cols = shape
    max_ring = max(r0, c0, rows - 1 - r0, cols - 1 - c0)
    if 0 <= r0 < rows and 0 <= c0 < cols:
        yield center
    for k in range(1, max_ring + 1):
        # walk the ring of Chebyshev radius k clockwise from its north-west corner
        ring = (
            [(r0 + k, c0 + j) for j in range(-k, k + 1)]
            + [(r0 + i, c0 + k) for i in range(k - 1, -k - 1, -1)]
            + [(r0 - k, c0 + j) for j in range(k - 1, -k - 1, -1)]
            + [(r0 + i, c0 - k) for i in range(-k + 1, k)]
        )
        for r, c in ring:
            if 0 <= r < rows and 0 <= c < cols:
                yield (r, c)


def spiral_search(
    mask: np.ndarray, center: tuple[int, int], accept: np.ndarray | None = None
) -> tuple[int, int] | None:
    """The first frontier cell met by the spiral from ``center`` (that ``accept`` allows)."""
    pts = np.argwhere(mask if accept is None else mask & accept)
    if len(pts) == 0:
        return None
    # the spiral visits rings in order of Chebyshev distance; within a ring, in walk order
    cheb = np.maximum(np.abs(pts[:, 0] - center[0]), np.abs(pts[:, 1] - center[1]))
    ring = int(cheb.min())
    on_ring = {tuple(p) for p in pts[cheb == ring]}
    for cell in spiral(center, mask.shape):
        if max(abs(cell[0] - center[0]), abs(cell[1] - center[1])) > ring:
            break
        if cell in on_ring:
            return (int(cell[0]), int(cell[1]))
    return None
