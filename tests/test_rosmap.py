"""ROS map_server files: round trip, threshold semantics, image formats, and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

from shared.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from shared.rosmap import (
    BUILTIN_WORLDS,
    PGM_FREE,
    PGM_OCCUPIED,
    PGM_UNKNOWN,
    MapFileError,
    decode_image,
    load_world,
    read_ros_map,
    world_doors,
    write_ros_map,
)
from shared.world import WorldError

# ------------------------------------------------------------------------------------------
# helpers


def write_yaml(path: Path, **meta: object) -> Path:
    path.write_text(yaml.safe_dump(meta))
    return path


def write_p5(path: Path, pixels: np.ndarray, maxval: int = 255) -> Path:
    rows, cols = pixels.shape
    header = f"P5\n# a comment\n{cols} {rows}\n{maxval}\n".encode()
    body = pixels.astype(">u2" if maxval > 255 else np.uint8).tobytes()
    path.write_bytes(header + body)
    return path


def write_p2(path: Path, pixels: np.ndarray, maxval: int = 255) -> Path:
    rows, cols = pixels.shape
    lines = ["P2", "# plain PGM", f"{cols} {rows}", str(maxval)]
    lines += [" ".join(str(int(v)) for v in row) for row in pixels]
    path.write_text("\n".join(lines) + "\n")
    return path


def map_yaml(tmp_path: Path, image: str, **overrides: object) -> Path:
    meta: dict[str, object] = {
        "image": image,
        "resolution": 0.05,
        "origin": [0.0, 0.0, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    meta.update(overrides)
    return write_yaml(tmp_path / "m.yaml", **meta)


def classes_of(tmp_path: Path, values: list[int], **overrides: object) -> list[float]:
    """Classify one PGM row of ``values`` through a YAML with ``overrides``."""
    write_p5(tmp_path / "row.pgm", np.array([values], dtype=np.uint8))
    grid = read_ros_map(map_yaml(tmp_path, "row.pgm", **overrides))
    return [float(v) for v in grid.data[0]]


def asymmetric_grid() -> OccupancyGrid:
    """3 rows x 4 cols: bottom-left occupied, top-right unknown, the rest free."""
    data = np.zeros((3, 4), dtype=np.float32)
    data[0, 0] = OCCUPIED
    data[2, 3] = UNKNOWN
    return OccupancyGrid(data, 0.1, (-1.25, 3.5))


# ------------------------------------------------------------------------------------------
# writing and round trip


def test_written_yaml_is_trinary_map_server(tmp_path: Path) -> None:
    yaml_path, pgm_path = write_ros_map(asymmetric_grid(), tmp_path, stem="place")
    assert yaml_path == tmp_path / "place.yaml" and pgm_path == tmp_path / "place.pgm"
    meta = yaml.safe_load(yaml_path.read_text())
    assert meta["image"] == "place.pgm"
    assert meta["mode"] == "trinary"
    assert meta["negate"] == 0
    assert meta["occupied_thresh"] == 0.65
    assert meta["free_thresh"] == 0.196
    assert meta["resolution"] == 0.1
    assert meta["origin"] == [-1.25, 3.5, 0.0]


def test_written_pgm_is_binary_p5_with_top_row_first(tmp_path: Path) -> None:
    _, pgm_path = write_ros_map(asymmetric_grid(), tmp_path)
    img = Image.open(pgm_path)
    assert pgm_path.read_bytes()[:2] == b"P5"
    assert img.size == (4, 3)
    px = np.asarray(img)
    # grid row 0 (bottom) is the image's last row; grid row 2 (top) its first
    assert px[2, 0] == PGM_OCCUPIED
    assert px[0, 3] == PGM_UNKNOWN
    assert set(np.unique(px)) == {PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN}
    assert (px == PGM_FREE).sum() == 10


def test_round_trip_preserves_cells_origin_and_flip(tmp_path: Path) -> None:
    grid = asymmetric_grid()
    yaml_path, _ = write_ros_map(grid, tmp_path)
    back = read_ros_map(yaml_path)
    np.testing.assert_array_equal(back.data, grid.data)
    assert back.data[0, 0] == OCCUPIED and back.data[2, 3] == UNKNOWN
    assert back.origin == grid.origin
    assert back.resolution_m == grid.resolution_m
    assert back.world_to_cell(-1.2, 3.55) == (0, 0)


cells = hnp.arrays(
    np.float32,
    hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=25),
    elements=st.sampled_from([FREE, UNKNOWN, OCCUPIED]),
)
finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    data=cells,
    resolution=st.floats(1e-4, 10.0),
    ox=finite,
    oy=finite,
    yaw=st.floats(-3.14, 3.14),
)
def test_round_trip_is_exact_for_any_grid(
    tmp_path_factory: pytest.TempPathFactory,
    data: np.ndarray,
    resolution: float,
    ox: float,
    oy: float,
    yaw: float,
) -> None:
    out = tmp_path_factory.mktemp("rt")
    grid = OccupancyGrid(data, resolution, (ox, oy), yaw)
    back = read_ros_map(write_ros_map(grid, out)[0])
    np.testing.assert_array_equal(back.data, grid.data)
    assert back.origin == grid.origin
    assert back.resolution_m == grid.resolution_m
    assert back.yaw == grid.yaw


def test_extra_keys_are_written_but_cannot_replace_map_server_keys(tmp_path: Path) -> None:
    yaml_path, _ = write_ros_map(asymmetric_grid(), tmp_path, extra={"start": [0.1, 0.2]})
    assert yaml.safe_load(yaml_path.read_text())["start"] == [0.1, 0.2]
    with pytest.raises(ValueError, match="overwrite"):
        write_ros_map(asymmetric_grid(), tmp_path, extra={"resolution": 1.0})


# ------------------------------------------------------------------------------------------
# map_server semantics


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (0, OCCUPIED),
        (89, OCCUPIED),  # p = 0.651 > 0.65
        (90, UNKNOWN),  # p = 0.647
        (100, UNKNOWN),
        (204, UNKNOWN),
        (205, UNKNOWN),  # p = 0.19608, just above free_thresh: the trinary unknown value
        (206, FREE),  # p = 0.19216
        (254, FREE),
        (255, FREE),
    ],
)
def test_default_thresholds(tmp_path: Path, value: int, expected: float) -> None:
    assert classes_of(tmp_path, [value]) == [expected]


def test_custom_thresholds(tmp_path: Path) -> None:
    got = classes_of(tmp_path, [127, 128, 178, 179], occupied_thresh=0.5, free_thresh=0.3)
    assert got == [OCCUPIED, UNKNOWN, UNKNOWN, FREE]


def test_negate_inverts_the_pixel_scale(tmp_path: Path) -> None:
    got = classes_of(tmp_path, [255, 205, 50, 49, 0], negate=1)
    # negated, p = v / 255: 205 -> 0.80 occupied, 50 -> 0.196 unknown, 49 -> 0.192 free
    assert got == [OCCUPIED, OCCUPIED, UNKNOWN, FREE, FREE]


def test_scale_mode_keeps_the_grid_trinary(tmp_path: Path) -> None:
    assert classes_of(tmp_path, [0, 128, 254], mode="scale") == [OCCUPIED, UNKNOWN, FREE]


def test_raw_mode_reads_percentages(tmp_path: Path) -> None:
    got = classes_of(tmp_path, [0, 100, 255, 50, 10], mode="raw")
    assert got == [FREE, OCCUPIED, UNKNOWN, UNKNOWN, FREE]


def test_missing_optional_keys_take_map_server_defaults(tmp_path: Path) -> None:
    write_p5(tmp_path / "row.pgm", np.array([[0, 205, 254]], dtype=np.uint8))
    grid = read_ros_map(write_yaml(tmp_path / "m.yaml", image="row.pgm", resolution=0.1))
    assert [float(v) for v in grid.data[0]] == [OCCUPIED, UNKNOWN, FREE]
    assert grid.origin == (0.0, 0.0)


# ------------------------------------------------------------------------------------------
# image formats

PIXELS = np.array([[0, 205, 254], [254, 254, 0]], dtype=np.uint8)
EXPECTED = np.array([[FREE, FREE, OCCUPIED], [OCCUPIED, UNKNOWN, FREE]], dtype=np.float32)


def test_p2_and_p5_read_the_same(tmp_path: Path) -> None:
    write_p5(tmp_path / "a.pgm", PIXELS)
    write_p2(tmp_path / "b.pgm", PIXELS)
    a = read_ros_map(map_yaml(tmp_path, "a.pgm"))
    np.testing.assert_array_equal(a.data, EXPECTED)
    b = read_ros_map(map_yaml(tmp_path, "b.pgm"))
    np.testing.assert_array_equal(b.data, EXPECTED)


def test_sixteen_bit_pgm_is_scaled(tmp_path: Path) -> None:
    write_p5(tmp_path / "w.pgm", PIXELS.astype(np.uint32) * 257, maxval=65535)
    np.testing.assert_array_equal(read_ros_map(map_yaml(tmp_path, "w.pgm")).data, EXPECTED)
    write_p2(tmp_path / "s.pgm", PIXELS.astype(np.uint32) // 5, maxval=51)
    np.testing.assert_array_equal(read_ros_map(map_yaml(tmp_path, "s.pgm")).data, EXPECTED)


@pytest.mark.parametrize("mode", ["L", "RGB", "P", "1"])
def test_png_images_referenced_by_yaml(tmp_path: Path, mode: str) -> None:
    img = Image.fromarray(PIXELS, "L")
    if mode == "1":  # bilevel: only black and white
        img = Image.fromarray(np.where(PIXELS == 0, 0, 255).astype(np.uint8), "L")
    img.convert(mode).save(tmp_path / "m.png")
    grid = read_ros_map(map_yaml(tmp_path, "m.png"))
    expected = EXPECTED.copy()
    if mode == "1":
        expected[expected == UNKNOWN] = FREE
    np.testing.assert_array_equal(grid.data, expected)


def test_colour_channels_are_averaged_and_transparent_pixels_unknown(tmp_path: Path) -> None:
    rgba = np.zeros((1, 3, 4), dtype=np.uint8)
    rgba[0, 0] = (0, 0, 255, 255)  # mean 85: p = 0.667, occupied (map_server averages channels)
    rgba[0, 1] = (255, 255, 255, 0)  # transparent: unknown
    rgba[0, 2] = (250, 255, 255, 255)  # free
    Image.fromarray(rgba, "RGBA").save(tmp_path / "c.png")
    grid = read_ros_map(map_yaml(tmp_path, "c.png"))
    assert [float(v) for v in grid.data[0]] == [OCCUPIED, UNKNOWN, FREE]


def test_image_path_may_be_absolute(tmp_path: Path) -> None:
    sub = tmp_path / "images"
    sub.mkdir()
    write_p5(sub / "x.pgm", PIXELS)
    grid = read_ros_map(map_yaml(tmp_path, str(sub / "x.pgm")))
    np.testing.assert_array_equal(grid.data, EXPECTED)


def test_decode_image_rejects_what_is_not_an_image() -> None:
    with pytest.raises(MapFileError, match="not an image"):
        decode_image(b"hello world", "x.png")


# ------------------------------------------------------------------------------------------
# worlds from files


def test_world_from_yaml_makes_unknown_solid(tmp_path: Path) -> None:
    write_p5(tmp_path / "a.pgm", PIXELS)
    world = load_world(str(map_yaml(tmp_path, "a.pgm", origin=[2.0, -1.0, 0.0])))
    np.testing.assert_array_equal(world.occupied, EXPECTED != FREE)
    assert world.origin == (2.0, -1.0)
    assert world.resolution_m == 0.05
    assert world.default_start is None
    assert world.name == "m"


def test_world_yaml_start_key_becomes_default_start(tmp_path: Path) -> None:
    write_p5(tmp_path / "a.pgm", PIXELS)
    world = load_world(str(map_yaml(tmp_path, "a.pgm", resolution=1.0, start=[2.5, 1.5])))
    assert world.default_start == (2.5, 1.5)


@pytest.mark.parametrize("suffix", [".pgm", ".png"])
def test_world_from_bare_image_uses_given_resolution(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"plan{suffix}"
    Image.fromarray(PIXELS, "L").save(path)
    world = load_world(str(path))
    assert world.resolution_m == 0.05 and world.origin == (0.0, 0.0)
    np.testing.assert_array_equal(world.occupied, EXPECTED != FREE)
    assert world.default_start is None
    assert load_world(str(path), resolution_m=0.1).resolution_m == 0.1


def test_builtin_names_resolve_inside_the_package() -> None:
    for name in BUILTIN_WORLDS:
        world = load_world(name)
        assert world.name == name
        assert world.default_start is not None


def test_world_doors_of_files_without_doors_is_empty(tmp_path: Path) -> None:
    write_p5(tmp_path / "a.pgm", PIXELS)
    assert world_doors(str(map_yaml(tmp_path, "a.pgm"))) == []
    assert world_doors(str(tmp_path / "a.pgm")) == []


# ------------------------------------------------------------------------------------------
# bad input: always one clear line, always WorldError


def _bad_cases(tmp: Path) -> dict[str, tuple[str, float | None, str]]:
    """name -> (spec, resolution_m, expected message fragment)."""
    write_p5(tmp / "ok.pgm", PIXELS)
    write_p5(tmp / "black.pgm", np.zeros((4, 4), dtype=np.uint8))
    cases: dict[str, tuple[str, float | None, str]] = {}

    def yaml_case(name: str, text: str, fragment: str) -> None:
        path = tmp / f"{name}.yaml"
        path.write_text(text)
        cases[name] = (str(path), None, fragment)

    def file_case(name: str, data: bytes, fragment: str, res: float | None = None) -> None:
        path = tmp / name
        path.write_bytes(data)
        cases[name] = (str(path), res, fragment)

    good = "image: ok.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n"
    cases["missing yaml"] = (str(tmp / "nope.yaml"), None, "not found")
    cases["missing pgm"] = (str(tmp / "nope.pgm"), None, "not found")
    cases["missing png"] = (str(tmp / "nope.png"), None, "not found")
    cases["unknown name"] = ("atlantis", None, "no such world")
    cases["empty spec"] = ("", None, "empty")
    cases["directory"] = (str(tmp), None, "not a world file")
    (tmp / "dir.yaml").mkdir()
    cases["directory named yaml"] = (str(tmp / "dir.yaml"), None, "directory")
    file_case("notes.txt", b"hello", "not a world file")
    file_case("empty.yaml", b"", "empty")
    file_case("blank.yaml", b"  \n\n", "empty")
    file_case("empty.pgm", b"", "empty")
    file_case("empty.png", b"", "empty")
    file_case("text.png", b"this is not a picture", "not an image")
    file_case("text.pgm", b"just words, no magic", "not an image")
    file_case("header.pgm", b"P5\n10", "truncated PGM header")
    file_case("badheader.pgm", b"P5\nten 10\n255\n", "malformed PGM header")
    file_case("short.pgm", b"P5\n10 10\n255\n" + bytes(20), "truncated")
    file_case("short2.pgm", b"P2\n3 3\n255\n1 2 3\n", "truncated")
    file_case("word.pgm", b"P2\n2 1\n255\n1 x\n", "non-numeric")
    file_case("over.pgm", b"P2\n2 1\n100\n1 200\n", "above its maxval")
    file_case("maxval.pgm", b"P5\n1 1\n0\n\x00", "maxval")
    file_case("zero.pgm", b"P5\n0 5\n255\n", "empty")
    file_case("huge.pgm", b"P5\n30000 10\n255\n" + bytes(100), "too large")
    file_case("binary.yaml", b"\xff\xfe\x00\x01", "not a YAML text")
    yaml_case("malformed", "image: [unclosed\nresolution: 0.05\n", "malformed YAML")
    yaml_case("list", "- a\n- b\n", "mapping")
    yaml_case("noimage", "resolution: 0.05\norigin: [0, 0, 0]\n", "missing key 'image'")
    yaml_case("imagetype", "image: 5\nresolution: 0.05\n", "'image' must be")
    yaml_case("imagemissing", "image: gone.pgm\nresolution: 0.05\n", "not found")
    yaml_case("imagetext", "image: list.yaml\nresolution: 0.05\n", "not an image")
    yaml_case("nores", "image: ok.pgm\norigin: [0, 0, 0]\n", "missing key 'resolution'")
    yaml_case("zerores", "image: ok.pgm\nresolution: 0\n", "positive")
    yaml_case("negres", "image: ok.pgm\nresolution: -0.05\n", "positive")
    yaml_case("nanres", "image: ok.pgm\nresolution: .nan\n", "finite")
    yaml_case("infres", "image: ok.pgm\nresolution: .inf\n", "finite")
    yaml_case("strres", "image: ok.pgm\nresolution: fine\n", "must be a number")
    yaml_case("boolres", "image: ok.pgm\nresolution: true\n", "must be a number")
    yaml_case("origin", "image: ok.pgm\nresolution: 0.05\norigin: here\n", "'origin'")
    yaml_case("origin1", "image: ok.pgm\nresolution: 0.05\norigin: [1]\n", "'origin'")
    yaml_case("negate", good + "negate: 2\n", "'negate'")
    yaml_case("thresh", good + "occupied_thresh: 0.1\nfree_thresh: 0.5\n", "thresholds")
    yaml_case("thresh2", good + "occupied_thresh: 1.5\n", "thresholds")
    yaml_case("mode", good + "mode: colourful\n", "'mode'")
    yaml_case("start", good + "start: [1]\n", "'start'")
    yaml_case("startwall", good + "start: [100.0, 100.0]\n", "not on a free cell")
    yaml_case("nofree", "image: black.pgm\nresolution: 0.05\n", "no free cells")
    cases["black image"] = (str(tmp / "black.pgm"), None, "no free cells")
    cases["zero resolution"] = (str(tmp / "ok.pgm"), 0.0, "positive")
    cases["negative resolution"] = (str(tmp / "ok.pgm"), -1.0, "positive")
    cases["nan resolution"] = (str(tmp / "ok.pgm"), float("nan"), "positive")
    cases["inf resolution"] = (str(tmp / "ok.pgm"), float("inf"), "positive")
    Image.new("L", (20001, 1), 255).save(tmp / "wide.png")
    cases["wide png"] = (str(tmp / "wide.png"), None, "too large")
    return cases


@pytest.fixture(scope="module")
def bad_cases(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[str, float | None, str]]:
    return _bad_cases(tmp_path_factory.mktemp("bad"))


def test_every_bad_input_gives_one_clear_line(
    bad_cases: dict[str, tuple[str, float | None, str]],
) -> None:
    assert len(bad_cases) >= 45
    for name, (spec, res, fragment) in bad_cases.items():
        with pytest.raises(WorldError) as info:
            load_world(spec, resolution_m=res)
        message = str(info.value)
        assert isinstance(info.value, MapFileError), name
        assert fragment.lower() in message.lower(), (name, message)
        assert "\n" not in message and message.strip() == message and len(message) < 300, name
        assert "Traceback" not in message


def test_read_ros_map_raises_map_file_error(tmp_path: Path) -> None:
    with pytest.raises(MapFileError, match="not found"):
        read_ros_map(tmp_path / "none.yaml")
    (tmp_path / "x.yaml").write_text("image: [")
    with pytest.raises(MapFileError, match="malformed YAML at line"):
        read_ros_map(tmp_path / "x.yaml")


def test_load_world_accepts_path_objects_and_rejects_other_types(tmp_path: Path) -> None:
    write_p5(tmp_path / "a.pgm", PIXELS)
    assert load_world(map_yaml(tmp_path, "a.pgm")).name == "m"
    with pytest.raises(MapFileError, match="got int"):
        load_world(5)  # type: ignore[arg-type]
