"""Tasks by name."""

from __future__ import annotations

from gendp_sim.tasks.base import Task
from gendp_sim.tasks.hang_mug import HangMug
from gendp_sim.tasks.insert_pencil import InsertPencil

TASKS: dict[str, type[Task]] = {InsertPencil.name: InsertPencil, HangMug.name: HangMug}


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"task: unknown {name!r} (known: {', '.join(TASKS)})") from None
