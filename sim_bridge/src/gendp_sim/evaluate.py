"""Evaluation: success rates per instance as JSON and Markdown, and a GIF of rollouts."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np

from gendp_sim.rollout import RolloutResult


def success_table(task: str, split: str, results: list[RolloutResult]) -> dict[str, Any]:
    """{task, split, episodes, success_rate, per_instance: {index: {episodes, successes,
    rate}}, seeds_failed, milestones: {name: rate}, per_episode: [{seed, instance, success,
    steps, chunks, holds, milestones}]}. Milestones tell where failures stop."""
    from gendp_sim.tasks import make_task

    per: dict[int, list[bool]] = defaultdict(list)
    for r in results:
        per[r.instance_index].append(r.success)
    names = make_task(task).milestones
    return {
        "task": task,
        "split": split,
        "episodes": len(results),
        "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
        "per_instance": {
            str(i): {"episodes": len(v), "successes": int(sum(v)), "rate": float(np.mean(v))}
            for i, v in sorted(per.items())
        },
        "seeds_failed": [r.seed for r in results if not r.success],
        "milestones": {
            m: float(np.mean([m in r.milestones for r in results])) if results else 0.0
            for m in names
        },
        "per_episode": [
            {
                "seed": r.seed,
                "instance": r.instance_index,
                "success": r.success,
                "steps": r.steps,
                "chunks": r.chunks,
                "holds": r.holds,
                "milestones": list(r.milestones),
            }
            for r in results
        ],
    }


def markdown_table(table: dict[str, Any]) -> str:
    lines = [
        f"### {table['task']} ({table['split']}): "
        f"{100 * table['success_rate']:.1f}% of {table['episodes']}",
        "",
        "| instance | episodes | successes | rate |",
        "| --- | ---: | ---: | ---: |",
    ]
    for i, row in table["per_instance"].items():
        lines.append(f"| {i} | {row['episodes']} | {row['successes']} | {100 * row['rate']:.1f}% |")
    if table.get("milestones"):
        reached = ", ".join(f"{k} {100 * v:.0f}%" for k, v in table["milestones"].items())
        lines += ["", f"Milestones reached (on the way to success): {reached}"]
    return "\n".join(lines) + "\n"


def write_report(
    out_dir: Path, table: dict[str, Any], results: list[RolloutResult], gif_episodes: int = 4
) -> dict[str, Path]:
    """Write ``success.json``, ``success.md`` and ``rollouts.gif`` (first episodes)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "success.json", "markdown": out_dir / "success.md"}
    paths["json"].write_text(json.dumps(table, indent=2))
    paths["markdown"].write_text(markdown_table(table))
    frames = []
    for r in results[:gif_episodes]:
        for f in r.frames:
            frames.append(_label(f, r.success))
    if frames:
        paths["gif"] = out_dir / "rollouts.gif"
        imageio.mimsave(paths["gif"], frames, duration=0.12, loop=0)
    return paths


def _label(frame: np.ndarray, success: bool) -> np.ndarray:
    """A green (success) or red (failure) bar on top of the frame."""
    out = frame.copy()
    out[:6] = (40, 200, 60) if success else (220, 50, 40)
    return out
