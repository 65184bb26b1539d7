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
