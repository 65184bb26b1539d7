"""``gendp-robot check``: devices, their settings, measured camera rates and control-loop jitter."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from gendp_robot.control_loop import LoopTiming, RateLoop
from gendp_robot.hardware import Hardware


def measure_control_loop(rig, rate_hz: float, seconds: float) -> LoopTiming:
    """Hold the puppets at their present pose at ``rate_hz``: one sync read + one sync write
    per arm per tick, the same bus traffic as execution."""
    hold = rig.read_puppets()

    def tick(_t_ns: int, _k: int) -> None:
        rig.read_puppets()
        rig.write_puppets(hold)

    loop = RateLoop(rate_hz, tick)
    loop.run(seconds)
    return loop.timing()


SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")
MAX_LATENCY_TIMER_MS = 1


def latency_timer_ms(port: str, sysfs: Path = SYSFS_USB_SERIAL) -> tuple[int | None, Path]:
    """The FTDI latency timer (ms) of a serial port (``/dev/ttyDXL_x`` symlinks resolved),
    or None if the sysfs file does not exist (not an FTDI adapter, or no such port)."""
    tty = Path(port).resolve().name
    path = Path(sysfs) / tty / "latency_timer"
    try:
        return int(path.read_text().strip()), path
    except (OSError, ValueError):
        return None, path


def latency_fix(port: str, path: Path, value: int) -> str:
    return (
        f"{port}: FTDI latency timer is {value} ms (> {MAX_LATENCY_TIMER_MS} ms): every read "
        f"waits that long and two reads per tick miss the 20 ms control period. Fix now: "
        f"`echo 1 | sudo tee {path}`; for good, ALOHA's udev rule: "
        'SUBSYSTEM=="tty", ATTRS{serial}=="<U2D2 serial>", ATTR{device/latency_timer}="1", '
        'SYMLINK+="ttyDXL_puppet_left" in /etc/udev/rules.d/99-fixed-interbotix-udev.rules'
    )


def check_latency_timers(hw: Hardware, sysfs: Path = SYSFS_USB_SERIAL) -> tuple[dict, list[str]]:
    """Port -> latency timer (ms) and the failures (each with its fix)."""
    timers: dict[str, float | None] = {}
    failures = []
    for a in hw.config.arms:
        for chain in (a.puppet, a.leader):
            if chain is None:
                continue
            if hw.fake_network is not None:
                fake = hw.fake_network.chains[chain.port]
                value, path = fake.latency_timer_ms, Path(f"<fake {chain.port}>")
            else:
                value, path = latency_timer_ms(chain.port, sysfs)
            timers[chain.port] = value
            if value is not None and value > MAX_LATENCY_TIMER_MS:
                failures.append(latency_fix(chain.port, path, int(value)))
    return timers, failures


def run_check(
    hw: Hardware,
    seconds: float = 3.0,
    out_json: Path | None = None,
    sysfs: Path = SYSFS_USB_SERIAL,
) -> dict:
    cfg = hw.config
    report: dict = {"robot_id": cfg.robot_id, "cameras": [], "arms": [], "failures": []}
    timers, failures = check_latency_timers(hw, sysfs)
    report["latency_timer_ms"] = timers
    report["failures"] += failures
    if hw.fake_network is not None:
        report["bus_model"] = sorted({c.latency_model() for c in hw.fake_network.chains.values()})
    devices = {d.serial: d for d in hw.camera_driver.devices()}
    report["camera_devices"] = [asdict(d) for d in devices.values()]
    if hw.fake_network is None:
        from serial.tools import list_ports

        report["serial_ports"] = [f"{p.device} ({p.description})" for p in list_ports.comports()]
    else:
        report["serial_ports"] = [f"{port} (fake chain)" for port in hw.fake_network.chains]
    cams = hw.cameras()
    cams.start()
    rig = hw.arms()
    rig.connect()
    try:
        timing = measure_control_loop(rig, cfg.control.rate_hz, seconds)
        for cap in cams.captures:
            st = cap.stats()
            report["cameras"].append(
                {
                    "name": cap.name,
                    "serial": cap.config.serial,
                    "device": devices[cap.config.serial].name,
                    "requested": f"{cap.config.width}x{cap.config.height}@{cap.config.fps}",
                    "rate_hz": round(st.rate_hz, 2),
                    "frames": st.frames,
                    "dropped": st.dropped,
                    "latency_ms_p50": round(st.latency_ms_p50, 2),
                    "frame_age_ms": round(st.frame_age_ms, 1),
                    "reconnects": st.reconnects,
                    "settings": st.settings,
                    "K": np.round(cap.intrinsics.K, 2).tolist(),
                }
            )
        for arm in rig.puppets + rig.leaders:
            role = "puppet" if arm in rig.puppets else "leader"
            report["arms"].append(
                {"name": arm.name, "role": role, "port": arm.bus.port_name, **arm.settings()}
            )
    finally:
        cams.stop()
        rig.close()
    report["control_loop"] = asdict(timing)
    report["control_loop"]["rate_requested_hz"] = cfg.control.rate_hz
    report["measured_s"] = seconds
    report["time"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(report, indent=2, default=str))
    return report


def format_report(report: dict) -> str:
    lines = [f"robot {report['robot_id']}", "serial ports: " + ", ".join(report["serial_ports"])]
    for model in report.get("bus_model", []):
        lines.append(f"latency model: {model}")
    lines.append(
        "latency timers: "
        + ", ".join(
            f"{p} {'?' if v is None else f'{v:g} ms'}"
            for p, v in report["latency_timer_ms"].items()
        )
    )
    lines.append("cameras:")
    for c in report["cameras"]:
        s = c["settings"]
        lines.append(
            f"  {c['name']:<10} {c['serial']:<14} {c['device']:<30} {c['requested']:<12} "
            f"measured {c['rate_hz']:6.2f} fps, frame age {c['frame_age_ms']} ms, "
            f"{c['dropped']} dropped, latency p50 {c['latency_ms_p50']} ms, "
            f"{c['reconnects']} reconnects"
        )
        lines.append("      " + ", ".join(f"{k}={v}" for k, v in s.items()))
    lines.append("arms:")
    for a in report["arms"]:
        models = ", ".join(f"{i}:{m}" for i, m in a["models"].items())
        modes = ", ".join(f"{i}:{m}" for i, m in a["operating_modes"].items())
        lines.append(f"  {a['name']:<6} {a['role']:<7} {a['port']:<28} torque {a['torque']}")
        lines.append(f"      models {models}")
        lines.append(f"      operating modes {modes}  (3 position, 5 current-based position)")
        drive = ", ".join(f"{i}:{m}" for i, m in a["drive_modes"].items())
        lines.append(f"      drive modes {drive}; shadow Secondary IDs {a['secondary_ids']}")
        lines.append(f"      hardware errors {a['hardware_errors'] or 'none'}")
    t = report["control_loop"]
    lines.append(
        f"control loop at {t['rate_requested_hz']:.0f} Hz for {report['measured_s']} s: "
        f"{t['rate_hz']:.2f} Hz, {t['ticks']} ticks, {t['overruns']} overruns"
    )
    lines.append(f"  start jitter  p50 {t['late_p50_ms']:.3f} ms  p99 {t['late_p99_ms']:.3f} ms")
    lines.append(
        f"  period error  p50 {t['period_err_p50_ms']:.3f} ms  p99 {t['period_err_p99_ms']:.3f} ms"
    )
    lines.append(f"  tick time     p50 {t['tick_p50_ms']:.3f} ms  p99 {t['tick_p99_ms']:.3f} ms")
    for f in report["failures"]:
        lines.append(f"FAIL {f}")
    lines.append("check: " + ("FAILED" if report["failures"] else "ok"))
    return "\n".join(lines)
