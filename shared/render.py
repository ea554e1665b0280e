"""Pictures a person reads: occupancy maps with path and gateways, and acquisition plots.

The one rendering module of the project (Pillow, no plotting library). Maps are drawn north up:
grid row 0 (the bottom row) is the image's last map row. A map picture has the size
``map_image_size(rows, cols, scale)``: ``max(cols * scale, MIN_WIDTH)`` wide; the map fills its
top-left ``cols * scale`` by ``rows * scale`` pixels and a one-line legend strip of ``LEGEND_H``
pixels lies below it.
Acquisition plots follow the paper's Figures 9, 11 and 13: map accuracy (0-1) against steps, one
line per named series.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFilter, ImageFont

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.world import World

RGB = tuple[int, int, int]

WALL_RGB: RGB = (35, 35, 40)
FREE_RGB: RGB = (255, 255, 255)
UNKNOWN_RGB: RGB = (170, 170, 170)
PATH_RGB: RGB = (31, 119, 180)
GATEWAY_RGB: RGB = (230, 120, 0)
START_RGB: RGB = (44, 160, 44)
END_RGB: RGB = (214, 39, 40)
BACKGROUND_RGB: RGB = (245, 245, 245)
TEXT_RGB: RGB = (20, 20, 20)

#: Series colours for plots (the Tableau 10 palette).
SERIES_RGB: tuple[RGB, ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)

MIN_WIDTH = 360  # room for the legend's six items on one line
LEGEND_H = 22
LEGEND_PAD = 5


@functools.cache
def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=12)
    except (OSError, TypeError, ValueError):  # no FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _text_width(draw: ImageDraw.ImageDraw, text: str) -> int:
    left, _, right, _ = draw.textbbox((0, 0), text, font=_font())
    return int(right - left)


# --------------------------------------------------------------------------------------------
# maps


def _gateway_fields(g: Any) -> tuple[float, float, float, bool | None]:
    """(x, y, width, horizontal or None) from an object, a mapping or a tuple."""
    if isinstance(g, Mapping):
        horizontal = g.get("horizontal")
        return float(g["x"]), float(g["y"]), float(g["width"]), _opt_bool(horizontal)
    if isinstance(g, Sequence) and not isinstance(g, str):
        horizontal = g[3] if len(g) > 3 else None
        return float(g[0]), float(g[1]), float(g[2]), _opt_bool(horizontal)
    return float(g.x), float(g.y), float(g.width), _opt_bool(getattr(g, "horizontal", None))


def _opt_bool(value: Any) -> bool | None:
    return None if value is None else bool(value)


def map_image_size(rows: int, cols: int, scale: int) -> tuple[int, int]:
    """(width, height) in pixels of the map picture of a ``rows`` x ``cols`` grid at ``scale``."""
    return max(cols * scale, MIN_WIDTH), rows * scale + LEGEND_H


def grid_rgb(grid: OccupancyGrid) -> np.ndarray:
    """The grid as an RGB uint8 array, north up, one pixel per cell."""
    lut = np.array([FREE_RGB, UNKNOWN_RGB, WALL_RGB], dtype=np.uint8)
    idx = np.rint(np.asarray(grid.data) * 2).astype(np.intp)
    return lut[np.flipud(idx)]


def world_to_pixel(grid: OccupancyGrid, x: float, y: float, scale: int) -> tuple[float, float]:
    """Image coordinates (px, py) of world point (x, y) on a map picture of ``grid``."""
    px = (x - grid.origin[0]) / grid.resolution_m * scale
    py = (grid.rows - (y - grid.origin[1]) / grid.resolution_m) * scale
    return px, py


def render_map_png(
    grid: OccupancyGrid,
    out_path: str | Path,
    path_xy: np.ndarray | Sequence[Sequence[float]] | None = None,
    gateways: Iterable[Any] = (),
    start_xy: Sequence[float] | None = None,
    scale: int = 4,
) -> Path:
    """Draw ``grid`` (walls dark, free white, unknown grey) with path, gateways, start; save PNG.

    ``path_xy`` is (N, 2) world metres in the grid's frame; each gateway has x, y, width (metres)
    and optionally ``horizontal`` (True: the opening runs along x); without it a circle is drawn.
    """
    scale = max(1, int(scale))
    rows, cols = grid.rows, grid.cols
    labels = ["wall", "free"]
    if (grid.data == UNKNOWN).any():
        labels.append("unknown")
    path = None if path_xy is None else np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    gates = [_gateway_fields(g) for g in gateways]
    if path is not None and len(path):
        labels.append("path")
    if gates:
        labels.append("gateway")
    if start_xy is not None:
        labels.append("start")
    width, height = map_image_size(rows, cols, scale)

    img = Image.new("RGB", (width, height), BACKGROUND_RGB)
    cells = Image.fromarray(grid_rgb(grid), "RGB")
    if scale > 1:
        cells = cells.resize((cols * scale, rows * scale), Image.Resampling.NEAREST)
    img.paste(cells, (0, 0))
    draw = ImageDraw.Draw(img)

    def to_px(x: float, y: float) -> tuple[float, float]:
        return world_to_pixel(grid, x, y, scale)

    px_per_m = scale / grid.resolution_m
    line_w = max(1, scale // 2)
    if path is not None and len(path):
        pts = [to_px(float(x), float(y)) for x, y in path]
        if len(pts) > 1:
            draw.line(pts, fill=PATH_RGB, width=line_w, joint="curve")
        dot = max(2, scale // 2 + 1)
        for px, py in pts:
            draw.ellipse((px - dot / 2, py - dot / 2, px + dot / 2, py + dot / 2), fill=PATH_RGB)
        ex, ey = pts[-1]
        r = max(3, scale)
        draw.rectangle((ex - r, ey - r, ex + r, ey + r), outline=END_RGB, width=max(1, line_w))
    for gx, gy, gw, horizontal in gates:
        cx, cy = to_px(gx, gy)
        half = gw / 2 * px_per_m
        tick = max(3, scale)
        if horizontal is None:
            draw.ellipse(
                (cx - half, cy - half, cx + half, cy + half),
                outline=GATEWAY_RGB,
                width=max(2, line_w),
            )
        elif horizontal:
            draw.line((cx - half, cy, cx + half, cy), fill=GATEWAY_RGB, width=max(2, line_w + 1))
            for ex in (cx - half, cx + half):
                draw.line((ex, cy - tick, ex, cy + tick), fill=GATEWAY_RGB, width=max(1, line_w))
        else:
            draw.line((cx, cy - half, cx, cy + half), fill=GATEWAY_RGB, width=max(2, line_w + 1))
            for ey in (cy - half, cy + half):
                draw.line((cx - tick, ey, cx + tick, ey), fill=GATEWAY_RGB, width=max(1, line_w))
    if start_xy is not None:
        sx, sy = to_px(float(start_xy[0]), float(start_xy[1]))
        r = max(3, scale)
        draw.ellipse((sx - r, sy - r, sx + r, sy + r), fill=START_RGB, outline=TEXT_RGB)

    _draw_legend(draw, labels, top=rows * scale)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out, format="PNG")
    return out


_LEGEND_STYLE: dict[str, tuple[str, RGB]] = {
    "wall": ("box", WALL_RGB),
    "free": ("box", FREE_RGB),
    "unknown": ("box", UNKNOWN_RGB),
    "path": ("line", PATH_RGB),
    "gateway": ("line", GATEWAY_RGB),
    "start": ("dot", START_RGB),
}


def _draw_legend(draw: ImageDraw.ImageDraw, labels: list[str], top: int) -> None:
    """One line of swatches and labels below the map (MIN_WIDTH leaves room for all six)."""
    x, y = LEGEND_PAD, top + (LEGEND_H - 12) // 2
    font = _font()
    for label in labels:
        kind, rgb = _LEGEND_STYLE[label]
        box = (x, y + 1, x + 10, y + 11)
        if kind == "box":
            draw.rectangle(box, fill=rgb, outline=TEXT_RGB)
        elif kind == "line":
            draw.line((x, y + 6, x + 10, y + 6), fill=rgb, width=3)
        else:
            draw.ellipse(box, fill=rgb, outline=TEXT_RGB)
        draw.text((x + 14, y - 1), label, fill=TEXT_RGB, font=font)
        x += 14 + _text_width(draw, label) + 10


def world_grid(world: World, wall_m: float = 0.25) -> OccupancyGrid:
    """A world as a grid for pictures: free cells free, walls occupied, and the solid margin
    around the building (solid cells farther than ``wall_m`` from free space that reach the
    picture's edge) unknown, so that the walls stand out."""
    from scipy import ndimage  # only world pictures need it; keeps `aike explore` start-up quick

    free = ~world.occupied
    k = max(1, int(np.ceil(wall_m / world.resolution_m)))
    mask = Image.fromarray(free.astype(np.uint8) * 255, "L")
    near = np.asarray(mask.filter(ImageFilter.MaxFilter(2 * k + 1))) > 0
    labels, _ = ndimage.label(world.occupied & ~near)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, edge[edge > 0])
    data = np.full(free.shape, OCCUPIED, dtype=np.float32)
    data[outside] = UNKNOWN
    data[free] = FREE
    return OccupancyGrid(data, world.resolution_m, world.origin)


def render_world_png(
    world: World, out_path: str | Path, gateways: Iterable[Any] = (), scale: int = 2
) -> Path:
    """Draw a world (walls dark, free white, solid margin grey), its start and doors, as PNG."""
    return render_map_png(
        world_grid(world), out_path, gateways=gateways, start_xy=world.default_start, scale=scale
    )


# --------------------------------------------------------------------------------------------
# acquisition plots


def nice_ticks(lo: float, hi: float, target: int = 6) -> list[float]:
    """Round tick values (1, 2 or 5 times a power of ten apart) covering [lo, hi]."""
    if not hi > lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(1, target)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= raw)
    first = np.ceil(lo / step - 1e-9) * step
    ticks = []
    value = first
    while value <= hi + 1e-9 * step:
        ticks.append(round(float(value), 10) + 0.0)  # + 0.0 turns -0.0 into 0.0
        value += step
    return ticks


def _fmt(value: float) -> str:
    return f"{value:g}" if abs(value) < 1e6 else f"{value:.2e}"


def render_acquisition_png(
    series: Mapping[str, Sequence[tuple[float, float]]],
    out_path: str | Path,
    title: str = "",
    size: tuple[int, int] = (640, 420),
) -> Path:
    """Plot accuracy (0-1) against steps, one line per named series, like Figures 9/11/13."""
    width, height = size
    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    font = _font()
    left, right, top, bottom = 58, 18, 34 if title else 16, 44
    x0, y0, x1, y1 = left, top, width - right, height - bottom  # plot area

    pts = {name: np.asarray(list(s), dtype=np.float64).reshape(-1, 2) for name, s in series.items()}
    max_step = max((float(p[:, 0].max()) for p in pts.values() if len(p)), default=1.0)
    min_step = min((float(p[:, 0].min()) for p in pts.values() if len(p)), default=0.0)
    xlo = min(0.0, min_step)
    xticks = nice_ticks(xlo, max(max_step, xlo + 1.0))
    xhi = max(xticks[-1], max_step)

    def to_px(step: float, acc: float) -> tuple[float, float]:
        fx = (step - xlo) / (xhi - xlo)
        fy = (min(max(acc, 0.0), 1.0) - 0.0) / 1.0
        return x0 + fx * (x1 - x0), y1 - fy * (y1 - y0)

    grid_rgb_ = (225, 225, 225)
    for i in range(11):
        acc = i / 10
        _, py = to_px(xlo, acc)
        draw.line((x0, py, x1, py), fill=grid_rgb_ if i % 2 == 0 else (242, 242, 242))
        if i % 2 == 0:
            label = f"{acc:.1f}"
            draw.line((x0 - 4, py, x0, py), fill=TEXT_RGB)
            draw.text((x0 - 8 - _text_width(draw, label), py - 6), label, fill=TEXT_RGB, font=font)
    for tick in xticks:
        px, _ = to_px(tick, 0.0)
        draw.line((px, y0, px, y1), fill=grid_rgb_)
        draw.line((px, y1, px, y1 + 4), fill=TEXT_RGB)
        label = _fmt(tick)
        draw.text((px - _text_width(draw, label) / 2, y1 + 6), label, fill=TEXT_RGB, font=font)
    draw.rectangle((x0, y0, x1, y1), outline=TEXT_RGB)

    xlabel = "steps"
    draw.text(
        ((x0 + x1) / 2 - _text_width(draw, xlabel) / 2, y1 + 22), xlabel, fill=TEXT_RGB, font=font
    )
    ylabel = "accuracy"
    lw = _text_width(draw, ylabel) + 4
    label_img = Image.new("RGB", (lw, 14), (255, 255, 255))
    ImageDraw.Draw(label_img).text((2, 1), ylabel, fill=TEXT_RGB, font=font)
    label_img = label_img.rotate(90, expand=True)
    img.paste(label_img, (6, int((y0 + y1) / 2 - lw / 2)))
    if title:
        draw.text((width / 2 - _text_width(draw, title) / 2, 10), title, fill=TEXT_RGB, font=font)

    for i, (_name, p) in enumerate(pts.items()):
        rgb = SERIES_RGB[i % len(SERIES_RGB)]
        if not len(p):
            continue
        order = np.argsort(p[:, 0], kind="stable")
        line = [to_px(float(s), float(a)) for s, a in p[order]]
        if len(line) > 1:
            draw.line(line, fill=rgb, width=2, joint="curve")
        if len(line) <= 60:
            for px, py in line:
                draw.ellipse((px - 2.5, py - 2.5, px + 2.5, py + 2.5), fill=rgb)

    names = list(pts)
    if names:
        row_h = 15
        box_w = max(_text_width(draw, n) for n in names) + 34
        box_h = row_h * len(names) + 8
        bx1, by1 = x1 - 8, y1 - 8
        bx0, by0 = bx1 - box_w, by1 - box_h
        draw.rectangle((bx0, by0, bx1, by1), fill=(255, 255, 255), outline=(150, 150, 150))
        for i, name in enumerate(names):
            rgb = SERIES_RGB[i % len(SERIES_RGB)]
            ly = by0 + 4 + i * row_h + 7
            draw.line((bx0 + 6, ly, bx0 + 24, ly), fill=rgb, width=2)
            draw.text((bx0 + 28, ly - 6), name, fill=TEXT_RGB, font=font)

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out, format="PNG")
    return out
