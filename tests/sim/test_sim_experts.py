"""Scripted experts succeed on seeds of every training and unseen instance."""

from __future__ import annotations

import pytest
from gendp_sim.env import SimEnv
from gendp_sim.rollout import run_expert_rollout
from gendp_sim.tasks import TASKS, make_task

CASES = [
    (task, split, seed)
    for task in sorted(TASKS)
    for split, n in (
        ("train", make_task(task).n_train_instances),
        ("test", make_task(task).n_test_instances),
    )
    for seed in range(n)
]


@pytest.mark.parametrize(("task", "split", "seed"), CASES)
def test_expert_succeeds(task: str, split: str, seed: int) -> None:
    env = SimEnv(task, render=False)
    result = run_expert_rollout(env, seed, split)
    assert result.instance_index == seed  # seed i of a split is instance i
    assert result.success, f"{task} {split} seed {seed} failed"


def test_train_and_test_instances_differ() -> None:
    for name in TASKS:
        task = make_task(name)
        train = task.instances("train")
        assert task.instances("seen") == train
        assert task.instances("unseen") == task.instances("test")
        assert not set(map(repr, train)) & set(map(repr, task.instances("test")))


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
