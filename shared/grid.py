"""The occupancy grid of the paper (section 2.1): cells hold exactly 0.0, 0.5 or 1.0.

Arrays have dtype float32 and shape ``(rows, cols)``; row 0 is the *bottom* row, so cell
``(r, c)`` covers world x in ``[ox + c*res, ox + (c+1)*res)`` and y in
``[oy + r*res, oy + (r+1)*res)``, where ``(ox, oy)`` is the world pose of the lower-left cell
(ROS map_server convention). Frames: x east, y north, metres.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field

import numpy as np

FREE = 0.0
UNKNOWN = 0.5
OCCUPIED = 1.0

#: nav_msgs/OccupancyGrid cell values used on the wire.
WIRE_FREE = 0
WIRE_OCCUPIED = 100
WIRE_UNKNOWN = -1

DEFAULT_RESOLUTION_M = 0.1


class GridError(ValueError):
    """A grid that breaks the invariants (shape, values, resolution)."""


def check_cells(data: np.ndarray) -> None:
    """Raise GridError unless ``data`` is 2-D and holds only 0, 0.5 and 1."""
    if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] == 0:
        raise GridError(f"grid must be a non-empty 2-D array, got shape {data.shape}")
    bad = ~((data == FREE) | (data == UNKNOWN) | (data == OCCUPIED))
    if bad.any():
        raise GridError(f"grid holds {int(bad.sum())} cells that are not 0, 0.5 or 1")


@dataclass
class OccupancyGrid:
    """A trinary occupancy grid with its resolution and the world pose of its lower-left cell."""

    data: np.ndarray
    resolution_m: float = DEFAULT_RESOLUTION_M
    origin: tuple[float, float] = (0.0, 0.0)
    yaw: float = field(default=0.0)

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and np.isfinite(self.resolution_m)):
            raise GridError(f"resolution must be positive, got {self.resolution_m}")
        self.data = np.asarray(self.data, dtype=np.float32)
        check_cells(self.data)
        self.origin = (float(self.origin[0]), float(self.origin[1]))

    @classmethod
    def unknown(
        cls,
        rows: int,
        cols: int,
        resolution_m: float = DEFAULT_RESOLUTION_M,
        origin: tuple[float, float] = (0.0, 0.0),
    ) -> OccupancyGrid:
        """A grid of the given size with every cell unknown (0.5)."""
        return cls(np.full((rows, cols), UNKNOWN, dtype=np.float32), resolution_m, origin)

    @property
    def rows(self) -> int:
        return int(self.data.shape[0])

    @property
    def cols(self) -> int:
        return int(self.data.shape[1])

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """The (row, col) of the cell containing world point (x, y); may lie outside the grid."""
        c = int(np.floor((x - self.origin[0]) / self.resolution_m))
        r = int(np.floor((y - self.origin[1]) / self.resolution_m))
        return r, c

    def cell_to_world(self, r: float, c: float) -> tuple[float, float]:
        """The world point at the centre of cell (r, c)."""
        return (
            self.origin[0] + (c + 0.5) * self.resolution_m,
            self.origin[1] + (r + 0.5) * self.resolution_m,
        )

    def cells_to_world(self, rc: np.ndarray) -> np.ndarray:
        """Vectorised cell_to_world over an (N, 2) array of (row, col); returns (N, 2) of (x, y)."""
        rc = np.asarray(rc, dtype=np.float64)
        xy = np.empty_like(rc)
        xy[:, 0] = self.origin[0] + (rc[:, 1] + 0.5) * self.resolution_m
        xy[:, 1] = self.origin[1] + (rc[:, 0] + 0.5) * self.resolution_m
        return xy

    def in_bounds(self, r: int, c: int) -> bool:
        """Whether (r, c) is a cell of this grid."""
        return 0 <= r < self.rows and 0 <= c < self.cols

    def copy(self) -> OccupancyGrid:
        """A deep copy."""
        return OccupancyGrid(self.data.copy(), self.resolution_m, self.origin, self.yaw)

    @property
    def free(self) -> np.ndarray:
        return self.data == FREE

    @property
    def occupied(self) -> np.ndarray:
        return self.data == OCCUPIED

    @property
    def known(self) -> np.ndarray:
        return self.data != UNKNOWN

    # --- nav_msgs/OccupancyGrid wire form -------------------------------------------------
    def to_int8(self) -> np.ndarray:
        """Cells as nav_msgs int8 values: 0 free, 100 occupied, -1 unknown."""
        out = np.full(self.data.shape, WIRE_UNKNOWN, dtype=np.int8)
        out[self.data == FREE] = WIRE_FREE
        out[self.data == OCCUPIED] = WIRE_OCCUPIED
        return out

    @classmethod
    def from_int8(
        cls,
        cells: np.ndarray,
        resolution_m: float,
        origin: tuple[float, float] = (0.0, 0.0),
        yaw: float = 0.0,
    ) -> OccupancyGrid:
        """Build from nav_msgs int8 cells; any value other than 0, 100, -1 is an error."""
        cells = np.asarray(cells)
        if cells.ndim != 2:
            raise GridError(f"cells must be 2-D, got shape {cells.shape}")
        ok = (cells == WIRE_FREE) | (cells == WIRE_OCCUPIED) | (cells == WIRE_UNKNOWN)
        if not ok.all():
            raise GridError(f"{int((~ok).sum())} cells are not 0 (free), 100 or -1")
        data = np.full(cells.shape, UNKNOWN, dtype=np.float32)
        data[cells == WIRE_FREE] = FREE
        data[cells == WIRE_OCCUPIED] = OCCUPIED
        return cls(data, resolution_m, origin, yaw)

    def to_wire(self) -> dict[str, object]:
        """The JSON wire form: resolution, origin [x, y, yaw], width, height, base64 int8 data."""
        return {
            "resolution": self.resolution_m,
            "origin": [self.origin[0], self.origin[1], self.yaw],
            "width": self.cols,
            "height": self.rows,
            "data": base64.b64encode(self.to_int8().tobytes()).decode("ascii"),
        }

    @classmethod
    def from_wire(cls, msg: dict[str, object]) -> OccupancyGrid:
        """Parse the JSON wire form; raises GridError with the reason on any inconsistency."""
        try:
            width = int(msg["width"])  # type: ignore[call-overload]
            height = int(msg["height"])  # type: ignore[call-overload]
            resolution = float(msg["resolution"])  # type: ignore[arg-type]
            origin = msg.get("origin", [0.0, 0.0, 0.0])
            ox, oy, yaw = (float(v) for v in origin)  # type: ignore[attr-defined]
            raw = base64.b64decode(str(msg["data"]), validate=True)
        except (KeyError, TypeError, ValueError) as exc:
            raise GridError(f"malformed grid: {exc}") from exc
        if width <= 0 or height <= 0:
            raise GridError("width and height must be positive")
        if len(raw) != width * height:
            raise GridError(
                f"data holds {len(raw)} cells, expected width*height = {width * height}"
            )
        cells = np.frombuffer(raw, dtype=np.int8).reshape(height, width)
        return cls.from_int8(cells, resolution, (ox, oy), yaw)
