"""Closed-loop evaluation through the robot bridge: ``gendp-robot run`` on the simulated
rig, one session per seed, judged by the task's own checks on the scene it left.

For each seed the world is reset to that sim episode (as a person resets the table),
``gendp-robot run --duration S --json ...`` runs unchanged against the server (cameras,
capture threads and frame-age checks, request cadence, gate, scheduler, limiter and the
50 Hz executor onto the simulated joints), and then the strict end-state check is judged
on the running scene (``SimWorld.judge_end_state``). A watcher samples the scene every
``sample_s`` meanwhile: the task's milestones, GenDP's criterion (held at any sample, as
``gendp-sim eval`` counts it at any step) and whether the end effector is inside the
config's workspace box. The table is ``gendp-sim eval``'s (``rate_row``: n, successes,
rate, Wilson 95% interval) so the two bridges' figures sit side by side.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from gendp_protocols.robot import vx300s
from gendp_sim.evaluate import GENDP_CHECK, STRICT_CHECK, format_rate, rate_row

from gendp_rehearsal.session import Rehearsal

STOP_GRACE_S = 30.0
"""Seconds past ``--duration`` (connect, the safe stop) before the operator presses stop."""


class _OperatorAtTheStop:
    """A run that a servo fault stopped can hang in its safe stop: a limp servo keeps the
    arm from the sleep pose, so the bridge holds with torque on and asks for a second stop.
    The person at the rig then presses stop again (``x``: the hard stop), here once the run
    has outlived its duration by ``STOP_GRACE_S``, then every 5 s until it ends."""

    def __init__(self, rehearsal: Rehearsal, duration_s: float) -> None:
        self.r, self.limit_s = rehearsal, duration_s + STOP_GRACE_S
        self.presses: list[float] = []  # seconds into the run (the bridge's clock)
        self.clock = rehearsal.world.clock
        self._done = threading.Event()
        self._t0 = self.clock.monotonic()
        self._thread = threading.Thread(target=self._run, name="eval-operator", daemon=True)

    def _run(self) -> None:
        while not self.clock.wait(self._done, self.limit_s if not self.presses else 5.0):
            if self.r.operator is not None:
                self.r.operator.keys.put("x")
                self.presses.append(round(self.clock.monotonic() - self._t0, 1))

    def __enter__(self) -> _OperatorAtTheStop:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        self._thread.join(2.0)


class _Watcher:
    """Samples milestones, GenDP's criterion and the workspace box while a run goes on."""

    def __init__(self, rehearsal: Rehearsal, sample_s: float = 0.1) -> None:
        self.r, self.sample_s = rehearsal, sample_s
        cfg = rehearsal.config()
        self.lo = np.asarray(cfg.safety.workspace_min_m)
        self.hi = np.asarray(cfg.safety.workspace_max_m)
        self.reached: set[str] = set()
        self.gendp_any = False
        self.samples = 0
        self.outside = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="eval-watch", daemon=True)

    def _run(self) -> None:
        world = self.r.world
        bases = world.arm_bases()
        while not world.clock.wait(self._stop, world.clock_s(self.sample_s)):
            with world.lock:
                self.reached |= set(world.task.reached())
                self.gendp_any = self.gendp_any or bool(world.task.gendp_criterion())
            q = self.r.rig.sim_joints()
            for i, base in enumerate(bases):
                p = (base @ vx300s.forward_kinematics(q[i, :6]))[:3, 3]
                self.outside += int(not (np.all(p >= self.lo) and np.all(p <= self.hi)))
            self.samples += 1

    def __enter__(self) -> _Watcher:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)


def evaluate(
    rehearsal: Rehearsal,
    task: str,
    seeds: list[int],
    split: str,
    duration_s: float,
    out_dir: Path,
    connect_timeout_s: float = 60.0,
    log=print,
    execution: str | None = None,
) -> dict[str, Any]:
    """One ``gendp-robot run`` session per seed; writes ``episodes.jsonl`` (a line per
    episode, as it ends), ``success.json`` and ``REPORT.md`` in ``out_dir``; returns the
    table. The rig's robot.yaml must name the server (its ``zenoh`` section).
    ``execution``: ``gendp-robot run --execution`` (default: the config's
    ``control.scheduler_mode``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    lines = out_dir / "episodes.jsonl"
    lines.write_text("")
    for seed in seeds:
        rehearsal.world.reset(seed, split)
        summary_json = out_dir / f"run_seed{seed}.json"
        t0 = time.monotonic()
        argv = ["run", "--duration", str(duration_s), "--connect-timeout", str(connect_timeout_s)]
        if execution is not None:
            argv += ["--execution", execution]
        with _Watcher(rehearsal) as watch, _OperatorAtTheStop(rehearsal, duration_s) as op:
            rc = rehearsal.robot([*argv, "--json", str(summary_json)])
        if op.presses:
            log(f"seed {seed}: the run outlived its duration; the operator pressed x")
        judged = rehearsal.world.judge_end_state()
        with rehearsal.world.lock:
            watch.reached |= set(rehearsal.world.task.reached())
        run = json.loads(summary_json.read_text()) if summary_json.exists() else None
        if run is not None:
            summary_json.unlink()
        row = {
            **rehearsal.world.meta(),
            "seed": seed,
            "rc": rc,
            "success": judged["strict"],
            "gendp_criterion": judged["gendp_criterion"] or watch.gendp_any,
            "gendp_criterion_end": judged["gendp_criterion"],
            "milestones": sorted(watch.reached),
            "workspace_samples": watch.samples,
            "outside_workspace": watch.outside,
            "wall_s": round(time.monotonic() - t0, 2),
            "operator_stop_presses_s": op.presses,
            "sim_rtf": round(rehearsal.world.achieved_rtf(), 3),
            "sim_slipped_s": round(rehearsal.world.slipped_s, 3),
            "run": run,
        }
        rows.append(row)
        with lines.open("a") as f:
            f.write(json.dumps(row, default=str) + "\n")
        t = (run or {}).get("timing") or {}
        log(
            f"seed {seed}: strict {row['success']}, gendp {row['gendp_criterion']}, "
            f"milestones {row['milestones']}; {t.get('rate_hz', 0):.2f} Hz, tick p99 "
            f"{t.get('tick_p99_ms', 0):.1f} ms; chunks {(run or {}).get('chunks_admitted')}"
            f"/{(run or {}).get('chunks_received')} admitted; sim rtf {row['sim_rtf']}"
        )
    table = success_table(task, split, rows, duration_s)
    table["execution"] = execution or rehearsal.config().control.scheduler_mode
    (out_dir / "success.json").write_text(json.dumps(table, indent=2, default=str))
    (out_dir / "REPORT.md").write_text(markdown(table))
    return table


def _pooled(rows: list[dict], key: str) -> dict[str, float]:
    vals = [((r["run"] or {}).get("timing") or {}).get(key) for r in rows]
    vals = [v for v in vals if v is not None]
    if not vals:
        return {}
    return {"median": float(np.median(vals)), "max": float(np.max(vals))}


def _sum_counts(rows: list[dict], key: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in rows:
        for k, v in ((r["run"] or {}).get(key) or {}).items():
            out[k] = out.get(k, 0) + int(v)
    return dict(sorted(out.items()))


def success_table(task: str, split: str, rows: list[dict], duration_s: float) -> dict[str, Any]:
    """``gendp-sim eval``'s table shape (strict, GenDP's criterion, milestones) plus the
    bridge's own figures: executor tick timing, holds, refusals, stops, the box."""
    from gendp_sim.tasks import make_task

    names = make_task(task).milestones
    runs = [r["run"] or {} for r in rows]
    return {
        "task": task,
        "split": split,
        "bridge": "gendp-robot run on the simulated ALOHA (gendp-rehearsal evaluate)",
        "check": STRICT_CHECK,
        "gendp_check": GENDP_CHECK,
        "episodes": len(rows),
        "duration_s": duration_s,
        "success_rate": rate_row([r["success"] for r in rows])["rate"],
        "success": rate_row([r["success"] for r in rows]),
        "gendp_criterion": rate_row([r["gendp_criterion"] for r in rows]),
        "milestones": {m: rate_row([m in r["milestones"] for r in rows]) for m in names},
        "executor": {
            "rate_hz": _pooled(rows, "rate_hz"),
            "period_err_p50_ms": _pooled(rows, "period_err_p50_ms"),
            "period_err_p99_ms": _pooled(rows, "period_err_p99_ms"),
            "tick_p50_ms": _pooled(rows, "tick_p50_ms"),
            "tick_p99_ms": _pooled(rows, "tick_p99_ms"),
            "overruns": int(sum((r.get("timing") or {}).get("overruns", 0) for r in runs)),
            "ticks": int(sum((r.get("timing") or {}).get("ticks", 0) for r in runs)),
        },
        "latency_ms": {
            q: float(np.median(v))
            if (v := [r["latency_ms"][q] for r in runs if r.get("latency_ms")])
            else None
            for q in ("p50", "p90")
        },
        "observations": int(sum(r.get("observations", 0) for r in runs)),
        "chunks_received": int(sum(r.get("chunks_received", 0) for r in runs)),
        "chunks_admitted": int(sum(r.get("chunks_admitted", 0) for r in runs)),
        "refusals": _sum_counts(rows, "refusals"),
        "holds": _sum_counts(rows, "holds"),
        "tail_ticks": int(sum(r.get("tail_ticks", 0) for r in runs)),
        "prefixes_sent": int(sum((r.get("prefixes") or {}).get("sent", 0) for r in runs)),
        "chunks_with_prefix": int(
            sum((r.get("prefixes") or {}).get("chunks_with_prefix", 0) for r in runs)
        ),
        "stale_camera_skips": int(sum(r.get("stale_camera_skips", 0) for r in runs)),
        "hardware_faults": [r["hardware_fault"] for r in runs if r.get("hardware_fault")],
        "stops": [r["stop"] for r in runs if r.get("stop")],
        "failed_runs": [r["seed"] for r in rows if r["rc"] != 0 or r["run"] is None],
        "outside_workspace_samples": int(sum(r["outside_workspace"] for r in rows)),
        "workspace_samples": int(sum(r["workspace_samples"] for r in rows)),
        "sim_rtf": {
            "median": float(np.median([r["sim_rtf"] for r in rows])) if rows else None,
            "min": float(min(r["sim_rtf"] for r in rows)) if rows else None,
        },
        "per_episode": rows,
    }


def markdown(table: dict[str, Any]) -> str:
    ex = table["executor"]

    def fig(d: dict, key: str = "median") -> str:
        return f"{d[key]:.1f}" if d else "-"

    def fig_ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f}"

    # each stop's reason up to its first full stop (the servo and its error)
    stops = "; ".join(
        f"{'hard' if s['hard'] else 'safe'}: {s['reason'].split('. ')[0]}" for s in table["stops"]
    )
    lines = [
        f"# {table['task']} ({table['split']}) through the robot bridge",
        "",
        f"{table['bridge']}; {table['episodes']} episodes of {table['duration_s']} s each; "
        f"execution `{table.get('execution', 'latest')}`.",
        "",
        "| check | n | successes | rate | 95% interval |",
        "| --- | --- | --- | --- | --- |",
        f"| strict (end state) {format_rate(table['success'])}",
        f"| GenDP's criterion {format_rate(table['gendp_criterion'])}",
        *(f"| milestone `{m}` {format_rate(row)}" for m, row in table["milestones"].items()),
        "",
        "| executor | median over episodes | worst episode |",
        "| --- | --- | --- |",
        f"| rate (Hz) | {fig(ex['rate_hz'])} | - |",
        f"| period error p99 (ms) | {fig(ex['period_err_p99_ms'])} | "
        f"{fig(ex['period_err_p99_ms'], 'max')} |",
        f"| tick p99 (ms) | {fig(ex['tick_p99_ms'])} | {fig(ex['tick_p99_ms'], 'max')} |",
        "",
        f"- frame -> chunk (median over episodes): p50 {fig_ms(table['latency_ms']['p50'])} "
        f"ms, p90 {fig_ms(table['latency_ms']['p90'])} ms",
        f"- ticks {ex['ticks']}, overruns {ex['overruns']}; observations "
        f"{table['observations']}, chunks {table['chunks_admitted']} admitted of "
        f"{table['chunks_received']}; observations not sent for a stale camera "
        f"{table['stale_camera_skips']}",
        f"- holds: {table['holds']}; ticks on a chunk's tail while the next was late: "
        f"{table['tail_ticks']}",
        f"- requests with a committed prefix (rtc / inpaint): {table['prefixes_sent']}; chunks "
        f"the server conditioned on one: {table['chunks_with_prefix']}",
        f"- refusals (limiter, gate, holds): {table['refusals']}",
        f"- safety stops: {len(table['stops'])} ({stops or 'none'}); runs that failed: "
        f"{table['failed_runs'] or 'none'}",
        f"- end effector outside the workspace box: {table['outside_workspace_samples']} of "
        f"{table['workspace_samples']} samples (every 0.1 s)",
        f"- simulated time per wall second: median {table['sim_rtf']['median']}, min "
        f"{table['sim_rtf']['min']}",
        "",
    ]
    return "\n".join(lines)
