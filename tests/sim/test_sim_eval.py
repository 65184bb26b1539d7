"""Evaluation figures: the Wilson interval, and split ranges that really are disjoint."""

from __future__ import annotations

import pytest
from gendp_sim.evaluate import rate_row, wilson_interval
from gendp_sim.objects import (
    MUG_HANDLE_SHAPES,
    MUG_RANGES,
    PENCIL_RANGES,
    SHARPENER_RANGES,
    TREE_RANGES,
)
from gendp_sim.tasks import make_task


@pytest.mark.parametrize(
    ("k", "n", "lo", "hi"), [(16, 20, 0.584, 0.919), (14, 20, 0.481, 0.855), (0, 1, 0.0, 0.793)]
)
def test_wilson_interval_matches_known_values(k: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-3)
    row = rate_row([True] * k + [False] * (n - k))
    assert row["n"] == n and row["successes"] == k and row["ci95"] == list(got)


def test_wilson_interval_edges() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(100, 100)
    assert hi == pytest.approx(1.0) and 0.96 < lo < 0.97  # 100/100 still leaves room below


DISJOINT = {
    "pencil": (PENCIL_RANGES, ("length", "radius", "tip_length")),
    "sharpener": (SHARPENER_RANGES, ("outer_half", "height", "hole_half")),
    "mug": (MUG_RANGES, ("radius",)),
    "tree": (TREE_RANGES, ("pole_height", "branch_height", "branch_tilt")),
}


@pytest.mark.parametrize("name", sorted(DISJOINT))
def test_unseen_ranges_do_not_overlap_training(name: str) -> None:
    ranges, keys = DISJOINT[name]
    for key in keys:
        (a0, a1), (b0, b1) = ranges["train"][key], ranges["test"][key]
        assert a1 < b0 or b1 < a0, f"{name}.{key}: {ranges['train'][key]} vs {ranges['test'][key]}"
    assert not set(MUG_HANDLE_SHAPES["train"]) & set(MUG_HANDLE_SHAPES["test"])


def test_unseen_instances_come_from_the_unseen_ranges() -> None:
    pencil = make_task("insert_pencil")
    for inst in pencil.instances("test")[:20]:
        lo, hi = PENCIL_RANGES["test"]["length"]
        assert lo <= inst.pencil.length <= hi
        assert inst.sharpener.half_y > inst.sharpener.outer_half  # oblong footprint
    for inst in pencil.instances("train")[:20]:
        assert inst.sharpener.half_y == inst.sharpener.outer_half
    mug = make_task("hang_mug")
    assert {i.mug.handle_shape for i in mug.instances("test")[:20]} == {"d"}
    assert {i.mug.handle_shape for i in mug.instances("train")[:20]} == {"round", "square"}
