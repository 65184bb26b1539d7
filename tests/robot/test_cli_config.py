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


def test_latency_timer_read_through_the_port_symlink(tmp_path: Path) -> None:
    from gendp_robot.check import latency_fix, latency_timer_ms

    dev = tmp_path / "dev"
    dev.mkdir()
    (dev / "ttyUSB3").write_text("")
    (dev / "ttyDXL_puppet_left").symlink_to(dev / "ttyUSB3")
    sysfs = tmp_path / "sys"
    (sysfs / "ttyUSB3").mkdir(parents=True)
    (sysfs / "ttyUSB3" / "latency_timer").write_text("16\n")
    value, path = latency_timer_ms(str(dev / "ttyDXL_puppet_left"), sysfs)
    assert value == 16 and path == sysfs / "ttyUSB3" / "latency_timer"
    fix = latency_fix("/dev/ttyDXL_puppet_left", path, value)
    assert f"echo 1 | sudo tee {path}" in fix and 'ATTR{device/latency_timer}="1"' in fix
    assert latency_timer_ms(str(dev / "missing"), sysfs)[0] is None


def test_fake_check_fails_on_default_ftdi_latency_and_reports_the_model(capsys) -> None:
    assert cli.main(["--fake", "--fake-latency-timer-ms", "16", "check", "--seconds", "0.5"]) == 1
    text = capsys.readouterr().out
    assert "latency model: fake U2D2: 10.0 us per byte each way" in text
    assert "FTDI latency timer 16 ms per reply" in text
    assert "FAIL fake://puppet_left: FTDI latency timer is 16 ms" in text
    assert "check: FAILED" in text
    # 16 ms per read: puppet + leader reads of 2 arms take far more than the 20 ms tick
    tick = float(text.split("tick time     p50 ")[1].split(" ms")[0])
    assert tick > 20.0
