"""A simulation world: the ground-truth floor plan a simulated robot moves in.

``occupied`` is a bool array of shape ``(rows, cols)``, row 0 the bottom row, at the world's own
resolution; ``origin`` is the world pose of its lower-left cell (ROS map_server convention).
Unknown cells of a source map are solid in a world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class WorldError(ValueError):
    """A world file that cannot be read or makes no sense (one clear line for the user)."""


@dataclass
class World:
    """A ground-truth floor plan."""

    occupied: np.ndarray
    resolution_m: float
    origin: tuple[float, float] = (0.0, 0.0)
    name: str = "world"
    default_start: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and np.isfinite(self.resolution_m)):
            raise WorldError(f"resolution must be positive, got {self.resolution_m}")
        self.occupied = np.asarray(self.occupied, dtype=bool)
        if self.occupied.ndim != 2 or 0 in self.occupied.shape:
            raise WorldError(
                f"world must be a non-empty 2-D image, got shape {self.occupied.shape}"
            )

    @property
    def width_m(self) -> float:
        return self.occupied.shape[1] * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.occupied.shape[0] * self.resolution_m

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the world cell containing (x, y); may lie outside."""
        return (
            int(np.floor((y - self.origin[1]) / self.resolution_m)),
            int(np.floor((x - self.origin[0]) / self.resolution_m)),
        )

    def is_free(self, x: float, y: float) -> bool:
        """Whether (x, y) lies inside the world on a free cell."""
        r, c = self.cell_of(x, y)
        rows, cols = self.occupied.shape
        return 0 <= r < rows and 0 <= c < cols and not bool(self.occupied[r, c])

    def clearance_ok(self, x: float, y: float, radius_m: float) -> bool:
        """Whether a disc of ``radius_m`` at (x, y) touches no occupied cell and stays inside."""
        res = self.resolution_m
        r0, c0 = self.cell_of(x - radius_m, y - radius_m)
        r1, c1 = self.cell_of(x + radius_m, y + radius_m)
        rows, cols = self.occupied.shape
        if r0 < 0 or c0 < 0 or r1 >= rows or c1 >= cols:
            return False
        rr, cc = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
        # nearest point of each cell to the centre
        cx = np.clip(x, self.origin[0] + cc * res, self.origin[0] + (cc + 1) * res)
        cy = np.clip(y, self.origin[1] + rr * res, self.origin[1] + (rr + 1) * res)
        inside = (cx - x) ** 2 + (cy - y) ** 2 < radius_m**2
        return not bool((self.occupied[r0 : r1 + 1, c0 : c1 + 1] & inside).any())
