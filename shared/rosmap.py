"""ROS map_server map files (YAML + image) for occupancy grids, and world loading.

A map is a YAML file naming an image (PGM, PNG, ...) beside it, as ROS map_server reads it::

    image: map.pgm
    mode: trinary
    resolution: 0.1          # metres per pixel
    origin: [x, y, yaw]      # world pose of the lower-left pixel
    negate: 0
    occupied_thresh: 0.65
    free_thresh: 0.196

Pixel classes follow map_server: with ``p = (255 - v) / 255`` (``v / 255`` when negated), a pixel
is occupied when ``p > occupied_thresh``, free when ``p < free_thresh`` and unknown otherwise; a
fully transparent pixel is unknown. ``mode: raw`` reads pixel values as occupancy percentages
(0 free, 100 occupied, above 100 unknown). This package writes trinary maps: 254 free, 0 occupied,
205 unknown, as binary PGM (P5).

Image rows run top-first while grid row 0 is the *bottom* row, so rows are flipped on the way in
and out.

Worlds (``load_world``) come from a built-in name (``gateway``, ``l-place``, ``complex``,
``office``, shipped in ``aike_agent/worlds``), a map_server YAML, or a bare image with a given
resolution. In a world only free pixels are free; occupied *and unknown* pixels are solid.
Built-in YAMLs carry two extra keys: ``start: [x, y]`` (the default start, world metres) and
``doors: [[x, y, width, horizontal], ...]`` (each doorway's centre and width in metres;
``horizontal`` is true when the opening runs along x, i.e. it lies in a wall running east-west).

Every problem with an input file raises :class:`MapFileError` (a :class:`~shared.world.WorldError`)
whose message is one line naming the file and the reason.
"""

from __future__ import annotations

import io
import logging
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from shared.grid import FREE, OCCUPIED, UNKNOWN, GridError, OccupancyGrid
from shared.world import World, WorldError

log = logging.getLogger(__name__)

#: Pixel values written for each class (map_server trinary convention).
PGM_FREE = 254
PGM_OCCUPIED = 0
PGM_UNKNOWN = 205

DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_FREE_THRESH = 0.196
DEFAULT_IMAGE_RESOLUTION_M = 0.05
MAX_SIDE_PX = 20000

#: The worlds shipped in ``aike_agent/worlds``.
BUILTIN_WORLDS = ("gateway", "l-place", "complex", "office")

IMAGE_SUFFIXES = (".pgm", ".pnm", ".png", ".bmp", ".gif", ".tif", ".tiff", ".jpg", ".jpeg")
YAML_SUFFIXES = (".yaml", ".yml")


class MapFileError(WorldError):
    """A map or world file that cannot be read; the message is one line for the user."""


@dataclass(frozen=True)
class Door:
    """A doorway of a built-in world: centre (metres), opening width and orientation."""

    x: float
    y: float
    width: float
    horizontal: bool

    def as_list(self) -> list[float | bool]:
        """``[x, y, width, horizontal]`` as the world YAMLs list it."""
        return [round(self.x, 6), round(self.y, 6), round(self.width, 6), self.horizontal]


# --------------------------------------------------------------------------------------------
# writing


def write_ros_map(
    grid: OccupancyGrid,
    out_dir: str | Path,
    stem: str = "map",
    extra: Mapping[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write ``grid`` as ``<stem>.yaml`` + ``<stem>.pgm`` (trinary, P5) in ``out_dir``.

    ``extra`` keys are appended to the YAML (the built-in worlds use ``start`` and ``doors``).
    Returns ``(yaml_path, pgm_path)``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    yaml_path = out / f"{stem}.yaml"
    pgm_path = out / f"{stem}.pgm"
    pgm_path.write_bytes(encode_pgm(grid_to_pixels(grid)))
    meta: dict[str, Any] = {
        "image": pgm_path.name,
        "mode": "trinary",
        "resolution": float(grid.resolution_m),
        "origin": [float(grid.origin[0]), float(grid.origin[1]), float(grid.yaw)],
        "negate": 0,
        "occupied_thresh": DEFAULT_OCCUPIED_THRESH,
        "free_thresh": DEFAULT_FREE_THRESH,
    }
    if extra:
        for key, value in extra.items():
            if key in meta:
                raise ValueError(f"extra key {key!r} would overwrite a map_server key")
            meta[key] = value
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
    return yaml_path, pgm_path


def grid_to_pixels(grid: OccupancyGrid) -> np.ndarray:
    """The grid as trinary uint8 pixels, top row first (254 free, 0 occupied, 205 unknown)."""
    data = grid.data
    px = np.full(data.shape, PGM_UNKNOWN, dtype=np.uint8)
    px[data == FREE] = PGM_FREE
    px[data == OCCUPIED] = PGM_OCCUPIED
    return np.ascontiguousarray(np.flipud(px))


def encode_pgm(pixels: np.ndarray) -> bytes:
    """Binary PGM (P5, maxval 255) bytes for a 2-D uint8 array, top row first."""
    if pixels.ndim != 2 or pixels.dtype != np.uint8:
        raise ValueError("PGM pixels must be a 2-D uint8 array")
    rows, cols = pixels.shape
    header = f"P5\n# CREATOR: pike-aike shared.rosmap\n{cols} {rows}\n255\n".encode("ascii")
    return header + pixels.tobytes()


# --------------------------------------------------------------------------------------------
# reading images


def _parse_pgm(data: bytes, name: str) -> np.ndarray:
    """Decode a P2 (ASCII) or P5 (binary) PGM into float pixel values 0..255, top row first."""
    tokens: list[bytes] = []
    pos = 0
    n = len(data)
    # header: magic, width, height, maxval, with '#' comments anywhere between tokens
    while len(tokens) < 4:
        while pos < n and data[pos : pos + 1].isspace():
            pos += 1
        if pos < n and data[pos : pos + 1] == b"#":
            while pos < n and data[pos : pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        if pos >= n:
            raise MapFileError(f"{name}: truncated PGM header")
        start = pos
        while pos < n and not data[pos : pos + 1].isspace() and data[pos : pos + 1] != b"#":
            pos += 1
        tokens.append(data[start:pos])
    magic = tokens[0]
    try:
        cols, rows, maxval = (int(t) for t in tokens[1:4])
    except ValueError:
        raise MapFileError(f"{name}: malformed PGM header") from None
    if cols <= 0 or rows <= 0:
        raise MapFileError(f"{name}: PGM size {cols}x{rows} is empty")
    _check_size(cols, rows, name)
    if not 0 < maxval < 65536:
        raise MapFileError(f"{name}: PGM maxval {maxval} is out of range 1..65535")
    count = rows * cols
    if magic == b"P5":
        pos += 1  # exactly one whitespace byte ends the header
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        need = count * dtype.itemsize
        if n - pos < need:
            raise MapFileError(f"{name}: PGM data is truncated ({n - pos} of {need} bytes)")
        values = np.frombuffer(data, dtype=dtype, count=count, offset=pos).astype(np.float64)
    else:
        # Netpbm allows comments only in the header; be lenient and strip them from the body too.
        body = b"\n".join(line.split(b"#", 1)[0] for line in data[pos:].splitlines())
        try:
            values = np.array(body.split(), dtype=np.float64)
        except ValueError:
            raise MapFileError(f"{name}: PGM data holds a non-numeric value") from None
        if values.size < count:
            raise MapFileError(f"{name}: PGM data is truncated ({values.size} of {count} values)")
        values = values[:count]
    if (values > maxval).any():
        raise MapFileError(f"{name}: PGM holds values above its maxval {maxval}")
    return values.reshape(rows, cols) * (255.0 / maxval)


def _check_size(cols: int, rows: int, name: str) -> None:
    if cols > MAX_SIDE_PX or rows > MAX_SIDE_PX:
        raise MapFileError(
            f"{name}: image of {cols}x{rows} pixels is too large (at most {MAX_SIDE_PX} a side)"
        )


def decode_image(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode image bytes into (grey 0..255 float array, alpha 0..255 or None), top row first.

    Grey is the mean of the colour channels, as map_server averages them.
    """
    if not data:
        raise MapFileError(f"{name}: file is empty")
    if data[:2] in (b"P2", b"P5"):
        return _parse_pgm(data, name), None
    try:
        with warnings.catch_warnings():
            # we apply our own size limit below, before decoding any pixel
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
            _check_size(img.size[0], img.size[1], name)
            img.load()
    except MapFileError:
        raise
    except (UnidentifiedImageError, Image.DecompressionBombError):
        raise MapFileError(f"{name}: not an image this program can read") from None
    except (OSError, ValueError, SyntaxError) as exc:
        raise MapFileError(f"{name}: image is damaged ({_one_line(exc)})") from None
    if img.size[0] == 0 or img.size[1] == 0:
        raise MapFileError(f"{name}: image has no pixels")
    return _image_to_grey(img)


def _image_to_grey(img: Image.Image) -> tuple[np.ndarray, np.ndarray | None]:
    mode = img.mode
    if mode == "P" or mode == "PA":
        img = img.convert("RGBA")
    elif mode in ("1", "L", "LA", "RGB", "RGBA"):
        pass
    elif mode.startswith("I;16") or mode == "I":
        arr = np.asarray(img, dtype=np.float64)
        top = 65535.0 if arr.max(initial=0) > 255 or mode.startswith("I;16") else 255.0
        return np.clip(arr * (255.0 / top), 0, 255), None
    elif mode == "F":
        return np.clip(np.asarray(img, dtype=np.float64), 0, 255), None
    else:
        img = img.convert("RGBA" if "A" in mode else "RGB")
    if img.mode == "1":
        img = img.convert("L")
    arr = np.asarray(img, dtype=np.float64)
    if arr.ndim == 2:
        return arr, None
    channels = arr.shape[2]
    if channels == 2:
        return arr[:, :, 0], arr[:, :, 1]
    if channels == 4:
        return arr[:, :, :3].mean(axis=2), arr[:, :, 3]
    return arr[:, :, :3].mean(axis=2), None


def classify_pixels(
    grey: np.ndarray,
    alpha: np.ndarray | None = None,
    *,
    negate: bool = False,
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH,
    free_thresh: float = DEFAULT_FREE_THRESH,
    mode: str = "trinary",
) -> np.ndarray:
    """Grid cells (0 / 0.5 / 1, float32, row 0 = bottom) from top-first pixels, as map_server does.

    ``trinary`` and ``scale`` agree here because the grid keeps no values between the classes.
    """
    value = 255.0 - grey if negate else grey
    if mode == "raw":
        p = value / 100.0
        beyond = value > 100.0
    else:
        p = (255.0 - value) / 255.0
        beyond = np.zeros(grey.shape, dtype=bool)
    cells = np.full(grey.shape, UNKNOWN, dtype=np.float32)
    cells[p > occupied_thresh] = OCCUPIED
    cells[p < free_thresh] = FREE
    cells[beyond] = UNKNOWN
    if alpha is not None:
        cells[alpha == 0] = UNKNOWN
    return np.ascontiguousarray(np.flipud(cells))


# --------------------------------------------------------------------------------------------
# reading map_server YAML


@dataclass
class _MapMeta:
    image: str
    resolution_m: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str
    raw: dict[str, Any]


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _number(meta: Mapping[str, Any], key: str, name: str, default: float | None = None) -> float:
    if key not in meta:
        if default is None:
            raise MapFileError(f"{name}: missing key '{key}'")
        return default
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MapFileError(f"{name}: '{key}' must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise MapFileError(f"{name}: '{key}' must be finite, got {value}")
    return value


def _parse_yaml(text: str, name: str) -> _MapMeta:
    if not text.strip():
        raise MapFileError(f"{name}: file is empty")
    try:
        meta = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise MapFileError(f"{name}: malformed YAML{where}") from None
    if not isinstance(meta, dict):
        raise MapFileError(f"{name}: expected a map_server YAML mapping, got {type(meta).__name__}")
    image = meta.get("image")
    if image is None:
        raise MapFileError(f"{name}: missing key 'image'")
    if not isinstance(image, str) or not image.strip():
        raise MapFileError(f"{name}: 'image' must be a file name, got {image!r}")
    resolution = _number(meta, "resolution", name)
    if resolution <= 0:
        raise MapFileError(f"{name}: 'resolution' must be positive, got {resolution}")
    origin_raw = meta.get("origin", [0.0, 0.0, 0.0])
    if (
        not isinstance(origin_raw, list | tuple)
        or len(origin_raw) not in (2, 3)
        or any(isinstance(v, bool) or not isinstance(v, int | float) for v in origin_raw)
        or not all(math.isfinite(float(v)) for v in origin_raw)
    ):
        raise MapFileError(f"{name}: 'origin' must be [x, y, yaw] of finite numbers")
    ox, oy = float(origin_raw[0]), float(origin_raw[1])
    yaw = float(origin_raw[2]) if len(origin_raw) == 3 else 0.0
    negate_raw = meta.get("negate", 0)
    if negate_raw not in (0, 1) or (not isinstance(negate_raw, bool | int)):
        raise MapFileError(f"{name}: 'negate' must be 0 or 1, got {negate_raw!r}")
    occ = _number(meta, "occupied_thresh", name, DEFAULT_OCCUPIED_THRESH)
    free = _number(meta, "free_thresh", name, DEFAULT_FREE_THRESH)
    if not 0.0 <= free <= occ <= 1.0:
        raise MapFileError(
            f"{name}: thresholds must satisfy 0 <= free_thresh <= occupied_thresh <= 1, "
            f"got {free} and {occ}"
        )
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise MapFileError(f"{name}: 'mode' must be trinary, scale or raw, got {mode!r}")
    return _MapMeta(image, resolution, (ox, oy, yaw), bool(negate_raw), occ, free, mode, meta)


def _grid_from(meta: _MapMeta, image_bytes: bytes, image_name: str, name: str) -> OccupancyGrid:
    grey, alpha = decode_image(image_bytes, image_name)
    cells = classify_pixels(
        grey,
        alpha,
        negate=meta.negate,
        occupied_thresh=meta.occupied_thresh,
        free_thresh=meta.free_thresh,
        mode=meta.mode,
    )
    try:
        return OccupancyGrid(cells, meta.resolution_m, meta.origin[:2], meta.origin[2])
    except GridError as exc:
        raise MapFileError(f"{name}: {_one_line(exc)}") from None


def _read_bytes(path: Path | Traversable, what: str) -> bytes:
    try:
        if not path.is_file():
            if isinstance(path, Path) and path.is_dir():
                raise MapFileError(f"{path}: {what} is a directory, not a file")
            raise MapFileError(f"{path}: {what} not found")
        return path.read_bytes()
    except MapFileError:
        raise
    except OSError as exc:
        reason = exc.strerror or _one_line(exc)
        raise MapFileError(f"{path}: cannot read {what} ({reason})") from None


def _read_yaml_file(path: Path | Traversable) -> tuple[_MapMeta, OccupancyGrid]:
    name = str(path)
    raw = _read_bytes(path, "map file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise MapFileError(f"{name}: not a YAML text file") from None
    meta = _parse_yaml(text, name)
    image_path: Path | Traversable
    if isinstance(path, Path):
        image_path = Path(meta.image)
        if not image_path.is_absolute():
            image_path = path.parent / image_path
    else:
        # a packaged resource (built-in worlds, possibly inside a zip): its image lies beside it
        image_path = _builtin_dir().joinpath(meta.image)
    return meta, _grid_from(meta, _read_bytes(image_path, "map image"), str(image_path), name)


def read_ros_map(yaml_path: str | Path) -> OccupancyGrid:
    """Read a map_server YAML and its image into an OccupancyGrid (raises MapFileError)."""
    return _read_yaml_file(Path(yaml_path))[1]


# --------------------------------------------------------------------------------------------
# worlds


def _builtin_dir() -> Traversable:
    return resources.files("aike_agent").joinpath("worlds")


def _builtin(name: str) -> Traversable:
    return _builtin_dir().joinpath(f"{name}.yaml")


def _check_resolution(resolution_m: float | None) -> None:
    if resolution_m is None:
        return
    try:
        value = float(resolution_m)
    except (TypeError, ValueError):
        raise MapFileError(f"resolution must be a number, got {resolution_m!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise MapFileError(f"resolution must be a positive number of metres, got {resolution_m}")


def _start_from(meta: Mapping[str, Any], name: str) -> tuple[float, float] | None:
    if "start" not in meta:
        return None
    start = meta["start"]
    if (
        not isinstance(start, list | tuple)
        or len(start) != 2
        or any(isinstance(v, bool) or not isinstance(v, int | float) for v in start)
        or not all(math.isfinite(float(v)) for v in start)
    ):
        raise MapFileError(f"{name}: 'start' must be [x, y] in metres")
    return float(start[0]), float(start[1])


def _world_from_grid(
    grid: OccupancyGrid, world_name: str, start: tuple[float, float] | None, name: str
) -> World:
    free = grid.data == FREE
    if not free.any():
        raise MapFileError(f"{name}: the map has no free cells, so there is nowhere to be")
    world = World(~free, grid.resolution_m, grid.origin, world_name, start)
    if start is not None and not world.is_free(*start):
        raise MapFileError(f"{name}: start ({start[0]:g}, {start[1]:g}) is not on a free cell")
    return world


def resolve_world(spec: str | os.PathLike[str]) -> Path | Traversable:
    """The file behind a world spec: a built-in world's YAML, or the given path."""
    if isinstance(spec, os.PathLike):
        spec = os.fspath(spec)
    if not isinstance(spec, str):
        raise MapFileError(
            f"world must be a built-in name or a file path, got {type(spec).__name__}"
        )
    if not spec.strip():
        raise MapFileError("world must be a built-in name or a file path, got an empty string")
    if spec in BUILTIN_WORLDS:
        return _builtin(spec)
    path = Path(spec).expanduser()
    if path.suffix.lower() not in YAML_SUFFIXES + IMAGE_SUFFIXES:
        if not path.exists():
            raise MapFileError(
                f"{spec}: no such world; use a built-in name ({', '.join(BUILTIN_WORLDS)}) "
                "or a .yaml, .pgm or .png file"
            )
        raise MapFileError(f"{spec}: not a world file; expected .yaml, .pgm or .png")
    return path


def load_world(spec: str | os.PathLike[str], resolution_m: float | None = None) -> World:
    """Load a world from a built-in name, a map_server YAML, or a PGM/PNG image.

    ``resolution_m`` (metres per pixel, default 0.05) applies to bare images only; a YAML carries
    its own. Occupied and unknown cells are solid. Raises MapFileError (a WorldError) with one line.
    """
    _check_resolution(resolution_m)
    if isinstance(spec, os.PathLike):
        spec = os.fspath(spec)
    try:
        source = resolve_world(spec)
        is_yaml = Path(str(source)).suffix.lower() in YAML_SUFFIXES
        world_name = Path(str(source)).stem if spec not in BUILTIN_WORLDS else spec
        if is_yaml:
            meta, grid = _read_yaml_file(source)
            start = _start_from(meta.raw, str(source))
            return _world_from_grid(grid, world_name, start, str(source))
        data = _read_bytes(source, "world image")
        grey, alpha = decode_image(data, str(source))
        cells = classify_pixels(grey, alpha)
        res = DEFAULT_IMAGE_RESOLUTION_M if resolution_m is None else float(resolution_m)
        grid = OccupancyGrid(cells, res, (0.0, 0.0))
        return _world_from_grid(grid, world_name, None, str(source))
    except MapFileError:
        raise
    except (GridError, WorldError) as exc:
        raise MapFileError(f"{spec}: {_one_line(exc)}") from None
    except (OSError, ValueError, TypeError, MemoryError) as exc:
        raise MapFileError(f"{spec}: cannot load world ({_one_line(exc)})") from None


def world_doors(spec: str | os.PathLike[str]) -> list[Door]:
    """The doorways a world's YAML lists under ``doors`` (empty for images or when absent)."""
    source = resolve_world(spec)
    if Path(str(source)).suffix.lower() not in YAML_SUFFIXES:
        return []
    raw = _read_bytes(source, "map file")
    meta = _parse_yaml(raw.decode("utf-8", errors="replace"), str(source)).raw
    doors = meta.get("doors") or []
    out: list[Door] = []
    try:
        for x, y, width, horizontal in doors:
            out.append(Door(float(x), float(y), float(width), bool(horizontal)))
    except (TypeError, ValueError):
        msg = f"{source}: 'doors' must be a list of [x, y, width, horizontal]"
        raise MapFileError(msg) from None
    return out


def room_labels(world: World, doors: list[Door]) -> np.ndarray:
    """The world's free space cut at its ``doors``: one label per room (or corridor), 0 for
    walls, on the world's own pixels (``world.cell_of``). For checking what a fleet mapped
    against the building's rooms."""
    from scipy import ndimage

    occ = world.occupied.copy()
    res = world.resolution_m
    for d in doors:
        half = d.width / 2 + res
        along = np.arange(-half, half, res / 2)
        across = np.arange(-0.2, 0.2, res / 2)
        for a in along:
            for b in across:
                x, y = (d.x + a, d.y + b) if d.horizontal else (d.x + b, d.y + a)
                r, c = world.cell_of(x, y)
                if 0 <= r < occ.shape[0] and 0 <= c < occ.shape[1]:
                    occ[r, c] = True
    labels, _ = ndimage.label(~occ)
    return labels
