"""The built-in worlds and the unseen floor plans of tests/floorplans.py."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import ndimage

from shared.rosmap import BUILTIN_WORLDS, Door, load_world, world_doors
from shared.world import World
from tests.floorplans import KINDS, make_floorplan

ROOT = Path(__file__).resolve().parents[1]
WORLDS_DIR = ROOT / "aike_agent" / "worlds"


def free_component(
    world: World, x: float, y: float, blocked: np.ndarray | None = None
) -> np.ndarray:
    """The 4-connected free cells reachable from (x, y), optionally with ``blocked`` cells solid."""
    free = ~world.occupied
    if blocked is not None:
        free &= ~blocked
    labels, _ = ndimage.label(free)
    r, c = world.cell_of(x, y)
    assert labels[r, c] != 0, "the point is not on a free cell"
    return labels == labels[r, c]


def door_cells(world: World, door: Door, across_m: float = 0.3) -> np.ndarray:
    """A mask of the cells of a doorway's opening (its full width, ``across_m`` deep)."""
    half_w = door.width / 2 - 1e-6
    half_d = across_m / 2
    hx, hy = (half_w, half_d) if door.horizontal else (half_d, half_w)
    mask = np.zeros(world.occupied.shape, dtype=bool)
    r0, c0 = world.cell_of(door.x - hx, door.y - hy)
    r1, c1 = world.cell_of(door.x + hx, door.y + hy)
    mask[r0 : r1 + 1, c0 : c1 + 1] = True
    return mask


def free_run_m(world: World, door: Door) -> float:
    """Length of the free run through a door's centre along its opening."""
    r, c = world.cell_of(door.x, door.y)
    line = ~world.occupied[r, :] if door.horizontal else ~world.occupied[:, c]
    i = c if door.horizontal else r
    assert line[i], "the door centre is not free"
    lo, hi = i, i
    while line[lo - 1]:
        lo -= 1
    while line[hi + 1]:
        hi += 1
    return (hi - lo + 1) * world.resolution_m


# ------------------------------------------------------------------------------------------
# built-in worlds


@pytest.mark.parametrize("name", BUILTIN_WORLDS)
def test_builtin_world_has_sane_size_and_start(name: str) -> None:
    world = load_world(name)
    assert world.resolution_m == 0.05
    assert 4.0 <= world.width_m <= 20.0 and 4.0 <= world.height_m <= 20.0
    assert world.default_start is not None
    assert world.is_free(*world.default_start)
    assert world.clearance_ok(*world.default_start, 0.5)


@pytest.mark.parametrize("name", BUILTIN_WORLDS)
def test_builtin_world_is_enclosed(name: str) -> None:
    world = load_world(name)
    assert world.default_start is not None
    reach = free_component(world, *world.default_start)
    assert not (reach[0, :].any() or reach[-1, :].any() or reach[:, 0].any() or reach[:, -1].any())
    # every free cell of the world is reachable: no sealed pockets
    assert reach.sum() == (~world.occupied).sum()


@pytest.mark.parametrize("name", BUILTIN_WORLDS)
def test_builtin_doors_lie_in_wall_gaps_of_their_width(name: str) -> None:
    world = load_world(name)
    for door in world_doors(name):
        assert 0.8 - 1e-9 <= door.width <= 1.0 + 1e-9
        assert free_run_m(world, door) == pytest.approx(door.width, abs=1e-6)
        # the wall continues on both sides of the opening
        step = door.width / 2 + 0.1
        for sign in (-1, 1):
            x = door.x + sign * step if door.horizontal else door.x
            y = door.y if door.horizontal else door.y + sign * step
            assert not world.is_free(x, y), (name, door, sign)
        # and it is a passage: both faces of the wall are free
        for sign in (-1, 1):
            x = door.x if door.horizontal else door.x + sign * 0.2
            y = door.y + sign * 0.2 if door.horizontal else door.y
            assert world.is_free(x, y), (name, door, sign)


def test_builtin_yaml_lists_start_and_doors() -> None:
    for name in BUILTIN_WORLDS:
        meta = yaml.safe_load((WORLDS_DIR / f"{name}.yaml").read_text())
        assert meta["mode"] == "trinary" and meta["resolution"] == 0.05
        assert len(meta["start"]) == 2
        assert all(len(d) == 4 and isinstance(d[3], bool) for d in meta["doors"])


def test_gateway_is_a_room_with_one_doorway_to_another_space() -> None:
    world = load_world("gateway")
    doors = world_doors("gateway")
    assert len(doors) == 1 and doors[0].width == pytest.approx(0.9)
    assert world.default_start is not None
    blocked = door_cells(world, doors[0])
    room = free_component(world, *world.default_start, blocked)
    area = room.sum() * world.resolution_m**2
    assert area == pytest.approx(4.0 * 3.5, rel=0.03)
    beyond = free_component(world, *world.default_start) & ~room & ~blocked
    assert beyond.sum() * world.resolution_m**2 >= 4.0  # the space beyond the doorway


def test_l_place_is_an_l_of_the_stated_size() -> None:
    world = load_world("l-place")
    assert world_doors("l-place") == []
    free = ~world.occupied
    rows, cols = np.nonzero(free)
    res = world.resolution_m
    assert (cols.max() - cols.min() + 1) * res == pytest.approx(5.5)
    assert (rows.max() - rows.min() + 1) * res == pytest.approx(5.0)
    assert free.sum() * res**2 == pytest.approx(5.5 * 2.5 + 2.5 * 2.5, rel=0.01)


def test_complex_has_one_free_standing_obstacle_a_metre_from_walls() -> None:
    world = load_world("complex")
    labels, n = ndimage.label(world.occupied)
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    islands = [i for i in range(1, n + 1) if i not in border]
    assert len(islands) == 1
    island = labels == islands[0]
    assert island.sum() * world.resolution_m**2 == pytest.approx(0.36, rel=0.05)
    others = world.occupied & ~island
    dist_px = ndimage.distance_transform_edt(~others)
    assert (dist_px[island].min() - 1) * world.resolution_m >= 1.0 - 1e-9
    # irregular walls: the free space is far from a rectangle
    rows, cols = np.nonzero(~world.occupied)
    bbox = (np.ptp(rows) + 1) * (np.ptp(cols) + 1)
    assert (~world.occupied).sum() < 0.9 * bbox


def test_office_has_six_rooms_each_behind_one_doorway() -> None:
    world = load_world("office")
    doors = world_doors("office")
    assert 4 <= len(doors) <= 6
    assert world.default_start is not None
    blocked = np.zeros(world.occupied.shape, dtype=bool)
    for door in doors:
        blocked |= door_cells(world, door)
    labels, n = ndimage.label(~world.occupied & ~blocked)
    sizes = ndimage.sum_labels(np.ones_like(labels), labels, index=range(1, n + 1))
    areas = sorted(float(s) * world.resolution_m**2 for s in sizes)
    assert len(areas) == len(doors) + 1  # the corridor plus one room per door
    for area in areas[:-1]:
        assert 9.0 <= area <= 16.0
    corridor = free_component(world, *world.default_start, blocked)
    assert corridor.sum() * world.resolution_m**2 == pytest.approx(areas[-1])
    assert corridor.sum() * world.resolution_m**2 == pytest.approx(14.0 * 1.6, rel=0.02)


def test_wall_thickness_is_between_15_and_20_cm() -> None:
    world = load_world("gateway")
    r0, c = world.cell_of(1.0, 3.0)
    column = world.occupied[:, c]
    r = r0
    while not column[r]:
        r += 1
    thickness = 0
    while column[r + thickness]:
        thickness += 1
    assert 0.15 - 1e-9 <= thickness * world.resolution_m <= 0.2 + 1e-9


def test_make_worlds_reproduces_the_committed_files(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "make_worlds.py"), "--out", str(tmp_path)],
        check=True,
        capture_output=True,
    )
    for name in BUILTIN_WORLDS:
        for suffix in (".yaml", ".pgm"):
            fresh = (tmp_path / f"{name}{suffix}").read_bytes()
            assert fresh == (WORLDS_DIR / f"{name}{suffix}").read_bytes(), name + suffix


# ------------------------------------------------------------------------------------------
# unseen floor plans

Plan = tuple[Path, tuple[float, float], World]
PLANS = [(kind, seed) for kind in KINDS for seed in range(6)]


@pytest.fixture(scope="module")
def plans(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Plan]:
    out = tmp_path_factory.mktemp("plans")
    return {(k, s): make_floorplan(k, s, out) for k, s in PLANS}


def test_floorplans_are_deterministic(tmp_path: Path) -> None:
    a = make_floorplan("T", 3, tmp_path / "a")
    b = make_floorplan("T", 3, tmp_path / "b")
    assert a[1] == b[1]
    assert a[0].with_suffix(".pgm").read_bytes() == b[0].with_suffix(".pgm").read_bytes()


def test_floorplan_rejects_unknown_kind(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="kind"):
        make_floorplan("O", 0, tmp_path)


@pytest.mark.parametrize(("kind", "seed"), PLANS)
def test_floorplan_properties(plans: dict[tuple[str, int], Plan], kind: str, seed: int) -> None:
    yaml_path, start, truth = plans[(kind, seed)]
    meta = yaml.safe_load(Path(yaml_path).read_text())
    assert meta["resolution"] == 0.05 and meta["mode"] == "trinary"
    ox, oy = truth.origin
    assert ox != 0 and oy != 0
    assert "start" not in meta  # like a user's own file
    assert truth.default_start == start

    # the room: 3-6 m a side, the start inside it and well clear of walls and obstacles
    room = meta["room"]
    x0, y0 = min(r[0] for r in room), min(r[1] for r in room)
    x1, y1 = max(r[2] for r in room), max(r[3] for r in room)
    assert 3.0 - 1e-6 <= x1 - x0 <= 6.0 + 1e-6 and 3.0 - 1e-6 <= y1 - y0 <= 6.0 + 1e-6
    assert any(r[0] < start[0] < r[2] and r[1] < start[1] < r[3] for r in room)
    assert truth.is_free(*start) and truth.clearance_ok(*start, 0.6)

    # exactly one doorway of 0.6-1.05 m, and it is the room's only way out
    (door,) = [Door(*d) for d in meta["doors"]]
    assert 0.6 - 1e-6 <= door.width <= 1.05 + 1e-6
    assert free_run_m(truth, door) == pytest.approx(door.width, abs=1e-6)
    res = truth.resolution_m
    rr, cc = np.mgrid[0 : truth.occupied.shape[0], 0 : truth.occupied.shape[1]]
    cx = truth.origin[0] + (cc + 0.5) * res
    cy = truth.origin[1] + (rr + 0.5) * res
    in_room = np.zeros(truth.occupied.shape, dtype=bool)
    for r in room:
        in_room |= (cx > r[0]) & (cx < r[2]) & (cy > r[1]) & (cy < r[3])
    sealed = free_component(truth, start[0], start[1], door_cells(truth, door))
    assert not (sealed & ~in_room).any()
    whole = free_component(truth, start[0], start[1])
    assert (whole & ~in_room & ~door_cells(truth, door)).sum() * res**2 > 3.0  # the corridor

    # obstacles: free-standing, 0.9 m clear of walls and of each other
    assert len(meta["obstacles"]) <= 2
    labels, _ = ndimage.label(truth.occupied)
    for ob in meta["obstacles"]:
        r, c = truth.cell_of((ob[0] + ob[2]) / 2, (ob[1] + ob[3]) / 2)
        island = labels == labels[r, c]
        assert island.sum() * res**2 == pytest.approx((ob[2] - ob[0]) * (ob[3] - ob[1]), rel=0.01)
        dist_px = ndimage.distance_transform_edt(~(truth.occupied & ~island))
        assert (dist_px[island].min() - 1) * res >= 0.9 - 1e-9


def test_floorplans_cover_all_kinds_with_and_without_obstacles(
    plans: dict[tuple[str, int], Plan],
) -> None:
    counts = {len(yaml.safe_load(Path(p[0]).read_text())["obstacles"]) for p in plans.values()}
    assert counts == {0, 1, 2}
