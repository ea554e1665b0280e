"""Orthogonal floor plans drawn in metres and rasterised to an occupancy grid.

Used to author the built-in worlds (``benchmarks/make_worlds.py``) and the unseen floor plans of
the tests. Free space is drawn as axis-aligned rectangles; walls of ``wall_m`` thickness grow
around all free space (a square structuring element, so corners stay square); doorways are free
rectangles cut through a wall; solid blocks (protrusions, free-standing obstacles) are painted last.
Everything that is neither free nor wall stays unknown (solid in a world).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.rosmap import Door

Rect = tuple[float, float, float, float]


@dataclass
class FloorPlan:
    """A plan of free rectangles, doorways and solid blocks (metres, x east, y north)."""

    resolution_m: float = 0.05
    wall_m: float = 0.2
    margin_m: float = 0.3
    free_rects: list[Rect] = field(default_factory=list)
    door_rects: list[Rect] = field(default_factory=list)
    solid_rects: list[Rect] = field(default_factory=list)
    doors: list[Door] = field(default_factory=list)

    def free(self, x0: float, y0: float, x1: float, y1: float) -> None:
        """Add a rectangle of free space."""
        self.free_rects.append(_ordered(x0, y0, x1, y1))

    def solid(self, x0: float, y0: float, x1: float, y1: float) -> None:
        """Add a solid block (painted over free space)."""
        self.solid_rects.append(_ordered(x0, y0, x1, y1))

    def door_h(self, x_center: float, y_wall: float, width: float) -> Door:
        """A doorway through the east-west wall whose lower face is at ``y_wall``."""
        rect = (x_center - width / 2, y_wall, x_center + width / 2, y_wall + self.wall_m)
        door = Door(x_center, y_wall + self.wall_m / 2, width, True)
        self.door_rects.append(rect)
        self.doors.append(door)
        return door

    def door_v(self, x_wall: float, y_center: float, width: float) -> Door:
        """A doorway through the north-south wall whose west face is at ``x_wall``."""
        rect = (x_wall, y_center - width / 2, x_wall + self.wall_m, y_center + width / 2)
        door = Door(x_wall + self.wall_m / 2, y_center, width, False)
        self.door_rects.append(rect)
        self.doors.append(door)
        return door

    def door_rect(self, x0: float, y0: float, x1: float, y1: float) -> Door:
        """A doorway given as the free rectangle cut through a wall; its long side opens."""
        rect = _ordered(x0, y0, x1, y1)
        dx, dy = rect[2] - rect[0], rect[3] - rect[1]
        door = Door((rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2, max(dx, dy), dx >= dy)
        self.door_rects.append(rect)
        self.doors.append(door)
        return door

    def bounds(self) -> Rect:
        """The drawn area: free space grown by the wall and the margin."""
        if not self.free_rects:
            raise ValueError("a floor plan needs at least one free rectangle")
        pad = self.wall_m + self.margin_m
        xs0, ys0, xs1, ys1 = zip(*self.free_rects, strict=True)
        return min(xs0) - pad, min(ys0) - pad, max(xs1) + pad, max(ys1) + pad

    def to_grid(self) -> OccupancyGrid:
        """Rasterise: free 0, walls and solid blocks 1, the rest 0.5 (unknown)."""
        res = self.resolution_m
        bx0, by0, bx1, by1 = self.bounds()
        ox = np.floor(bx0 / res + 1e-9) * res
        oy = np.floor(by0 / res + 1e-9) * res
        cols = int(np.ceil((bx1 - ox) / res - 1e-9))
        rows = int(np.ceil((by1 - oy) / res - 1e-9))

        def paint(mask: np.ndarray, rect: Rect) -> None:
            x0, y0, x1, y1 = rect
            c0, c1 = round((x0 - ox) / res), round((x1 - ox) / res)
            r0, r1 = round((y0 - oy) / res), round((y1 - oy) / res)
            mask[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = True

        free = np.zeros((rows, cols), dtype=bool)
        for rect in self.free_rects + self.door_rects:
            paint(free, rect)
        k = round(self.wall_m / res)
        walls = ndimage.binary_dilation(free, structure=np.ones((2 * k + 1, 2 * k + 1), bool))
        solid = np.zeros_like(free)
        for rect in self.solid_rects:
            paint(solid, rect)
        data = np.full((rows, cols), UNKNOWN, dtype=np.float32)
        data[walls] = OCCUPIED
        data[free] = FREE
        data[solid] = OCCUPIED
        return OccupancyGrid(data, res, (round(float(ox), 9), round(float(oy), 9)))


def _ordered(x0: float, y0: float, x1: float, y1: float) -> Rect:
    return min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)
