"""The main job (`make demo` = scripts/demo.py) end to end at toy size: every step runs
as a subprocess exactly as in the full demo (collect, references, train, serve over
zenoh, evaluate seen and unseen, pictures, report), only smaller."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_script_arguments_name_what_is_wrong(tmp_path: Path) -> None:
    """demo.py --channels and rehearsal_compare.py --evals parse what their help says;
    ablation.py's oracle refuses a demo whose channels are not the ones it codes."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import ablation
        import demo
        import rehearsal_compare as rc
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    assert demo.parse_channels("pencil, tip=pencil_tip,") == {
        "pencil": "pencil",
        "tip": "pencil_tip",
    }
    with pytest.raises(Exception, match="no channel"):
        demo.parse_channels(" , ")
    assert rc.parse_kind("robot") == ("robot", None)
    assert rc.parse_kind("robot-rtc") == ("robot", "rtc")
    assert rc.parse_kind("sim-async-inpaint") == ("sim-async", "inpaint")
    assert rc.server_args("robot-rtc") == ["--prefix-mode", "rtc"]
    assert rc.server_args("sim-async-inpaint") == rc.server_args("sim-sync") == []
    # below real time the rig's capture stamps are simulated: the frame-age check widens
    assert rc.server_args("robot", 0.2) == ["--max-obs-age-s", str(rc.WIDE_OBS_AGE_S)]
    assert rc.server_args("robot-rtc", 0.5)[:2] == ["--prefix-mode", "rtc"]
    with pytest.raises(ValueError, match="real-time"):
        rc.parse_kind("sim-sync-rtc")
    with pytest.raises(ValueError, match="robot-fast: EVAL in"):
        rc.parse_kind("robot-fast")
    picks = {"pencil": {}, "sharpener": {}}
    (tmp_path / "reference_picks.json").write_text(json.dumps(picks))
    ablation.oracle_channels_match(tmp_path, "insert_pencil")
    picks["sharpener_hole"] = {}
    (tmp_path / "reference_picks.json").write_text(json.dumps(picks))
    with pytest.raises(SystemExit, match="sharpener_hole"):
        ablation.oracle_channels_match(tmp_path, "insert_pencil")
    # a run that reuses the default names for other parts: its channels.json says so
    (tmp_path / "channels.json").write_text(
        json.dumps({"pencil": "pencil_tip", "sharpener": "sharpener_hole"})
    )
    with pytest.raises(SystemExit, match="pencil_tip"):
        ablation.oracle_channels_match(tmp_path, "insert_pencil")
    (tmp_path / "channels.json").write_text(
        json.dumps({"sharpener": "sharpener", "pencil": "pencil"})
    )
    ablation.oracle_channels_match(tmp_path, "insert_pencil")


def test_rehearsal_compare_motion_stats_recover_known_motion() -> None:
    """rehearsal_compare's demonstration figures on takes built with a known start spread,
    a state two steps behind its action and five still steps at the end."""
    import numpy as np

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import rehearsal_compare as rc
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(40):
        start = rng.uniform(-0.03, 0.03, 6)
        t = np.linspace(0.0, 1.0, 95)[:, None]
        arm = start + np.sin(3 * t * np.arange(1, 7))  # moving every step
        arm = np.concatenate([arm, np.repeat(arm[-1:], 5, axis=0)])  # then still
        a = np.concatenate([arm, np.ones((100, 1))], axis=1)
        q = np.concatenate([np.repeat(a[:1], 2, axis=0), a[:-2]])  # two steps behind
        episodes.append((a, q))
    m = rc.motion_stats(episodes)
    assert m["episodes"] == 40 and m["length_mean"] == 100
    assert m["state_lag_steps"] == 2 and m["still_end_steps"] == 5
    assert 0.015 < m["start_spread_rad"] < 0.022  # uniform +-0.03: std 0.0173
    same_start = [(a - a[0] + episodes[0][0][0], q - q[0] + episodes[0][0][0]) for a, q in episodes]
    assert rc.motion_stats(same_start)["start_spread_rad"] < 1e-12
    # two stores' takes of the same instances: the grasp at the same place, the release
    # 2 mm further along x in the first (the second closes its gripper 3 steps later)
    pairs = []
    for k in range(10):
        grip = np.ones(100)
        grip[30:70] = 0.0
        ee = rng.normal(0.0, 0.1, (100, 3))
        a = np.concatenate([np.zeros((100, 6)), grip[:, None]], axis=1)
        b = np.roll(a, 3, axis=0)
        ee_b = np.roll(ee, 3, axis=0)
        ee_a = ee.copy()
        ee_a[70] += [0.002, 0.0, 0.001 * (k % 2)]
        pairs.append((a, ee_a, b, ee_b))
    assert rc.grasp_and_release(pairs[0][0]) == (30, 70)
    p = rc.place_offsets(pairs)
    assert p["pairs"] == 10
    assert np.allclose(p["grasp"]["mean_mm"], 0) and np.allclose(p["grasp"]["std_mm"], 0)
    assert np.allclose(p["release"]["mean_mm"], [2.0, 0.0, 0.5])
    assert np.allclose(p["release"]["std_mm"], [0.0, 0.0, 0.5])
    with pytest.raises(ValueError, match="never closes"):
        rc.grasp_and_release(np.ones((5, 7)))
    # the report's tables
    table = rc.section("Motion", ["source", "lag"], [["rig", "1 steps"]])
    assert table == ["", "## Motion", "", "| source | lag |", "| --- | --- |", "| rig | 1 steps |"]


# About 4 min alone on 2 cores; a box with both cores busy can take three times that.
@pytest.mark.timeout(1800)
def test_demo_runs_end_to_end_and_writes_its_report(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    cmd = [
        sys.executable, str(ROOT / "scripts" / "demo.py"),
        "--episodes", "2", "--eval-episodes", "1", "--train-steps", "6",
        "--train-minutes", "2", "--width", "160", "--height", "120",
        "--num-points", "128", "--gripper-points", "16", "--workers", "1",
        "--async-episodes", "1", "--backbone-steps", "30", "--calibrate", "--out", str(out),
        "--translate-m", "0", "0", "0.02",
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1700)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["tables"]) == {"seen", "unseen"}
    for table in summary["tables"].values():
        assert table["episodes"] == 1
        assert set(table["milestones"]) == {"lifted", "upright", "in_hole", "released"}
        assert table["check"].startswith("strict")
        assert table["success"]["n"] == 1 and len(table["success"]["ci95"]) == 2
        assert len(table["per_episode"]) == 1
    assert summary["latency"]["policy"]["count"] >= 2  # chunks really came from the server
    assert summary["async"]["mode"] == "async" and summary["async"]["episodes"] == 1
    assert summary["async"]["async"]["chunks"] >= 1
    report = (out / "REPORT.md").read_text()
    backbone = next(line for line in report.splitlines() if line.startswith("- backbone:"))
    ckpt = out / "train" / "checkpoint"
    if "**learned** backbone" in backbone:  # no DINOv2 weights here: said plainly
        assert "not available" in backbone, backbone
        # trained on the run's own labelled demonstrations, carried inside the checkpoint
        training = json.loads((out / "backbone" / "training.json").read_text())
        assert training["meta"]["training"]["split"] == "train"
        assert "eval_metrics" in training and training["eval_metrics"]["split"] == "test"
        fields = json.loads((ckpt / "config.json").read_text())["fields"]
        assert fields["backbone"] == {**fields["backbone"], "kind": "learned", "model": "backbone"}
        assert (ckpt / "backbone" / "descriptor.safetensors").is_file()
        picks = json.loads((out / "reference_picks.json").read_text())
        assert set(picks) == {"pencil", "sharpener"}
        channels = json.loads((out / "channels.json").read_text())
        assert channels == {"pencil": "pencil", "sharpener": "sharpener"}
        assert all(not Path(img).is_absolute() for p in picks.values() for img in p)
        # the training config names its files relative to the report (a committed report
        # names no machine's folders), and gendp-train found them beside it
        train_cfg = json.loads((out / "train_config.yaml").read_text())
        assert train_cfg["references"] == "references"
        assert train_cfg["fields"]["backbone"]["model"] == "backbone"
        # each channel calibrated on the run's own labelled demonstrations, and the
        # checkpoint carries the constants it was trained with
        meta = json.loads((ckpt / "config.json").read_text())["references"]["metadata"]
        assert set(meta["calibration"]["channels"]) == {"pencil", "sharpener"}
        assert (out / "references" / "calibration.png").is_file()
    else:
        assert backbone.startswith("- backbone: DINOv2 weights `"), backbone
    for needle in ("## Success", "| seen | strict | 1 |",
                   "- semantic channels: `pencil` (pencil), `sharpener` (sharpener)", "| unseen | gendp_criterion | 1 |",
                   "Wilson 95%", "Where episodes stop", "| seen | released | 1 |",
                   "## Asynchronous evaluation (seen)", "| sync (same 1 seeds) | strict | 1 |",
                   "| async | strict | 1 |",
                   "loss_curve.png", "## Latency", "## Wall time per step"):  # fmt: skip
        assert needle in report, needle
    assert (out / "eval-seen" / "rollouts.gif").stat().st_size > 0
    assert list((out / "fields").glob("*.png"))
    assert (ckpt / "model.safetensors").exists()
    # the translation augmentation reached the training, its normalizer and the report
    ckpt_cfg = json.loads((ckpt / "config.json").read_text())
    assert ckpt_cfg["training"]["config"]["augment"]["translate_m"] == [0.0, 0.0, 0.02]
    assert "translation augmentation +-(0, 0, 0.02) m" in report
    from gendp_protocols.episodes import EpisodeStore

    store = EpisodeStore(out / "demos.zarr", mode="r")
    eps = store.episodes()
    split = json.loads((out / "train" / "train_state" / "state.json").read_text())["split"]
    z = np.concatenate([store.actions(eps[i].index)[:, 2] for i in split["train"]])
    assert ckpt_cfg["normalizer"]["input_max"][2] == pytest.approx(z.max() + 0.02, abs=1e-5)
    assert ckpt_cfg["normalizer"]["input_min"][2] == pytest.approx(z.min() - 0.02, abs=1e-5)
    # rehearsal_compare reads the demo's render size from its demonstrations
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import rehearsal_compare as rc
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    assert rc.demo_pixels(out) == 160 * 120
    assert rc.demo_pixels(tmp_path / "no-demo") == 320 * 240  # the demo script's default
    # the ablation (scripts/ablation.py) on this demo's demonstrations: xyz-only, rgb and
    # the privileged oracle retrained for the same steps, learned taken from the demo
    abl = tmp_path / "ablation"
    cmd = [
        sys.executable, str(ROOT / "scripts" / "ablation.py"), "--demo", str(out),
        "--steps", str(json.loads((out / "train" / "metrics.json").read_text())["step"]),
        "--eval-episodes", "1", "--variants", "xyz", "rgb", "learned", "oracle", "--reuse-learned",
        "--out", str(abl),
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = json.loads((abl / "ablation.json").read_text())["rows"]
    assert list(rows) == ["xyz", "rgb", "learned", "oracle"]
    for row in rows.values():
        assert {s: t["success"]["n"] for s, t in row["tables"].items()} == {"seen": 1, "unseen": 1}
    xyz = json.loads((abl / "xyz" / "train" / "checkpoint" / "config.json").read_text())
    rgb = json.loads((abl / "rgb" / "train" / "checkpoint" / "config.json").read_text())
    assert xyz["policy"]["num_fields"] == 0 and xyz.get("references") in (None, {})
    assert rgb["policy"]["num_fields"] == 2 and rgb["fields"]["backbone"]["kind"] == "rgb"
    # the oracle trained on coded part labels and was evaluated on them
    assert all(t.get("oracle_images") for t in rows["oracle"]["tables"].values())
    assert not any(t.get("oracle_images") for t in rows["xyz"]["tables"].values())
    oracle = json.loads((abl / "oracle" / "train" / "checkpoint" / "config.json").read_text())
    assert oracle["policy"]["num_fields"] == 2 and oracle["references"]["descriptor_space"] == (
        "rgb-centred"
    )
    md = (abl / "ABLATION.md").read_text()
    assert "| xyz |" in md and "| oracle |" in md and "Wilson" in md
