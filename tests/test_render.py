"""Rendering: map, world and acquisition pictures (sizes, colours where expected, speed)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.render import (
    FREE_RGB,
    GATEWAY_RGB,
    LEGEND_H,
    MIN_WIDTH,
    PATH_RGB,
    SERIES_RGB,
    START_RGB,
    UNKNOWN_RGB,
    WALL_RGB,
    map_image_size,
    nice_ticks,
    render_acquisition_png,
    render_map_png,
    render_world_png,
    world_to_pixel,
)
from shared.rosmap import load_world, world_doors


def load_png(path: Path) -> Image.Image:
    """Open a PNG, check its format, and read it fully (so no file stays open)."""
    with Image.open(path) as img:
        assert img.format == "PNG"
        img.load()
        return img.copy()


def room_grid() -> OccupancyGrid:
    """60 x 80 cells at 0.1 m, origin (-2, 1): a walled free room, unknown outside, asymmetric."""
    data = np.full((60, 80), UNKNOWN, dtype=np.float32)
    data[5:45, 5:70] = OCCUPIED
    data[7:43, 7:68] = FREE
    data[0:3, 0:3] = OCCUPIED  # a marker in the bottom-left corner (grid row 0 is south)
    return OccupancyGrid(data, 0.1, (-2.0, 1.0))


def pixel_of_cell(grid: OccupancyGrid, r: int, c: int, scale: int) -> tuple[int, int]:
    """Image (x, y) at the centre of cell (r, c)'s block, north up."""
    return c * scale + scale // 2, (grid.rows - 1 - r) * scale + scale // 2


def colours_near(img: Image.Image, x: float, y: float, radius: int = 3) -> set[tuple[int, ...]]:
    arr = np.asarray(img.convert("RGB"))
    xi, yi = int(round(x)), int(round(y))
    patch = arr[max(yi - radius, 0) : yi + radius + 1, max(xi - radius, 0) : xi + radius + 1]
    return {tuple(int(v) for v in p) for p in patch.reshape(-1, 3)}


def test_map_png_has_expected_size_and_class_colours(tmp_path: Path) -> None:
    grid = room_grid()
    out = render_map_png(grid, tmp_path / "m.png", scale=4)
    img = load_png(out)
    assert img.size == map_image_size(grid.rows, grid.cols, 4) == (MIN_WIDTH, 240 + LEGEND_H)
    rgb = img.convert("RGB")
    assert rgb.getpixel(pixel_of_cell(grid, 20, 30, 4)) == FREE_RGB
    assert rgb.getpixel(pixel_of_cell(grid, 5, 30, 4)) == WALL_RGB
    assert rgb.getpixel(pixel_of_cell(grid, 55, 75, 4)) == UNKNOWN_RGB
    # north up: grid row 0 (south) is drawn at the bottom of the map area
    assert rgb.getpixel((1, 240 - 2)) == WALL_RGB
    assert rgb.getpixel((1, 1)) == UNKNOWN_RGB


def test_map_png_is_at_least_min_width_and_the_legend_fits(tmp_path: Path) -> None:
    grid = OccupancyGrid.unknown(10, 10)
    out = render_map_png(
        grid,
        tmp_path / "s.png",
        path_xy=[(0.2, 0.2)],
        gateways=[(0.5, 0.5, 0.3)],
        start_xy=(0.5, 0.5),
        scale=2,
    )
    img = load_png(out).convert("RGB")
    assert img.size == (MIN_WIDTH, 20 + LEGEND_H)
    legend = np.asarray(img)[20:, :]
    # the last of the six legend items (start) is drawn, so the line fits in MIN_WIDTH
    assert np.all(legend == START_RGB, axis=2).any()
    assert np.all(legend == GATEWAY_RGB, axis=2).any()


def test_path_gateways_and_start_are_drawn_where_they_are(tmp_path: Path) -> None:
    grid = room_grid()

    @dataclass
    class Gate:
        x: float
        y: float
        width: float

    path = np.array([[0.0, 2.5], [1.0, 2.5], [1.0, 4.0], [2.5, 4.0]])
    gates = [(1.0, 1.55, 0.9, True), {"x": 4.55, "y": 3.0, "width": 0.8, "horizontal": False}]
    gates_circle = [Gate(2.0, 3.0, 0.6)]
    out = render_map_png(
        grid,
        tmp_path / "p.png",
        path_xy=path,
        gateways=gates + gates_circle,
        start_xy=(0.0, 2.5),
        scale=4,
    )
    img = load_png(out)
    mid = world_to_pixel(grid, 1.0, 3.2, 4)  # on the path's second leg
    assert PATH_RGB in colours_near(img, *mid)
    assert START_RGB in colours_near(img, *world_to_pixel(grid, 0.0, 2.5, 4))
    assert GATEWAY_RGB in colours_near(img, *world_to_pixel(grid, 1.0, 1.55, 4))
    assert GATEWAY_RGB in colours_near(img, *world_to_pixel(grid, 4.55, 3.2, 4))
    assert GATEWAY_RGB in colours_near(img, *world_to_pixel(grid, 2.3, 3.0, 4), radius=2)
    # far from everything drawn, the map is untouched
    assert colours_near(img, *world_to_pixel(grid, 3.5, 4.8, 4)) == {FREE_RGB}


def test_world_to_pixel_puts_the_origin_at_the_bottom_left(tmp_path: Path) -> None:
    grid = room_grid()
    assert world_to_pixel(grid, -2.0, 1.0, 4) == (0.0, 240.0)
    assert world_to_pixel(grid, 6.0, 7.0, 4) == pytest.approx((320.0, 0.0))


def test_empty_and_single_point_paths_are_fine(tmp_path: Path) -> None:
    grid = room_grid()
    render_map_png(grid, tmp_path / "a.png", path_xy=np.zeros((0, 2)))
    render_map_png(grid, tmp_path / "b.png", path_xy=[(0.0, 2.5)])
    assert load_png(tmp_path / "b.png").size == map_image_size(60, 80, 4)


def test_world_png_of_every_builtin_world(tmp_path: Path) -> None:
    for name in ("gateway", "office"):
        world = load_world(name)
        out = render_world_png(world, tmp_path / f"{name}.png", gateways=world_doors(name))
        img = load_png(out).convert("RGB")
        rows, cols = world.occupied.shape
        assert img.size == map_image_size(rows, cols, 2)
        assert world.default_start is not None
        start = world_to_pixel(
            OccupancyGrid(np.zeros((rows, cols)), world.resolution_m, world.origin),
            *world.default_start,
            2,
        )
        assert START_RGB in colours_near(img, *start)
        assert img.getpixel((0, 0)) == UNKNOWN_RGB  # the solid margin, grey beyond the walls
        assert WALL_RGB in colours_near(img, *start, radius=200)


def test_acquisition_png_draws_each_series(tmp_path: Path) -> None:
    series = {
        "aike trial 1": [(i, 1 - 0.8 * np.exp(-i / 5)) for i in range(17)],
        "aike trial 2": [(i, 1 - 0.8 * np.exp(-i / 4)) for i in range(16)],
        "random": [(i, 1 - 0.8 * np.exp(-i / 9)) for i in range(21)],
    }
    out = render_acquisition_png(series, tmp_path / "acq.png", title="Gateway place")
    img = load_png(out).convert("RGB")
    assert img.size == (640, 420)
    present = {tuple(int(v) for v in p) for p in np.asarray(img).reshape(-1, 3)}
    for rgb in SERIES_RGB[:3]:
        assert rgb in present
    assert SERIES_RGB[3] not in present


def test_acquisition_png_handles_edge_cases(tmp_path: Path) -> None:
    render_acquisition_png({}, tmp_path / "none.png")
    render_acquisition_png({"a": []}, tmp_path / "empty.png")
    render_acquisition_png({"a": [(3, 0.5)]}, tmp_path / "one.png", size=(300, 200))
    render_acquisition_png({"a": [(0, -0.2), (5, 1.7)]}, tmp_path / "clip.png")
    assert load_png(tmp_path / "one.png").size == (300, 200)


def test_accuracy_points_land_at_their_height(tmp_path: Path) -> None:
    out = render_acquisition_png({"flat": [(0, 0.5), (10, 0.5)]}, tmp_path / "f.png")
    arr = np.asarray(load_png(out).convert("RGB"))
    ys, _ = np.nonzero(np.all(arr == SERIES_RGB[0], axis=2))
    # plot area spans y 16 .. 420 - 44; accuracy 0.5 sits halfway (legend swatch aside)
    half = (16 + (420 - 44)) / 2
    assert np.median(ys) == pytest.approx(half, abs=3)


@given(
    lo=st.floats(-1e3, 1e3, allow_nan=False),
    span=st.floats(1e-3, 1e4, allow_nan=False),
)
def test_nice_ticks_are_round_and_cover_the_range(lo: float, span: float) -> None:
    ticks = nice_ticks(lo, lo + span)
    assert len(ticks) >= 2
    assert all(b > a for a, b in zip(ticks, ticks[1:], strict=False))
    step = ticks[1] - ticks[0]
    mantissa = step / 10 ** np.floor(np.log10(step))
    assert min(abs(mantissa - m) for m in (1, 2, 5, 10)) < 1e-6
    assert lo - 1e-8 * step <= ticks[0] < lo + step
    assert ticks[-1] + step > lo + span
