"""Run every benchmark and write one Markdown report with plots.

    .venv/bin/python bench/run_all.py [--device cuda] [--quick] [--only fields serve ...]

Each benchmark prints its own table and writes JSON to reports/bench/<name>.json; this
script runs them one after another (never in parallel: the numbers would disturb each
other), keeps their printed tables, and plots every (median, p90) pair found in their
JSON as a bar chart. The report names the machine it ran on.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "reports" / "bench"

# name -> (script, quick args, full args); "{device}" is replaced by --device.
BENCHES: dict[str, tuple[str, list[str], list[str]]] = {
    "codec": ("codec.py", ["--runs", "10", "--store-frames", "5"], []),
    "fields": (
        "fields.py",
        ["--device", "{device}", "--reps", "5", "--backbones", "rgb", "dinov2-small"],
        ["--device", "{device}"],
    ),
    "policy": (
        "policy.py",
        [
            "--device",
            "{device}",
            "--presets",
            "tiny",
            "small",
            "--runs",
            "10",
            "--train-steps",
            "5",
        ],
        ["--device", "{device}"],
    ),
    "serve": ("serve.py", ["--steps", "10", "--robots", "1", "2", "4"], []),
    "serve_grpc": ("serve_grpc.py", ["--steps", "15", "--warmup", "3"], []),
    "sim": ("sim.py", ["--repeats", "5"], []),
    "client_roundtrip": ("client_roundtrip.py", ["--runs", "15"], []),
    "tls": ("tls.py", ["--runs", "100"], []),
    "robot_control_loop": ("robot_control_loop.py", ["--runs", "2", "--seconds", "2"], []),
    "viewer_throughput": ("viewer_throughput.py", ["--runs", "10"], []),
    "failover": ("failover.py", ["--kills", "5"], []),
}


def machine() -> dict[str, Any]:
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
    }
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        info["load_avg_1m"] = os.getloadavg()[0]
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


def latency_pairs(node: Any, path: str = "") -> list[tuple[str, float, float]]:
    """Every {"median_ms": m, "p90_ms": p} in a JSON tree, with its dotted path."""
    out: list[tuple[str, float, float]] = []
    if isinstance(node, dict):
        if isinstance(node.get("median_ms"), (int, float)):
            out.append((path or "value", float(node["median_ms"]), float(node.get("p90_ms", 0.0))))
        for k, v in node.items():
            if k not in ("median_ms", "p90_ms"):
                out.extend(latency_pairs(v, f"{path}.{k}" if path else str(k)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.extend(latency_pairs(v, f"{path}[{i}]"))
    return out


def plot(name: str, pairs: list[tuple[str, float, float]]) -> Path | None:
    if not pairs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = pairs[:40]
    labels = [p[0][-60:] for p in pairs]
    fig, ax = plt.subplots(figsize=(9, 0.32 * len(pairs) + 1.2))
    y = range(len(pairs))
    ax.barh([i + 0.2 for i in y], [p[2] for p in pairs], height=0.4, label="p90", color="#f4a261")
    ax.barh(
        [i - 0.2 for i in y], [p[1] for p in pairs], height=0.4, label="median", color="#2a9d8f"
    )
    ax.set_yticks(list(y), labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("ms (log scale)")
    ax.set_title(name)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path = OUT / f"{name}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="few repetitions (minutes, not an hour)")
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHES))
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per benchmark")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    names = args.only or list(BENCHES)
    sections: list[str] = []
    for name in names:
        script, quick, full = BENCHES[name]
        if not (ROOT / "bench" / script).is_file():
            sections.append(f"## {name}\n\n`bench/{script}` is not present.\n")
            continue
        extra = [a.replace("{device}", args.device) for a in (quick if args.quick else full)]
        cmd = [sys.executable, str(ROOT / "bench" / script), *extra]
        print(f"[bench] {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.monotonic()
        try:
            proc = subprocess.run(
                cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.timeout, check=False
            )
            text, rc = (
                proc.stdout + ("\n" + proc.stderr[-3000:] if proc.returncode else ""),
                proc.returncode,
            )
        except subprocess.TimeoutExpired:
            text, rc = f"timed out after {args.timeout:.0f} s", -1
        wall = time.monotonic() - t0
        (OUT / f"{name}.log").write_text(text)
        print(text[-4000:], flush=True)
        body = (
            f"## {name}\n\n`{' '.join(['bench/' + script, *extra])}` — exit {rc}, {wall:.0f} s\n\n"
        )
        body += "```\n" + text.strip()[-6000:] + "\n```\n"
        js = OUT / f"{name}.json"
        if rc == 0 and js.is_file():
            png = plot(name, latency_pairs(json.loads(js.read_text())))
            if png:
                body += f"\n![{name}]({png.name})\n"
        sections.append(body)
    m = machine()
    head = "# Benchmark report\n\n" + "\n".join(f"- **{k}**: {v}" for k, v in m.items())
    head += f"\n- **date**: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    head += f"\n- **mode**: {'quick' if args.quick else 'full'}, device {args.device}\n\n"
    (OUT / "REPORT.md").write_text(head + "\n".join(sections))
    print(f"[bench] wrote {OUT / 'REPORT.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
