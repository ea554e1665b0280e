"""Map pictures at a requested scale: each cell a square of pixels, bounded, 422 beyond."""

from __future__ import annotations

import io

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from pike_server import render
from shared.errors import InvalidInput
from shared.grid import OccupancyGrid
from tests.server.conftest import OP, new_place, register


def _post_map(client: TestClient) -> tuple[int, OccupancyGrid]:
    a = register(client, "alpha")
    pid = new_place(client, "hall")
    f = client.post(f"/api/v1/places/{pid}/lease", headers=a.headers).json()["fencing"]
    g = OccupancyGrid.unknown(4, 6)
    g.data[0, 0] = 1.0  # bottom-left occupied
    g.data[3, 5] = 0.0  # top-right free
    r = client.post(f"/api/v1/places/{pid}/maps", json={**g.to_wire(), "fencing": f},
                    headers=a.headers)
    assert r.status_code == 201, r.text
    return pid, g


def _pixels(content: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(content)))


def test_place_png_at_scale_is_each_cell_a_square(client: TestClient) -> None:
    pid, g = _post_map(client)
    one = _pixels(client.get(f"/api/v1/places/{pid}/maps/latest.png", headers=OP).content)
    assert one.shape == (g.rows, g.cols)
    for scale in (2, 4, 16):
        r = client.get(f"/api/v1/places/{pid}/maps/latest.png?scale={scale}", headers=OP)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        big = _pixels(r.content)
        assert big.shape == (g.rows * scale, g.cols * scale)
        # the same picture, each pixel blown up to a scale x scale square
        assert np.array_equal(big, np.kron(one, np.ones((scale, scale), dtype=one.dtype)))
    assert one[-1, 0] == 0 and one[0, -1] == 254  # north up: bottom-left wall, top-right free


def test_building_png_at_scale(client: TestClient) -> None:
    _post_map(client)
    one = _pixels(client.get("/api/v1/map.png", headers=OP).content)
    four = _pixels(client.get("/api/v1/map.png?scale=4", headers=OP).content)
    assert four.shape == (one.shape[0] * 4, one.shape[1] * 4)
    assert np.array_equal(four[::4, ::4], one)


def test_scale_out_of_bounds_is_refused_with_a_reason(client: TestClient) -> None:
    pid, _ = _post_map(client)
    for path in (f"/api/v1/places/{pid}/maps/latest.png", "/api/v1/map.png"):
        for bad in ("0", "17", "-1", "2.5", "big"):
            r = client.get(f"{path}?scale={bad}", headers=OP)
            assert r.status_code == 422, (path, bad, r.text)
            body = r.json()
            assert body["code"] == "invalid" and "scale" in body["detail"]


def test_a_picture_over_the_pixel_bound_is_refused_before_drawing() -> None:
    big = OccupancyGrid.unknown(2001, 2000)  # 4 002 000 cells: 64 M pixels at scale 4
    with pytest.raises(InvalidInput, match="smaller scale"):
        render.to_png(big, 4)
