"""A simulation world: the ground-truth floor plan a simulated robot moves in.

``occupied`` is a bool array of shape ``(rows, cols)``, row 0 the bottom row, at the world's own
resolution; ``origin`` is the world pose of its lower-left cell (ROS map_server convention).
Unknown cells of a source map are solid in a world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Free space narrower than twice this (a Pioneer 1 is 0.45 m across) does not join regions.
ROBOT_FITS_M = 0.25
#: Free space this far from any wall or wider: a room's or hall's floor. A doorway up to twice
#: this wide (the paper's 1 m doorways) separates the rooms either side of it; wider openings
#: join them into one open region.
ROOM_FLOOR_M = 0.5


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

    def open_spot(self, clear_m: float = 0.6) -> tuple[float, float]:
        """A start for a robot when the world names none: in the largest open region (the
        floor ``ROOM_FLOOR_M`` from any wall, 4-connected: a doorway separates the rooms
        either side of it, so the building's largest room, hall or corridor wins, not
        whichever closet lies at the building's centre), the most central of its cells at
        least ``clear_m`` from any wall (or the clearest cell, where none is that clear).
        Where no floor is that open, the region is free space a robot fits through.

        "Most central" is the cell nearest the region's centroid, so a corridor start lies
        in the corridor, not in the middle of a hall it happens to open into."""
        from scipy import ndimage

        res = self.resolution_m
        clearance = ndimage.distance_transform_edt(~self.occupied) * res
        # the border counts as wall: a map cropped through a room does not leak out of it
        clearance[[0, -1], :] = 0.0
        clearance[:, [0, -1]] = 0.0
        roomy = clearance >= ROOM_FLOOR_M
        if not roomy.any():
            roomy = clearance >= ROBOT_FITS_M
        labels, n = ndimage.label(roomy)
        if n == 0:
            raise WorldError(f"world {self.name} has no spot a robot fits in")
        sizes = ndimage.sum_labels(roomy, labels, index=np.arange(1, n + 1))
        region = labels == 1 + int(np.argmax(sizes))
        rows, cols = np.nonzero(region & (clearance >= min(clear_m, clearance[region].max())))
        mr, mc = np.nonzero(region)
        d2 = (rows - mr.mean()) ** 2 + (cols - mc.mean()) ** 2
        k = int(np.argmin(d2))
        return (
            round(float(self.origin[0] + (cols[k] + 0.5) * res), 2),
            round(float(self.origin[1] + (rows[k] + 0.5) * res), 2),
        )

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
