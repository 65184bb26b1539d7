"""The config file and the ``gendp-robot check --fake`` command."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from gendp_robot import cli
from gendp_robot.config import RobotConfig, fake_config
from pydantic import ValidationError


def test_config_round_trip_and_errors_name_the_field(tmp_path: Path) -> None:
    cfg = fake_config()
    cfg.calibration_file = Path("cal.yaml")
    path = tmp_path / "robot.yaml"
    cfg.dump(path)
    loaded = RobotConfig.load(path)
    assert loaded.cameras == cfg.cameras and loaded.arms == cfg.arms
    assert loaded.calibration_file == tmp_path / "cal.yaml"  # relative to the config file
    assert (
        loaded.cameras[0].color.exposure == 200
        and loaded.cameras[0].depth.visual_preset == "high_density"
    )
    bad = cfg.model_dump(mode="json")
    bad["cameras"][1]["serial"] = bad["cameras"][0]["serial"]
    with pytest.raises(ValidationError, match="duplicate serial"):
        RobotConfig.model_validate(bad)
    bad = cfg.model_dump(mode="json")
    bad["arms"][0]["puppet"]["ids"] = [1, 2, 3]
    with pytest.raises(ValidationError, match="ids"):
        RobotConfig.model_validate(bad)
    bad = cfg.model_dump(mode="json")
    bad["cameras"][0]["exposure"] = 100  # belongs under color:
    with pytest.raises(ValidationError, match="exposure"):
        RobotConfig.model_validate(bad)


def test_check_fake_prints_devices_settings_rates_and_jitter(tmp_path: Path, capsys) -> None:
    out = tmp_path / "check.json"
    assert cli.main(["--fake", "check", "--seconds", "1.5", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "FAKE00000000" in text and "white_balance=2800.0" in text and "high_density" in text
    assert "start jitter  p50" in text and "p99" in text
    assert "1:3, 2:3, 4:3, 6:3, 7:3, 8:3, 9:5" in text  # puppet operating modes
    report = json.loads(out.read_text())
    loop = report["control_loop"]
    assert loop["ticks"] > 40 and loop["late_p99_ms"] >= loop["late_p50_ms"] >= 0
    assert all(c["frames"] > 10 for c in report["cameras"])
    assert {a["role"] for a in report["arms"]} == {"puppet", "leader"}
