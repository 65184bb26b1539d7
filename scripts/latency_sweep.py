"""Success under inference delay (issue 25 item 3): one robot, one server per cell.

    .venv/bin/python scripts/latency_sweep.py --checkpoint reports/demo/insert_pencil/ckpt \\
        --task insert_pencil --split seen --episodes 20 --out reports/latency-sweep/insert_pencil
    ... --cells rtc:200 --episodes 1                    (one cell, to check the plumbing)
    ... --combine SWEEP_DIR SWEEP_DIR --out DIR          (tables of finished sweeps' cells)

The grid: every execution mode (``latest``, ``ensemble``, ``rtc``, ``inpaint``) at +0 and
+200 ms of server-side delay, ``latest`` and ``rtc`` also at +100 and +400 ms, and ``sync``
(the sim waits for every chunk: the upper bound) at +0. For each cell it starts
``gendp-server serve`` alone on a free loopback port with ``--inject-delay-ms D`` and the
cell's ``--prefix-mode`` (``rtc`` / ``inpaint`` for those modes, ``none`` for the others,
which send no prefix), waits for its ``ready`` log event, runs ``gendp-sim eval --mode
async --execution MODE`` (``--mode sync`` for sync) on the same seeds, and stops the
server; the eval itself checks that the server's info says the prefix mode it runs.

Writes, under ``--out``: each cell's eval report (``CELL/success.json``, the per-episode
lines in ``CELL/eval.log``), the server's log (``CELL/server.log``), ``sweep.json`` and
``SWEEP.md`` (strict success and GenDP's criterion with Wilson 95% intervals, frame ->
chunk latency p50/p90, the delay estimate, prefix steps, sustained real-time factor) and
``success_vs_delay.png``. A cell that fails is reported as failed and the sweep goes on.

It needs the server and the sim bridge, so it lives in ``scripts/``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

MODES = ("latest", "ensemble", "rtc", "inpaint")
GRID: tuple[tuple[str, float], ...] = (
    ("sync", 0.0),
    *((m, d) for m in MODES for d in (0.0, 200.0)),
    *((m, d) for m in ("latest", "rtc") for d in (100.0, 400.0)),
)
"""(execution mode, injected delay ms) of every cell, sync first."""


def cell_name(mode: str, delay_ms: float) -> str:
    return f"{mode}-{delay_ms:g}ms"


def parse_cells(spec: list[str] | None) -> list[tuple[str, float]]:
    """``MODE:DELAY_MS`` strings (e.g. ``rtc:200``), or the whole :data:`GRID`."""
    if not spec:
        return list(GRID)
    cells = []
    for s in spec:
        mode, _, delay = s.partition(":")
        if mode not in ("sync", *MODES):
            raise SystemExit(f"--cells {s!r}: mode must be sync or one of {MODES}")
        cells.append((mode, float(delay or 0)))
    return cells


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_command(args: argparse.Namespace, mode: str, delay_ms: float, port: int) -> list[str]:
    prefix_mode = mode if mode in ("rtc", "inpaint") else "none"
    return [
        sys.executable, "-m", "gendp_server.cli", "serve", "--checkpoint", str(args.checkpoint),
        "--server-id", "latency-sweep", "--listen", f"tcp/127.0.0.1:{port}",
        "--grpc-port", "0", "--prefix-mode", prefix_mode, "--inject-delay-ms", f"{delay_ms:g}",
        *args.server_arg,
    ]  # fmt: skip


def eval_command(
    args: argparse.Namespace, mode: str, port: int, out: Path, robot_id: str
) -> list[str]:
    cmd = [
        sys.executable, "-m", "gendp_sim.cli", "eval", "--task", args.task,
        "--split", args.split, "--episodes", str(args.episodes),
        "--seed-start", str(args.seed_start), "--connect", f"tcp/127.0.0.1:{port}",
        "--robot-id", robot_id, "--gif-episodes", "0", "--out", str(out),
    ]  # fmt: skip
    if mode == "sync":
        cmd += ["--mode", "sync", "--execution", "latest"]
    else:
        cmd += ["--mode", "async", "--execution", mode]
        cmd += ["--real-time-factor", str(args.real_time_factor)]
        if not args.tail:
            cmd += ["--no-tail"]
    if args.max_steps:
        cmd += ["--max-steps", str(args.max_steps)]
    return cmd


def wait_ready(proc: subprocess.Popen, log_path: Path, timeout_s: float) -> None:
    """Until the server's JSON log has its ``ready`` event (or it exits, or time is up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in log_path.read_text(errors="replace").splitlines():
            if line.startswith("{") and '"ready"' in line:
                try:
                    if json.loads(line).get("event") == "ready":
                        return
                except json.JSONDecodeError:
                    pass
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}; see {log_path}")
        time.sleep(0.2)
    raise TimeoutError(f"server not ready after {timeout_s:.0f} s; see {log_path}")


def stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def run_cell(args: argparse.Namespace, mode: str, delay_ms: float) -> dict[str, Any]:
    """Start the cell's server, run its eval, stop the server; the cell's row."""
    name = cell_name(mode, delay_ms)
    cell_dir = args.out / name
    cell_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    server_log = cell_dir / "server.log"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    row: dict[str, Any] = {"cell": name, "mode": mode, "inject_delay_ms": delay_ms}
    t0 = time.monotonic()
    with open(server_log, "wb") as log:
        server = subprocess.Popen(
            server_command(args, mode, delay_ms, port), stdout=log, stderr=subprocess.STDOUT,
            env=env, start_new_session=True,
        )  # fmt: skip
    try:
        wait_ready(server, server_log, args.ready_timeout)
        cmd = eval_command(args, mode, port, cell_dir, f"sweep-{name}")
        with open(cell_dir / "eval.log", "wb") as log:
            done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        if done.returncode != 0:
            raise RuntimeError(f"eval exited with {done.returncode}; see {cell_dir / 'eval.log'}")
        table = json.loads((cell_dir / "success.json").read_text())
        row.update(cell_row(table))
        row["per_seed"] = per_seed(cell_dir / "eval.log")
    except Exception as e:  # the sweep goes on; the table says which cell failed and why
        row["error"] = f"{type(e).__name__}: {e}"
    finally:
        stop(server)
    row["wall_s"] = round(time.monotonic() - t0, 1)
    print(
        json.dumps({k: v for k, v in row.items() if k not in ("per_episode", "per_seed")}),
        flush=True,
    )
    return row


def cell_row(table: dict[str, Any]) -> dict[str, Any]:
    """The figures of one cell from its eval's ``success.json``."""
    from gendp_sim.evaluate import wilson_interval

    row: dict[str, Any] = {}
    for key in ("success", "gendp_criterion"):
        k, n = table[key]["successes"], table[key]["n"]
        row[key] = {"successes": k, "n": n, "rate": k / n if n else 0.0}
        row[key]["ci95"] = list(wilson_interval(k, n))
    a = table.get("async")
    if a:
        for key in ("sustained_rtf_median", "latency_ms_median", "latency_ms_p90",
                    "delay_estimate_ms_median", "prefix_steps_total", "chunks_with_prefix",
                    "chunks", "prefixes_sent", "server_prefix_mode", "late_steps"):  # fmt: skip
            row[key] = a.get(key)
    return row


def per_seed(eval_log: Path) -> dict[str, bool]:
    """Strict success per seed, from the eval's per-episode JSON lines."""
    out: dict[str, bool] = {}
    for line in eval_log.read_text(errors="replace").splitlines():
        if not line.startswith("{"):
            continue
        try:
            ep = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(ep, dict) and "seed" in ep and "success" in ep:
            out[str(ep["seed"])] = bool(ep["success"])
    return out


def paired(a: dict[str, bool], b: dict[str, bool]) -> dict[str, Any] | None:
    """Two cells on the same seeds: how often each succeeds where the other fails, the
    difference in points with a 95% bootstrap interval over seeds, and the exact McNemar
    p-value (two-sided binomial test on the discordant seeds)."""
    from scipy.stats import binomtest

    seeds = sorted(set(a) & set(b), key=int)
    if not seeds:
        return None
    x = np.array([a[s] for s in seeds], float)
    y = np.array([b[s] for s in seeds], float)
    a_only, b_only = int(((x == 1) & (y == 0)).sum()), int(((x == 0) & (y == 1)).sum())
    d = x - y
    rng = np.random.default_rng(0)
    boots = d[rng.integers(0, len(d), (10_000, len(d)))].mean(axis=1)
    p = binomtest(a_only, a_only + b_only).pvalue if a_only + b_only else 1.0
    return {
        "n": len(seeds),
        "both": int(((x == 1) & (y == 1)).sum()),
        "a_only": a_only,
        "b_only": b_only,
        "neither": int(((x == 0) & (y == 0)).sum()),
        "difference_points": 100 * float(d.mean()),
        "difference_ci95_points": [100 * float(np.quantile(boots, q)) for q in (0.025, 0.975)],
        "mcnemar_p": float(p),
    }


def paired_lines(rows: list[dict[str, Any]]) -> list[str]:
    """A table of rtc (and inpaint, ensemble) against `latest` at each delay both ran, and
    of every async cell against `sync` at +0 (the upper bound) where the sweep has it."""
    ok = {(r["mode"], r["inject_delay_ms"]): r for r in rows if r.get("per_seed")}
    lines: list[str] = []

    def line(label: str, delay: float, c: dict[str, Any]) -> str:
        lo, hi = c["difference_ci95_points"]
        return (
            f"| {label} | {delay:g} | {c['n']} | {c['both']} | {c['a_only']} "
            f"| {c['b_only']} | {c['neither']} | {c['difference_points']:+.1f} "
            f"({lo:+.1f} to {hi:+.1f}) | {c['mcnemar_p']:.3f} |"
        )

    order = sorted(ok.items(), key=lambda kv: (kv[0][1], kv[0][0]))
    for (mode, delay), r in order:
        base = ok.get(("latest", delay))
        if mode in ("latest", "sync") or base is None:
            continue
        c = paired(r["per_seed"], base["per_seed"])
        if c is not None:
            r.setdefault("paired_with_latest", c)
            lines.append(line(f"{mode} vs latest", delay, c))
    sync = ok.get(("sync", 0.0))
    for (mode, delay), r in order if sync is not None else ():
        if mode == "sync":
            continue
        c = paired(r["per_seed"], sync["per_seed"])
        if c is not None:
            r.setdefault("paired_with_sync", c)
            lines.append(line(f"{mode} vs sync +0", delay, c))
    if not lines:
        return []
    return [
        "",
        "Paired on seeds (each seed run in both cells): successes of both, of the first "
        "cell only, of the second only, of neither; the difference in points (first minus "
        "second) with a 95% bootstrap interval over seeds, and the exact McNemar p-value.",
        "",
        "| cells | delay ms | seeds | both | first only | second only | neither "
        "| difference (points) | McNemar p |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |",
        *lines,
    ]


def _pct(row: dict[str, Any]) -> str:
    lo, hi = row["ci95"]
    return (
        f"{row['successes']}/{row['n']} ({100 * row['rate']:.0f}%, {100 * lo:.0f}-{100 * hi:.0f}%)"
    )


def _num(x: Any, fmt: str = ".0f") -> str:
    if x is None or (isinstance(x, float) and x != x):
        return "-"
    return format(x, fmt)


def markdown(rows: list[dict[str, Any]], args: argparse.Namespace) -> str:
    lines = [
        f"# Success under inference delay: {args.task} ({args.split})",
        "",
        (
            "Cells merged from " + ", ".join(f"`{d}`" for d in args.combine) + " (`--combine`;"
            " each cell's n is in its strict column)"
            if args.combine
            else f"Checkpoint `{args.checkpoint}`, {args.episodes} episodes per cell from seed "
            f"{args.seed_start}"
        )
        + f", real-time factor {args.real_time_factor:g} (async cells), one "
        "robot and nothing else on each cell's server. Delay = the server's "
        "`--inject-delay-ms`, added before each chunk is sent; latency = frame capture -> "
        "chunk in hand, measured by the bridge (includes the delay). Success: "
        "strict end-state check; GenDP: the paper's criterion at any step; both with "
        "Wilson 95% intervals. Prefix steps: chunk steps the server froze to the committed "
        "prefix (rtc, inpaint). Async cells ask for chunks on the request cadence "
        "(`gendp_client.ChunkRequests`: a request when the plan in hand is half used or "
        "would run out within the delay estimate, one in flight, the history frame before "
        "it; other frames are not rendered).",
        "",
        "| mode | delay ms | strict | GenDP criterion | latency p50 / p90 ms | delay est. ms "
        "| prefix steps (chunks) | sustained RTF |",
        "| --- | ---: | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['mode']} | {r['inject_delay_ms']:g} | failed: {r['error']} "
                         "| | | | | |")  # fmt: skip
            continue
        prefix = (
            f"{r.get('prefix_steps_total')} ({r.get('chunks_with_prefix')})"
            if r.get("prefixes_sent")
            else "-"
        )
        lines.append(
            f"| {r['mode']} | {r['inject_delay_ms']:g} | {_pct(r['success'])} "
            f"| {_pct(r['gendp_criterion'])} | {_num(r.get('latency_ms_median'))} / "
            f"{_num(r.get('latency_ms_p90'))} | {_num(r.get('delay_estimate_ms_median'))} "
            f"| {prefix} | {_num(r.get('sustained_rtf_median'), '.2f')} |"
        )
    lines += paired_lines(rows)
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """Strict success (Wilson 95% bars), one line per mode, against the injected delay
    (left) and against the measured frame -> chunk latency p50 (right: what the robot
    waited, the mode's own compute included); sync as a dashed line at its rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    ok = [r for r in rows if "error" not in r]
    for ax, key, label in (
        (axes[0], "inject_delay_ms", "injected server delay (ms)"),
        (axes[1], "latency_ms_median", "measured frame -> chunk latency p50 (ms)"),
    ):
        for i, mode in enumerate(MODES):
            pts = sorted(
                (
                    (r[key], r["success"])
                    for r in ok
                    if r["mode"] == mode and r.get(key) is not None
                ),
                key=lambda p: p[0],
            )
            if not pts:
                continue
            x = [d + (i - 1.5) * 4 for d, _ in pts]  # a little apart: the bars do not overlap
            y = [100 * s["rate"] for _, s in pts]
            err = [[100 * (s["rate"] - s["ci95"][0]) for _, s in pts],
                   [100 * (s["ci95"][1] - s["rate"]) for _, s in pts]]  # fmt: skip
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=mode)
        for r in ok:
            if r["mode"] == "sync":
                ax.axhline(100 * r["success"]["rate"], ls="--", color="grey", label="sync")
        ax.set_xlabel(label)
        ax.set_ylim(-5, 105)
    axes[0].set_ylabel("strict success (%)")
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, help="required unless --replot")
    ap.add_argument("--task", required=True)
    ap.add_argument("--split", default="seen")
    ap.add_argument("--episodes", type=int, default=20, help="per cell")
    ap.add_argument("--seed-start", type=int, default=1000)
    ap.add_argument("--real-time-factor", type=float, default=1.0)
    ap.add_argument("--max-steps", type=int, default=None, help="cut episodes (checks only)")
    ap.add_argument(
        "--no-tail", dest="tail", action="store_false",
        help="async cells hold at the horizon (gendp-sim eval --no-tail; the committed report)",
    )  # fmt: skip
    ap.add_argument("--cells", nargs="+", default=None, metavar="MODE:DELAY_MS",
                    help="run only these cells (default: the whole grid)")  # fmt: skip
    ap.add_argument("--server-arg", action="append", default=[],
                    help="one more argument for every server (repeat), e.g. "
                    "--server-arg=--policy-backend --server-arg=onnx")  # fmt: skip
    ap.add_argument("--ready-timeout", type=float, default=300.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--replot", action="store_true",
                    help="only redraw --out's success_vs_delay.png from its sweep.json")  # fmt: skip
    ap.add_argument("--combine", type=Path, nargs="+", default=None, metavar="SWEEP_DIR",
                    help="run nothing: merge the cells of these sweeps (their sweep.json, "
                    "the same checkpoint and seeds) into --out's tables and plot; in the "
                    "paired tables a later cell replaces an earlier one of the same mode "
                    "and delay")  # fmt: skip
    args = ap.parse_args(argv)
    if args.combine:
        if args.out is None:
            ap.error("--combine needs --out")
        rows = [
            {**r, "from": str(d)}
            for d in args.combine
            for r in json.loads((d / "sweep.json").read_text())["cells"]
        ]
        return write_sweep(rows, args)
    if args.replot:
        if args.out is None:
            ap.error("--replot needs --out")
        rows = json.loads((args.out / "sweep.json").read_text())["cells"]
        plot(rows, args.out / "success_vs_delay.png", f"{args.task} ({args.split})")
        return 0
    if args.checkpoint is None:
        ap.error("--checkpoint is required")
    args.out = args.out or Path("reports/latency-sweep") / f"{args.task}-{args.split}"
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [run_cell(args, mode, delay) for mode, delay in parse_cells(args.cells)]
    return write_sweep(rows, args)


def write_sweep(rows: list[dict[str, Any]], args: argparse.Namespace) -> int:
    """``sweep.json``, ``SWEEP.md`` and ``success_vs_delay.png`` under ``--out``."""
    args.out.mkdir(parents=True, exist_ok=True)
    md = markdown(rows, args)
    (args.out / "sweep.json").write_text(json.dumps({"cells": rows}, indent=2))
    (args.out / "SWEEP.md").write_text(md)
    plot(rows, args.out / "success_vs_delay.png", f"{args.task} ({args.split})")
    print(md)
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
