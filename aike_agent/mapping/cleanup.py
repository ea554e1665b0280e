"""Map cleanup (paper section 4.4): wall smoothing and centroid determination / re-centring.

Wall smoothing marks a cell occupied when occupied cells lie on both sides of it, along a row
or a column, within ``threshold`` cells: it fills sensor holes in walls and straightens them.
It never clears an occupied cell. Small unknown holes wholly inside free space are sensor
speckle too and become free.

The centroid is the centre of the bounding box of the place's walls (occupied cells);
re-centring shifts a map so that its centroid lies at the origin, so maps of one place taken
from different starts share a reference point.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid

SMOOTHING_CELLS = 2
SPECKLE_CELLS = 4


def _gap_fill_rows(occ: np.ndarray, threshold: int) -> np.ndarray:
    """Cells of each row lying in a run of at most ``threshold`` non-occupied cells that has
    occupied cells at both ends."""
    fill = np.zeros_like(occ)
    for k in range(1, min(threshold, occ.shape[1] - 2) + 1):  # a gap of k needs k + 2 cells
        # a run of exactly k cells between occupied cells at offsets -1 and +k
        left = occ[:, : -(k + 1)]
        right = occ[:, k + 1 :]
        inner = np.ones_like(left)
        for j in range(1, k + 1):
            inner &= ~occ[:, j : occ.shape[1] - k - 1 + j]
        hit = left & right & inner
        for j in range(1, k + 1):
            fill[:, j : occ.shape[1] - k - 1 + j] |= hit
    return fill


def smooth_walls(grid: OccupancyGrid, threshold: int = SMOOTHING_CELLS) -> OccupancyGrid:
    """Wall smoothing: fill row and column gaps of at most ``threshold`` cells between walls."""
    occ = grid.data == OCCUPIED
    fill = _gap_fill_rows(occ, threshold) | _gap_fill_rows(occ.T, threshold).T
    out = grid.copy()
    out.data[fill] = OCCUPIED
    return out


def fill_speckle(grid: OccupancyGrid, max_cells: int = SPECKLE_CELLS) -> OccupancyGrid:
    """Unknown holes of at most ``max_cells`` cells bordered only by free cells become free."""
    unknown = grid.data == UNKNOWN
    labels, n = ndimage.label(unknown)
    if n == 0:
        return grid.copy()
    sizes = ndimage.sum_labels(unknown, labels, index=np.arange(1, n + 1))
    ring_occ = ndimage.maximum(
        ndimage.binary_dilation(grid.data == OCCUPIED), labels, index=np.arange(1, n + 1)
    )
    out = grid.copy()
    touches_edge = set(
        np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    )
    for k in range(1, n + 1):
        if sizes[k - 1] <= max_cells and not ring_occ[k - 1] and k not in touches_edge:
            out.data[labels == k] = FREE
    return out


def clean_map(grid: OccupancyGrid, threshold: int = SMOOTHING_CELLS) -> OccupancyGrid:
    """The cleanup the paper applies to a finished place map."""
    return fill_speckle(smooth_walls(grid, threshold))


def centroid(grid: OccupancyGrid) -> tuple[float, float]:
    """Centre (x, y) of the bounding box of the mapped place's walls, in the grid's frame."""
    pts = np.argwhere(grid.data == OCCUPIED)
    if len(pts) == 0:
        pts = np.argwhere(grid.data != UNKNOWN)
    if len(pts) == 0:
        return grid.cell_to_world((grid.rows - 1) / 2, (grid.cols - 1) / 2)
    (r0, c0), (r1, c1) = pts.min(axis=0), pts.max(axis=0)
    x, y = grid.cell_to_world((r0 + r1) / 2, (c0 + c1) / 2)
    return float(x), float(y)


def recentre(grid: OccupancyGrid) -> OccupancyGrid:
    """The same map with its origin moved so that the centroid lies at (0, 0)."""
    cx, cy = centroid(grid)
    return OccupancyGrid(
        grid.data.copy(), grid.resolution_m, (grid.origin[0] - cx, grid.origin[1] - cy)
    )


def crop_known(grid: OccupancyGrid, margin: int = 2) -> OccupancyGrid:
    """The bounding box of the known cells plus ``margin`` cells, on the same lattice."""
    pts = np.argwhere(grid.data != UNKNOWN)
    if len(pts) == 0:
        return grid.copy()
    r0, c0 = np.maximum(pts.min(axis=0) - margin, 0)
    r1, c1 = np.minimum(pts.max(axis=0) + margin + 1, grid.data.shape)
    x0, y0 = grid.origin[0] + c0 * grid.resolution_m, grid.origin[1] + r0 * grid.resolution_m
    return OccupancyGrid(grid.data[r0:r1, c0:c1].copy(), grid.resolution_m, (x0, y0))
