"""Evaluation: success tables (strict, GenDP criterion, milestones; n, rate, Wilson 95%
interval) as JSON and Markdown, and a GIF of rollouts. :func:`wilson_interval` is the
one interval every report uses."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np

from gendp_sim.rollout import RolloutResult

WILSON_Z = 1.96
"""z for a two-sided 95% interval."""


def wilson_interval(k: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson score interval (lo, hi) for ``k`` successes in ``n`` trials (0..1).

    n = 0 gives (0, 1): nothing is known.
    """
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def rate_row(flags: list[bool]) -> dict[str, Any]:
    """{n, successes, rate, ci95: [lo, hi]} of a list of per-episode outcomes."""
    n, k = len(flags), int(sum(flags))
    return {
        "n": n,
        "successes": k,
        "rate": k / n if n else 0.0,
        "ci95": list(wilson_interval(k, n)),
    }


def success_table(task: str, split: str, results: list[RolloutResult]) -> dict[str, Any]:
    """The evaluation table of one task and split.

    {task, split, check, episodes, success_rate, success, gendp_criterion, milestones:
    {name: row}, steps_to_success: {median, max, n}, per_instance: {index: {episodes,
    successes, rate}}, seeds_failed, per_episode: [...]}; every row is :func:`rate_row`
    (n, successes, rate, Wilson 95% interval). ``success`` is the strict end-state check
    (``check`` names it), ``gendp_criterion`` the paper's check at any step; milestones
    tell where failures stop.
    """
    from gendp_sim.tasks import make_task

    per: dict[int, list[bool]] = defaultdict(list)
    for r in results:
        per[r.instance_index].append(r.success)
    t = make_task(task)
    steps = [r.steps_to_success for r in results if r.success and r.steps_to_success is not None]
    return {
        "task": task,
        "split": split,
        "check": STRICT_CHECK,
        "episodes": len(results),
        "instances": len(per),
        "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
        "success": rate_row([r.success for r in results]),
        "gendp_criterion": rate_row([r.gendp_criterion for r in results]),
        "milestones": {m: rate_row([m in r.milestones for r in results]) for m in t.milestones},
        "steps_to_success": {
            "n": len(steps),
            "median": float(np.median(steps)) if steps else None,
            "max": int(max(steps)) if steps else None,
        },
        "per_instance": {
            str(i): {"episodes": len(v), "successes": int(sum(v)), "rate": float(np.mean(v))}
            for i, v in sorted(per.items())
        },
        "seeds_failed": [r.seed for r in results if not r.success],
        "end_checks_failed": end_checks_failed(results),
        "infer_retries": int(sum(r.infer_retries for r in results)),
        "per_episode": [
            {
                "seed": r.seed,
                "instance": r.instance_index,
                "success": r.success,
                "gendp_criterion": r.gendp_criterion,
                "steps": r.steps,
                "steps_to_success": r.steps_to_success,
                "ended_early": r.ended_early,
                "chunks": r.chunks,
                "holds": r.holds,
                "infer_retries": r.infer_retries,
                "milestones": list(r.milestones),
                "end_checks": dict(r.end_checks),
            }
            for r in results
        ],
    }


def end_checks_failed(results: list[RolloutResult]) -> dict[str, int]:
    """Over the failed episodes: how many missed each part of the strict check on their
    settled end state (an episode may miss several)."""
    out: dict[str, int] = {}
    for r in results:
        if r.success:
            continue
        for name, ok in r.end_checks.items():
            out[name] = out.get(name, 0) + (not ok)
    return out


def async_summary(stats: list) -> dict[str, Any]:
    """Asynchronous episodes' timing: requested and sustained real-time factor, frame ->
    chunk latency (median, p90 over every chunk), observations, late steps; the execution
    mode, the server's prefix mode and injected delay, the delay estimates the committed
    prefixes were cut to (median, p90), and the prefix steps the chunks honoured."""
    lat = [x for s in stats for x in s.latency_ms]
    est = [x for s in stats for x in s.delay_estimate_ms]
    prefix_steps = [k for s in stats for k in s.prefix_steps]
    pct = lambda xs, q: float(np.percentile(xs, q)) if xs else float("nan")  # noqa: E731
    return {
        "real_time_factor": stats[0].real_time_factor,
        "execution": stats[0].execution,
        "server_prefix_mode": stats[0].server_prefix_mode,
        "inject_delay_ms": stats[0].inject_delay_ms,
        "sustained_rtf_median": float(np.median([s.sustained_rtf for s in stats])),
        "latency_ms_median": pct(lat, 50),
        "latency_ms_p90": pct(lat, 90),
        "chunks": len(lat),
        "observations": int(sum(s.observations for s in stats)),
        "late_steps": int(sum(s.late_steps for s in stats)),
        "tail_steps": int(sum(s.tail_steps for s in stats)),
        "prefixes_sent": int(sum(len(s.committed_steps) for s in stats)),
        "delay_estimate_ms_median": pct(est, 50),
        "delay_estimate_ms_p90": pct(est, 90),
        "prefix_steps_total": int(sum(prefix_steps)),
        "chunks_with_prefix": sum(1 for k in prefix_steps if k > 0),
        "per_episode": [s.summary() for s in stats],
    }


STRICT_CHECK = "strict: end state after release and settling (Task.success, judged twice)"
GENDP_CHECK = "gendp_criterion: GenDP's get_reward thresholds, held at any step"


def format_rate(row: dict[str, Any]) -> str:
    """``| n | successes | rate | lo-hi% |`` cells of a :func:`rate_row`."""
    lo, hi = row["ci95"]
    return (
        f"| {row['n']} | {row['successes']} | {100 * row['rate']:.0f}% | "
        f"{100 * lo:.0f}-{100 * hi:.0f}% |"
    )


def markdown_table(table: dict[str, Any]) -> str:
    s = table["success"]
    lo, hi = s["ci95"]
    lines = [
        f"### {table['task']} ({table['split']}): strict {100 * s['rate']:.1f}% of "
        f"{s['n']} (95% CI {100 * lo:.0f}-{100 * hi:.0f}%), {table['instances']} instances",
        "",
        f"Check: {table['check']}. {GENDP_CHECK}. Milestones: reached at any step.",
        "",
        "| check | n | successes | rate | Wilson 95% |",
        "| --- | ---: | ---: | ---: | ---: |",
        "| strict " + format_rate(s),
        "| gendp_criterion " + format_rate(table["gendp_criterion"]),
    ]
    for name, row in table["milestones"].items():
        lines.append(f"| {name} " + format_rate(row))
    if table.get("async"):
        a = table["async"]
        lines += ["", f"Asynchronous ({a.get('execution', 'latest')}): real-time factor "
                  f"{a['real_time_factor']:g} requested, "
                  f"{a['sustained_rtf_median']:.2f} sustained (median over episodes); frame -> "
                  f"chunk latency median {a['latency_ms_median']:.0f} ms, p90 "
                  f"{a['latency_ms_p90']:.0f} ms over {a['chunks']} chunks."]  # fmt: skip
        if a.get("inject_delay_ms"):
            lines[-1] += f" Server delay injected: +{a['inject_delay_ms']:g} ms."
        if a.get("prefixes_sent"):
            lines[-1] += (
                f" Committed prefixes: {a['prefixes_sent']} sent (delay estimate median "
                f"{a['delay_estimate_ms_median']:.0f} ms), {a['prefix_steps_total']} prefix "
                f"steps in {a['chunks_with_prefix']} chunks (server prefix mode "
                f"{a['server_prefix_mode']})."
            )
    missed = table.get("end_checks_failed")
    failed = table["success"]["n"] - table["success"]["successes"]
    if missed and failed:
        lines += ["", f"Failed episodes' settled end state ({failed} failed), parts of the "
                  "strict check missed: " + ", ".join(f"{k} {v}" for k, v in missed.items())
                  + "."]  # fmt: skip
    st = table["steps_to_success"]
    if st["n"]:
        lines += ["", f"Steps to success (strict, control steps of 40 ms): median "
                  f"{st['median']:.0f}, max {st['max']} over {st['n']} successes."]  # fmt: skip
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
