"""The building benchmark's pose and placement errors (``benchmarks/bench_building.py``): the
error computations given frame origins and offsets, the sampler's choice of what it samples,
and the hook that records where each place's frame lies (no fleet run, no wall clock)."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import pytest

from aike_agent.agent import FleetAgent
from aike_agent.robot.base import Pose
from aike_agent.session import Here
from tests.bench_module import load_benchmark

bb = load_benchmark("bench_building")


def test_pose_error_is_the_belief_against_the_truth_in_the_place_frame() -> None:
    # the place's frame lies at (3, 1) in the world; the robot truly stands at (4, 3)
    assert bb.pose_error((1.0, 2.0), (4.0, 3.0), (3.0, 1.0)) == pytest.approx(0.0)
    assert bb.pose_error((1.3, 2.4), (4.0, 3.0), (3.0, 1.0)) == pytest.approx(0.5)
    # the world position itself is no belief in the place's frame
    assert bb.pose_error((4.0, 3.0), (4.0, 3.0), (3.0, 1.0)) == pytest.approx(math.hypot(3, 1))


def test_frame_origins_put_the_start_place_at_the_dock() -> None:
    created = {1: ("start", (2.3, 0.9)), 2: ("aike-2-4", (7.0, -1.0))}
    assert bb.frame_origins(created, (2.0, 0.8)) == {1: (2.0, 0.8), 2: (7.0, -1.0)}


def test_placement_errors_against_true_offsets_from_the_root() -> None:
    origins = {1: (2.0, 0.8), 2: (5.0, 0.8), 3: (2.0, 3.0)}
    offsets = [{"place_id": 1, "x": 0.0, "y": 0.0}, {"place_id": 2, "x": 3.1, "y": 0.0},
               {"place_id": 3, "x": 0.0, "y": 2.2}, {"place_id": 9, "x": 1.0, "y": 1.0}]
    off = bb.placement_errors(origins, offsets, root=1)
    assert off == pytest.approx({1: 0.0, 2: 0.1, 3: 0.0})  # place 9: no truth, left out
    # another root: offsets are relative to it
    off2 = bb.placement_errors(origins, [{"place_id": 1, "x": -3.0, "y": 0.2}], root=2)
    assert off2 == pytest.approx({1: 0.2})
    assert bb.placement_errors({2: (0.0, 0.0)}, offsets, root=1) == {}


def test_error_summary() -> None:
    s = bb.error_summary([k / 100 for k in range(101)])
    assert s == pytest.approx({"median": 0.5, "p95": 0.95, "max": 1.0, "samples": 101})
    assert bb.error_summary([]) == {"median": None, "p95": None, "max": None, "samples": 0}


def _agent(name: str, here: Here | None, odom: tuple[float, float],
           home: tuple[float, float], true_xy: tuple[float, float]) -> Any:
    a = SimpleNamespace(name=name, here=here,
                        robot=SimpleNamespace(true_pose=Pose(true_xy[0], true_xy[1], 0.0)))
    a.pose_in_place = lambda: (odom[0] - home[0], odom[1] - home[1], 0.0)
    return a


def test_sampler_samples_only_agents_in_a_known_place(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bb, "_ORIGINS", {1: ("start", (9.9, 9.9)), 2: ("aike-1-3", (5.0, 0.0))})
    monkeypatch.setattr(bb, "_CREATING", {"creating"})
    agents = [
        _agent("aike-1", Here(2, (0.0, 0.0)), (1.0, 0.1), (0.0, 0.0), (6.0, 0.0)),  # 0.1 off
        _agent("aike-2", Here(1, (1.0, 1.0)), (2.0, 1.0), (1.0, 1.0), (3.0, 0.0)),  # exact
        _agent("nowhere", None, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)),
        _agent("creating", Here(1, (0.0, 0.0)), (5.0, 5.0), (0.0, 0.0), (0.0, 0.0)),
        _agent("ended", Here(1, (0.0, 0.0)), (5.0, 5.0), (0.0, 0.0), (0.0, 0.0)),
        _agent("unknown-place", Here(7, (0.0, 0.0)), (5.0, 5.0), (0.0, 0.0), (0.0, 0.0)),
    ]
    fleet = SimpleNamespace(agents=agents, starts={"aike-1": (2.0, 0.0)},
                            frame_origin=(2.0, 0.0), outcomes={"ended": "done"})
    sampler = bb._PoseSampler(fleet)  # noqa: SLF001
    sampler.sample()
    sampler.sample()
    agents[1].pose_in_place = lambda: (1.0, 0.5, 0.0)  # aike-2 moves (0.5 off); aike-1 stands
    sampler.sample()
    assert set(sampler.samples) == {"aike-1", "aike-2"}
    assert sampler.samples["aike-1"] == pytest.approx([0.1, 0.1, 0.1])
    assert sampler.samples["aike-2"] == pytest.approx([0.0, 0.0, 0.5])  # start place: the dock
    # standing still: aike-1's repeats count once
    assert sampler.distinct["aike-1"] == pytest.approx([0.1])
    assert sampler.distinct["aike-2"] == pytest.approx([0.0, 0.5])
    assert set(sampler.by_place) == {1, 2}


def test_create_place_hook_records_the_creators_true_position(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # the hook wraps the class; put the inherited method back afterwards
    monkeypatch.setattr(FleetAgent, "_create_place", FleetAgent._create_place)  # noqa: SLF001
    monkeypatch.setattr(bb, "_ORIGINS", {})
    bb._watch_creation()  # noqa: SLF001
    bb._watch_creation()  # noqa: SLF001  # once only
    ids = iter([5, 6])
    seen_creating: list[bool] = []

    def create_place(name: str) -> dict[str, int]:
        seen_creating.append("aike-2" in bb._CREATING)  # noqa: SLF001
        return {"id": next(ids)}

    fake = SimpleNamespace(name="aike-2", client=SimpleNamespace(create_place=create_place),
                           robot=SimpleNamespace(true_pose=Pose(4.5, -1.25, 1.0)))
    assert FleetAgent._create_place(fake, "aike-2-3") == 5  # type: ignore[arg-type]  # noqa: SLF001
    fake.robot.true_pose = Pose(8.0, 2.0, 0.0)
    assert FleetAgent._create_place(fake, "aike-2-4") == 6  # type: ignore[arg-type]  # noqa: SLF001
    assert bb._ORIGINS == {5: ("aike-2-3", (4.5, -1.25)), 6: ("aike-2-4", (8.0, 2.0))}  # noqa: SLF001
    assert seen_creating == [True, True] and not bb._CREATING  # noqa: SLF001


def test_report_has_the_pose_section_and_drops_the_not_measured_line() -> None:
    run = {"world": "office", "agents": 3, "seed": 0,
           "pose_error": {"median": 0.05, "p95": 0.12, "max": 0.3, "samples": 400},
           "pose_error_distinct": {"median": 0.04, "p95": 0.1, "max": 0.3, "samples": 50},
           "placement": {"max": 0.2, "worst_place": 3, "root": 1, "placed": 7, "no_truth": 0,
                         "by_place": {"1": 0.0, "3": 0.2}},
           "pose_error_by_place": {"1": {"median": 0.05, "p95": 0.12, "max": 0.3,
                                         "samples": 400}}}
    lines = "\n".join(bb._pose_section([run]))  # noqa: SLF001
    assert ("| office | 3 | 0 | 0.050 | 0.120 | 0.300 | 400 | 0.040 / 0.100, 50 | 7 (0) "
            "| 0.200, place 3 | p95 |") in lines
    assert "(root place 1) 1: 0.000, 3: 0.200; pose error p95 by place 1: 0.120 (400)" in lines


def test_dropped_gateways_are_the_unlinked_ones_reported_impassable_or_skipped() -> None:
    # an agent that gives a gateway up reports it (PIKE shows it impassable, with why); one
    # that could not tell PIKE keeps it in its own ``skipped``: both count, a linked one never
    gateways = [
        {"id": 1, "place_b": None, "impassable": True},  # reported
        {"id": 2, "place_b": None, "impassable": False},  # still to explore
        {"id": 3, "place_b": None, "impassable": False},  # skipped, PIKE not told
        {"id": 4, "place_b": 7, "impassable": False},  # crossed
        {"id": 5, "place_b": 8, "impassable": False},  # crossed after another gave it up
    ]
    assert bb.dropped_gateways(gateways, {3, 5}) == 2
    assert bb.dropped_gateways(gateways, set()) == 1
