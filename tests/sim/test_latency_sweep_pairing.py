"""`scripts/latency_sweep.py`'s paired comparison of two cells on the same seeds: read from
the eval's per-episode lines, counted per seed, tested with the exact McNemar test."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _sweep():
    spec = importlib.util.spec_from_file_location(
        "latency_sweep", ROOT / "scripts/latency_sweep.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _log(path: Path, outcomes: dict[int, bool]) -> Path:
    lines = ["progress: starting", "not json {"]
    lines += [json.dumps({"seed": s, "success": ok, "mode": "async"}) for s, ok in outcomes.items()]
    lines.append(json.dumps({"summary": True}))  # a JSON line that is not an episode
    path.write_text("\n".join(lines) + "\n")
    return path


def test_paired_counts_and_mcnemar(tmp_path: Path) -> None:
    sw = _sweep()
    rtc = {s: s % 10 < 7 for s in range(1000, 1040)}  # 28/40
    latest = {s: s % 10 < 4 for s in range(1000, 1040)}  # 16/40, a subset of rtc's
    latest[1039] = True  # one seed only latest succeeds on
    a = sw.per_seed(_log(tmp_path / "rtc.log", rtc))
    b = sw.per_seed(_log(tmp_path / "latest.log", {**latest, 2000: True}))
    assert len(a) == 40 and a["1000"] is True and a["1009"] is False
    c = sw.paired(a, b)
    assert c["n"] == 40  # seed 2000 ran in one cell only: left out
    assert (c["both"], c["a_only"], c["b_only"]) == (16, 12, 1)
    assert c["neither"] == 40 - 16 - 12 - 1
    assert c["difference_points"] == pytest.approx(100 * 11 / 40)
    lo, hi = c["difference_ci95_points"]
    assert lo < c["difference_points"] < hi and lo > 0
    # exact two-sided binomial on 12 of 13 discordant seeds
    assert c["mcnemar_p"] == pytest.approx(2 * (1 + 13) / 2**13)
    rows = [
        {"mode": "latest", "inject_delay_ms": 200.0, "per_seed": b},
        {"mode": "rtc", "inject_delay_ms": 200.0, "per_seed": a},
        {"mode": "rtc", "inject_delay_ms": 100.0, "per_seed": a},  # no latest at 100 ms
    ]
    table = sw.paired_lines(rows)
    assert sum(line.startswith("| rtc vs latest | 200 |") for line in table) == 1
    assert not any("| 100 |" in line for line in table)
    assert rows[1]["paired_with_latest"]["a_only"] == 12


def test_async_cells_pair_with_sync_and_sweeps_combine(tmp_path: Path) -> None:
    sw = _sweep()
    sync = {str(s): s % 10 < 6 for s in range(1000, 1020)}  # 12/20
    rtc = {str(s): s % 10 < 5 for s in range(1000, 1020)}  # 10/20, a subset of sync's
    rows = [
        {"mode": "sync", "inject_delay_ms": 0.0, "per_seed": sync},
        {"mode": "rtc", "inject_delay_ms": 200.0, "per_seed": rtc},
    ]
    table = sw.paired_lines(rows)
    (vs_sync,) = [line for line in table if line.startswith("| rtc vs sync +0 | 200 |")]
    assert "| 20 | 10 | 0 | 2 | 8 | -10.0 " in vs_sync
    assert not any(line.startswith("| sync vs") for line in table)
    # two sweep folders merged into one table without running anything
    for name, r in (("a", rows[0]), ("b", rows[1])):
        cell = {
            **r,
            "cell": name,
            "success": {"successes": 1, "n": 20, "rate": 0.05, "ci95": [0.0, 0.2]},
            "gendp_criterion": {"successes": 1, "n": 20, "rate": 0.05, "ci95": [0.0, 0.2]},
        }
        (tmp_path / name).mkdir()
        (tmp_path / name / "sweep.json").write_text(json.dumps({"cells": [cell]}))
    out = tmp_path / "both"
    rc = sw.main(["--task", "insert_pencil", "--combine", str(tmp_path / "a"),
                  str(tmp_path / "b"), "--out", str(out)])  # fmt: skip
    assert rc == 0
    md = (out / "SWEEP.md").read_text()
    assert "Cells merged from" in md and "| rtc vs sync +0 | 200 |" in md
    merged = json.loads((out / "sweep.json").read_text())["cells"]
    assert [c["from"] for c in merged] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert (out / "success_vs_delay.png").is_file()
