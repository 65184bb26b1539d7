"""Scripted experts pass the strict end-state check on seen and unseen instances."""

from __future__ import annotations

import pytest
from gendp_sim.env import SimEnv
from gendp_sim.rollout import run_expert_rollout
from gendp_sim.tasks import TASKS, make_task

CASES = [
    (task, split, seed) for task in sorted(TASKS) for split in ("train", "test") for seed in (0, 7)
]


@pytest.mark.parametrize(("task", "split", "seed"), CASES)
def test_expert_succeeds(task: str, split: str, seed: int) -> None:
    env = SimEnv(task, render=False)
    result = run_expert_rollout(env, seed, split)
    assert result.instance_index == seed  # seed i of a split is instance i
    assert result.success, f"{task} {split} seed {seed} failed"
    assert result.gendp_criterion
    assert 0 < result.steps_to_success <= result.steps
    # a successful expert passes every milestone on the way, in the task's order
    assert result.milestones == list(env.task.milestones)
    # every part of the strict check holds on the settled end state
    assert len(result.end_checks) > 1 and all(result.end_checks.values()), result.end_checks


def test_train_and_test_instances_differ() -> None:
    for name in TASKS:
        task = make_task(name)
        train = task.instances("train")
        assert task.instances("seen") == train
        assert task.instances("unseen") == task.instances("test")
        assert not set(map(repr, train)) & set(map(repr, task.instances("test")))
        assert len(set(map(repr, task.instances("test")[:20]))) == 20  # 20 distinct unseen
        assert task.make_instance(task.instance_seeds("test")[3]) == task.instances("test")[3]


def test_unknown_task_and_split_are_named() -> None:
    with pytest.raises(ValueError, match="task"):
        make_task("fold_towel")
    with pytest.raises(ValueError, match="split"):
        make_task("insert_pencil").instances("validation")


@pytest.mark.parametrize("offset", [(0.01, 0.0), (0.0, -0.01)])
def test_sharpener_funnel_forgives_a_centimetre(offset: tuple[float, float]) -> None:
    """Releasing the pencil 1 cm off the hole still ends upright in it (learnability)."""
    from gendp_sim.tasks.insert_pencil import InsertPencil

    task = InsertPencil()
    task.place_offset = offset
    env = SimEnv(task, render=False)
    assert run_expert_rollout(env, 1, "train").success


def test_milestones_tell_where_a_failure_stops() -> None:
    """An expert that lowers the pencil 6 cm beside the hole lifts it and stands it up,
    but never gets it in: the rollout and the evaluation table say so."""
    from gendp_sim.evaluate import markdown_table, success_table
    from gendp_sim.tasks.insert_pencil import InsertPencil

    task = InsertPencil()
    task.place_offset = (0.06, 0.0)
    env = SimEnv(task, render=False)
    missed = run_expert_rollout(env, 1, "train")
    assert not missed.success and missed.steps_to_success is None
    assert missed.gendp_criterion  # the paper's check passes a pencil carried upright
    assert missed.milestones == ["lifted", "upright"]
    good = run_expert_rollout(SimEnv("insert_pencil", render=False), 1, "train")
    table = success_table("insert_pencil", "train", [missed, good])
    assert {k: v["rate"] for k, v in table["milestones"].items()} == {
        "lifted": 1.0, "upright": 1.0, "in_hole": 0.5, "released": 0.5,
    }  # fmt: skip
    assert [e["milestones"] for e in table["per_episode"]] == [
        ["lifted", "upright"],
        ["lifted", "upright", "in_hole", "released"],
    ]
    assert "| in_hole | 2 | 1 | 50% |" in markdown_table(table)
    # its end state: the hand let go, but the lower end is outside the hole's footprint
    checks = missed.end_checks
    assert set(checks) == {"tip_down", "in_footprint", "below_funnel", "released"}
    assert checks["in_footprint"] is False and checks["released"] is True
    assert table["end_checks_failed"] == {k: int(not v) for k, v in checks.items()}
    assert "(1 failed), parts of the strict check missed: " in markdown_table(table)
    assert "in_footprint 1" in markdown_table(table)


@pytest.mark.parametrize("delay", [0, 2])
def test_pencil_expert_aims_from_where_the_pencil_sits(delay: int) -> None:
    """The expert aims the pencil at the hole from where the pencil sits against the hand
    as it is, so an arm that trails the plan more (the rig's servos trail it less than the
    sim's drives) still lets go over the hole's centre (scripts/expert_aim.py's measure:
    against the planned hand the miss was 10 mm at a 2-step delay)."""
    import sys
    from pathlib import Path

    import numpy as np

    saved = list(sys.path)  # the script puts scripts/ on the path for its own imports
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    try:
        import expert_aim
    finally:
        sys.path[:] = saved
    env = SimEnv("insert_pencil", render=False)
    misses = [1e3 * np.linalg.norm(expert_aim.sim_miss(env, seed, delay)) for seed in (0, 3)]
    assert max(misses) < 1.5, misses
