"""Issue 9 on real floor plans: development-set places of the IPA room-segmentation maps
(``../shared/maps/ipa`` beside the checkout, or ``$AIKE_IPA_DIR``), explored as
``benchmarks/bench_realmaps.py`` explores them (strategy ``aike``, realistic noise, seed 0, the
automatic budget) and scored over the true room with the paper's metric.

Each bound is the accuracy the benchmark measured for that place and seed (docs/REALMAPS.md)
less 0.03: the simulation is seeded, so a drop below it is a change in behaviour, not luck.
Every place must be finished (no budget stop) and keep the true doorways it found. Skipped,
saying why, where the plans are absent.
"""

from __future__ import annotations

from typing import Any

import pytest

from tests.bench_module import load_benchmark

MARGIN = 0.03

#: place -> (kind the benchmark gives it, accuracy at seed 0, true doorways found at seed 0),
#: as measured with `aike` (`benchmarks/bench_realmaps.py`'s explore_place, the place and seed
#: alone) at the commit that last changed exploration; lab_f_scan#14 is not in the benchmark's
#: sample: it is the corridor the suite keeps to show where exploration stands (0.502 until
#: the way back into a place passed over poses it had stalled short of)
PLACES = {
    "lab_f_scan#14": ("corridor", 0.879, 3),
    "office_c#29": ("large room", 0.963, 1),
    "lab_f_scan#21": ("round", 0.976, 1),
    "office_c_furnitures#5": ("furnished", 0.836, 0),
}


def _bench() -> Any:
    return load_benchmark("bench_realmaps")


@pytest.fixture(scope="module")
def bench() -> Any:
    module = _bench()
    if not (module.data_dir() / "office_c.yaml").is_file():
        pytest.skip(f"the IPA plans are not at {module.data_dir()} (set AIKE_IPA_DIR)")
    return module


@pytest.mark.parametrize("name", list(PLACES))
def test_a_real_place_is_explored_to_its_end_at_the_benchmarks_accuracy(
    bench: Any, name: str
) -> None:
    kind, measured, found = PLACES[name]
    building = name.split("#")[0]
    plan = bench.load_plan(building)
    place = next(p for p in bench.places_of(plan, "dev") if p.name == name)
    assert place.kind == kind
    run = bench.explore_place(plan, place, "aike", 0)
    assert run.stop_reason == "done", f"{name}: stopped by the budget after {run.steps} steps"
    assert run.accuracy >= measured - MARGIN, (
        f"{name}: accuracy {run.accuracy:.3f} (benchmark {measured:.3f}), "
        f"coverage {run.coverage:.3f}, {run.steps} steps"
    )
    assert run.gateways.matched >= found, f"{name}: {run.gateways}"
