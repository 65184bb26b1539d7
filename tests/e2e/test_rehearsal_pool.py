"""scripts/rehearsal_pool.py: several rehearsal_compare runs' evaluations pooled per
source, store and evaluation, a linked evaluation counted once."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def write_eval(run: Path, source: str, kind: str, strict: int, gendp: int, n: int = 20) -> None:
    d = run / f"eval-{source}-{kind}"
    d.mkdir(parents=True)
    table = {
        "success": {"n": n, "successes": strict},
        "gendp_criterion": {"n": n, "successes": gendp},
    }
    (d / "success.json").write_text(json.dumps(table))


def make_run(run: Path, seed: int | None) -> None:
    run.mkdir()
    if seed is not None:
        (run / "train_config.yaml").write_text(json.dumps({"seed": seed}))


def test_pool_counts_each_training_once(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    make_run(a, None)  # before --train-seed: seed 0
    (a / "rig").mkdir()
    (a / "sim_collect.zarr").mkdir()
    write_eval(a, "rig", "sim-sync", 7, 15)
    write_eval(a, "sim", "sim-sync", 15, 20)
    write_eval(a, "rig", "robot", 1, 9)
    make_run(b, 1)  # the rig's store and the sim's evaluation linked from a
    (b / "rig").symlink_to(a / "rig")
    (b / "eval-sim-sim-sync").symlink_to(a / "eval-sim-sim-sync")
    write_eval(b, "rig", "sim-sync", 11, 18)
    make_run(c, 1)  # another training of a's sim store
    (c / "sim_collect.zarr").symlink_to(a / "sim_collect.zarr")
    write_eval(c, "sim", "sim-sync", 10, 19)
    write_eval(c, "ckpt", "robot", 3, 4)  # a checkpoint as it is: no training source
    out = tmp_path / "pooled"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "rehearsal_pool.py"), str(a), str(b), str(c),
         "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads((out / "pooled.json").read_text())
    rows = {(r["source"], r["eval"]): r for r in result["rows"]}
    assert set(rows) == {("rig", "sim-sync"), ("rig", "robot"), ("sim", "sim-sync")}
    rig = rows[("rig", "sim-sync")]
    assert [(e["seed"], e["strict"]) for e in rig["trainings"]] == [(0, [7, 20]), (1, [11, 20])]
    assert rig["strict"]["successes"] == 18 and rig["strict"]["n"] == 40
    assert rig["store"].endswith("a/rig")
    sim = rows[("sim", "sim-sync")]
    assert [e["seed"] for e in sim["trainings"]] == [0, 1]  # a's once, though b links it
    assert sim["strict"]["successes"] == 25 and sim["gendp"]["successes"] == 39
    assert sim["store"].endswith("a/sim_collect.zarr")
    lo, hi = sim["strict"]["ci95"]
    assert 0.46 < lo < 0.48 and 0.75 < hi < 0.77  # Wilson, 25/40
    (cmp,) = [c for c in result["comparisons"] if c["eval"] == "sim-sync"]
    assert cmp["strict"] == {"rig_within_sim": False, "each_within_other": False}  # 45% < 47%
    assert cmp["gendp"]["rig_within_sim"] is False  # 33/40 = 82% below 39/40's 87-100%
    md = (out / "POOLED.md").read_text()
    assert "| rig |" in md and "7/20 (0), 11/20 (1)" in md and "45% (18/40" in md


def test_pool_names_a_missing_folder(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "rehearsal_pool.py"), str(tmp_path / "nope"),
         "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0 and "nope" in proc.stderr
