"""Renderings of a stored map: ROS map_server PGM + YAML (trinary) and a PNG to look at.

Image row 0 is the *top* (highest y), so the grid's rows (row 0 at the bottom) are flipped.
"""

from __future__ import annotations

import io

import numpy as np
import yaml
from PIL import Image

from shared.errors import InvalidInput
from shared.grid import OccupancyGrid

PGM_FREE = 254
PGM_OCCUPIED = 0
PGM_UNKNOWN = 205


def _gray(grid: OccupancyGrid) -> np.ndarray:
    img = np.full(grid.data.shape, PGM_UNKNOWN, dtype=np.uint8)
    img[grid.free] = PGM_FREE
    img[grid.occupied] = PGM_OCCUPIED
    return np.ascontiguousarray(img[::-1])


def to_pgm(grid: OccupancyGrid) -> bytes:
    """Binary PGM (P5), trinary: 254 free, 0 occupied, 205 unknown."""
    header = f"P5\n# PIKE map\n{grid.cols} {grid.rows}\n255\n".encode("ascii")
    return header + _gray(grid).tobytes()


def to_yaml(grid: OccupancyGrid, image: str) -> str:
    """The map_server YAML that goes with ``image``."""
    doc = {
        "image": image,
        "mode": "trinary",
        "resolution": float(grid.resolution_m),
        "origin": [float(grid.origin[0]), float(grid.origin[1]), float(grid.yaw)],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    return yaml.safe_dump(doc, sort_keys=False)


#: Bounds of ``to_png``'s scale (pixels per cell side) and of the picture it makes.
MAX_SCALE = 16
MAX_PIXELS = 64_000_000


def to_png(grid: OccupancyGrid, scale: int = 1) -> bytes:
    """A PNG for people: walls black, free white, unknown grey, north up; each cell a
    ``scale`` x ``scale`` square (1 to ``MAX_SCALE``, at most ``MAX_PIXELS`` in all)."""
    if not 1 <= scale <= MAX_SCALE:
        raise InvalidInput(f"scale must be 1 to {MAX_SCALE}, got {scale}")
    if grid.rows * grid.cols * scale * scale > MAX_PIXELS:
        raise InvalidInput(f"a {grid.cols} x {grid.rows} map at scale {scale} would be over "
                           f"{MAX_PIXELS} pixels: ask for a smaller scale")
    img = Image.fromarray(_gray(grid))
    if scale > 1:
        img = img.resize((grid.cols * scale, grid.rows * scale), Image.Resampling.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()
