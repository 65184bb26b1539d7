"""The main job, end to end on one machine: demos -> training -> server -> closed-loop eval.

    make demo                      # insert_pencil: sized for 2 CPU cores and ~30 minutes
    make demo DEMO_ARGS="--task hang_mug"   # ~35 minutes there (240-step episodes)
    make demo DEMO_ARGS="--help"

1. collect scripted-expert demonstrations in SAPIEN (``gendp-sim collect``),
2. train the ``learned`` descriptor backbone on the demonstrations' part labels
   (``gendp-fields train-backbone``; skipped when DINOv2 weights are available), and make
   reference descriptors in the first demo frame at pixels picked from the simulator's part
   labels (``gendp-fields make-references``), then each channel calibrated on the
   demonstrations' labels (``gendp-fields calibrate-references``; ``--no-calibrate``
   skips it),
3. train a small policy on semantic fields (``gendp-train``),
4. start the policy server (``gendp-server serve``) on a loopback zenoh endpoint,
5. evaluate closed loop through the sim bridge on seen and unseen instances
   (``gendp-sim eval``), over zenoh, exactly as a robot would talk to the server (the two
   splits run at once, as two robots of the same server),
6. write a report directory: success table, rollout GIFs, semantic-field pictures, loss
   curve, latency breakdown (``REPORT.md`` links them all).

The backbone is DINOv2 when its weights are available (a hub id in the local cache or a
local directory); otherwise the demo says so and trains the ``learned`` backbone, a small
dense descriptor network, on the part labels of its own train-split demonstrations (it
never sees an unseen instance). ``--backbone rgb`` (pixel colour) is the weight-free,
training-free option; it tells parts apart little better than chance.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def log(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run(
    cmd: list[str],
    step: str,
    timings: dict[str, float],
    env: dict | None = None,
    cwd: Path = ROOT,
) -> None:
    """Run a command with its output streaming through; fail loudly on error."""
    log(f"{step}: {' '.join(cmd)}")
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=cwd, env=env, check=False)
    timings[step] = time.monotonic() - t0
    if proc.returncode != 0:
        raise SystemExit(f"[demo] step '{step}' failed with exit code {proc.returncode}")
    log(f"{step}: done in {timings[step]:.0f} s")


def run_concurrently(
    cmds: dict[str, list[str]], out: Path, step: str, timings: dict[str, float], env: dict
) -> None:
    """Run several commands at once, each logging to ``out/<step>-<name>.log``; show the
    per-episode lines as they come and fail loudly if any command fails."""
    t0 = time.monotonic()
    procs, logs, readers = {}, {}, {}
    for name, cmd in cmds.items():
        logs[name] = out / f"{step}-{name}.log"
        log(f"{step} {name}: {' '.join(cmd)} (log {logs[name]})")
        fh = logs[name].open("w")
        procs[name] = (
            subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT),
            fh,
        )
        readers[name] = logs[name].open(errors="replace")
    partial = {name: "" for name in cmds}
    while True:
        done = all(p.poll() is not None for p, _ in procs.values())
        for name, reader in readers.items():  # only what was written since the last pass
            *lines, partial[name] = (partial[name] + reader.read()).split("\n")
            for line in lines:
                if line.startswith('{"seed"'):
                    log(f"{step} {name}: {line}")
        if done:
            break
        time.sleep(1.0)
    for reader in readers.values():
        reader.close()
    timings[f"{step} ({' + '.join(cmds)}, concurrent)"] = time.monotonic() - t0
    for name, (p, fh) in procs.items():
        fh.close()
        if p.returncode != 0:
            tail = "\n".join(logs[name].read_text(errors="replace").splitlines()[-20:])
            raise SystemExit(f"[demo] {step} {name} failed ({p.returncode}):\n{tail}")
    log(f"{step}: done in {time.monotonic() - t0:.0f} s")


def stop_server(server: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """SIGTERM, then kill if it has not exited within ``timeout_s``."""
    server.send_signal(signal.SIGTERM)
    try:
        server.wait(timeout_s)
    except subprocess.TimeoutExpired:
        server.kill()


@contextlib.contextmanager
def serving(
    ckpt: Path,
    log_path: Path,
    env: dict,
    timeout_s: float = 300.0,
    extra: list[str] | None = None,
) -> Iterator[int]:
    """``gendp-server serve`` of ``ckpt`` alone on a free loopback port (zenoh only, its
    Prometheus endpoint on any free port, JSON log to ``log_path``, ``extra`` serve
    arguments), ready; yields the port and stops the server on the way out."""
    port = free_port()
    with log_path.open("w") as fh:
        server = subprocess.Popen(
            [str(BIN / "gendp-server"), "serve", "--checkpoint", str(ckpt),
             "--listen", f"tcp/127.0.0.1:{port}", "--metrics-port", "0", "--no-grpc",
             "--log-format", "json",
             *(extra or [])],
            cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip
    try:
        wait_ready(server, log_path, timeout_s)
        yield port
    finally:
        stop_server(server)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- backbone
LEARNED_NOTE = (
    "the **learned** backbone: a small dense descriptor network (`gendp-fields "
    "train-backbone`) trained on the part labels of this run's own train-split "
    "demonstrations, served like DINOv2 would be (its separation on unseen instances: "
    "docs/separation-report)"
)


def choose_backbone(requested: str, model: str) -> tuple[str, str, str]:
    """(backbone, model id, sentence for the report)."""
    if requested == "rgb":
        return "rgb", "", "rgb backbone (pixel colour as the descriptor), as requested"
    if requested == "learned":
        return "learned", "", LEARNED_NOTE + ", as requested"
    try:
        from transformers import Dinov2Model

        local = Path(model).is_dir()
        Dinov2Model.from_pretrained(model, local_files_only=not local)
        return "dinov2", model, f"DINOv2 weights `{model}`"
    except Exception as e:  # missing weights: say so, do not pretend
        if requested == "dinov2":
            raise SystemExit(
                f"[demo] DINOv2 weights {model!r} are not available ({type(e).__name__}). "
                "Download them with `hf download facebook/dinov2-small` on a "
                "machine with internet, or pass --backbone-id /path/to/local/dir."
            ) from None
        msg = (
            f"DINOv2 weights `{model}` are not available on this machine (no download here), "
            f"so this run uses {LEARNED_NOTE}."
        )
        log(msg.replace("**", ""))
        return "learned", "", msg


def _cpu_has_bf16() -> bool:
    """Whether this CPU has native bf16 arithmetic (AVX512-BF16 or AMX), from /proc/cpuinfo."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


# ----------------------------------------------------------------------------- references
def reference_picks(
    task: str, width: int, height: int, out: Path, channels: dict[str, str]
) -> dict[str, Any]:
    """Render the first frame of train seeds ``gendp_sim.labels.REFERENCE_SEEDS``, save
    the camera images and pick each reference channel's pixels from the simulator's part
    labels (:func:`gendp_sim.labels.reference_views`: the part's interior in every camera
    that sees it, right by construction). ``channels``: name -> part or object
    (``--channels``, by default the task's ``reference_channels``).

    Returns the picks JSON of ``gendp-fields make-references`` ({name: {image: [[x, y]]}},
    image paths relative to ``out``'s parent, where the demo runs it).
    """
    import cv2
    from gendp_sim.labels import reference_views

    try:
        images, names, pixels = reference_views(task, width, height, channels)
    except ValueError as e:
        raise SystemExit(f"[demo] {e}") from None
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, color in zip(names, images):
        img = out / f"{name.replace('/', '_')}.png"
        cv2.imwrite(str(img), cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        paths.append(os.path.relpath(img, out.parent))
    return {
        name: {paths[i]: [list(uv) for uv in uvs] for i, uvs in cams.items()}
        for name, cams in pixels.items()
    }


def parse_channels(text: str) -> dict[str, str]:
    """``NAME=PART,...`` -> {name: part}; a bare ``PART`` names its channel after it."""
    out: dict[str, str] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, _, part = item.partition("=")
        out[name.strip()] = (part or name).strip()
    if not out:
        raise argparse.ArgumentTypeError("--channels: no channel given")
    return out


def train_backbone(
    args: argparse.Namespace, store: Path, out: Path, timings: dict[str, float], env: dict
) -> Path:
    """Train the learned backbone on the store's part labels (collected with ``--labels``;
    a store collected without them gets labelled renders of the same train split), with
    held-out metrics on unseen-split renders. Reused when it exists (``--fresh`` retrains).
    One torch thread: on a busy box two threads spin against the other work (measured
    here: 7 steps/s with one thread beside another training, 0.7 steps/s with two
    threads beside one test process)."""
    from gendp_protocols.episodes import EpisodeStore

    bdir = out / "backbone"
    if not args.fresh and (bdir / "descriptor.safetensors").exists():
        log(f"backbone: reusing {bdir} (--fresh to retrain)")
        return bdir
    sim = [str(BIN / "gendp-sim"), "labelled-frames", "--task", args.task,
           "--width", str(args.width), "--height", str(args.height)]  # fmt: skip
    unseen = out / "backbone_eval_unseen.npz"
    run([*sim, "--split", "unseen", "--episodes", "4", "--out", str(unseen)],
        "backbone eval frames", timings, env)  # fmt: skip
    st = EpisodeStore(store, mode="r")
    source = ["--episodes", str(store)]
    if not any(st.has_labels(i.index) for i in st.episodes()):
        frames = out / "backbone_train.npz"
        log("backbone: the store has no part labels (collected before --labels); "
            "training on labelled renders of the same train split instead")  # fmt: skip
        run([*sim, "--split", "train", "--episodes", "12", "--steps", "0", "40", "80", "120",
             "--out", str(frames)], "backbone train frames", timings, env)  # fmt: skip
        source = ["--frames", str(frames)]
    run(
        [str(BIN / "gendp-fields"), "train-backbone", *source, "--eval-frames", str(unseen),
         "--out", str(bdir), "--steps", str(args.backbone_steps), "--threads", "1"],
        "train backbone", timings, env,
    )  # fmt: skip
    return bdir


def checkpoint_matches(ckpt: Path, refs: Path, translate_m: tuple[float, float, float]) -> bool:
    """Whether a checkpoint from an earlier run can be reused: it exists, its references
    are in the descriptor space of this run's (same backbone weights) and it was trained
    with this run's translation augmentation."""
    if not (ckpt / "model.safetensors").exists():
        return False
    from gendp_server.fields.references import ReferenceDescriptors

    config = json.loads((ckpt / "config.json").read_text())
    trained = ((config.get("training") or {}).get("config") or {}).get("augment") or {}
    if tuple(trained.get("translate_m", (0.0, 0.0, 0.0))) != tuple(translate_m):
        log(f"train: {ckpt} was trained with translate_m {trained.get('translate_m')}, "
            f"this run's is {list(translate_m)}: retraining")  # fmt: skip
        return False
    got = config.get("references") or {}
    ref = ReferenceDescriptors.load(refs)
    have, want = (got.get("descriptor_space"), got.get("names")), (ref.descriptor_space, ref.names)
    if have != want:
        log(f"train: {ckpt} was trained with references {have}, this run's are {want}: "
            "retraining")  # fmt: skip
        return False
    if (got.get("metadata") or {}).get("calibration") != ref.calibration:
        log(f"train: {ckpt} was trained with another channel calibration: retraining")
        return False
    return True


def training_line(ckpt: Path, args: argparse.Namespace) -> str:
    """The report's line on how the served policy was trained (from its checkpoint)."""
    training = json.loads((ckpt / "config.json").read_text()).get("training") or {}
    cfg = training.get("config") or {}
    shift = (cfg.get("augment") or {}).get("translate_m") or [0.0, 0.0, 0.0]
    aug = (
        "translation augmentation +-(" + ", ".join(f"{v:g}" for v in shift) + ") m in (x, y, z)"
        if any(shift)
        else "no translation augmentation"
    )
    return (
        f"- policy: {training.get('step')} of {cfg.get('num_steps')} training steps "
        f"(budget {args.train_minutes:g} min); scene points from z >= "
        f"{args.workspace_z_min:g} m; {aug}"
    )


# ----------------------------------------------------------------------------- server
def wait_ready(proc: subprocess.Popen, log_path: Path, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"[demo] the server exited ({proc.returncode}); see {log_path}")
        for line in log_path.read_text(errors="replace").splitlines():
            if '"event": "ready"' in line:
                try:
                    return json.loads(line)
                except json.JSONDecodeError:
                    return {}
        time.sleep(0.5)
    raise SystemExit(f"[demo] the server was not ready within {timeout_s:.0f} s; see {log_path}")


def _metrics_text(metrics_port: int | None) -> str:
    """The server's Prometheus page ("" when it has none or does not answer)."""
    if not metrics_port:
        return ""
    try:
        url = f"http://127.0.0.1:{metrics_port}/metrics"
        return urllib.request.urlopen(url, timeout=5).read().decode()
    except OSError:
        return ""


def scrape_latency(metrics_port: int | None) -> dict[str, dict[str, float]]:
    """Mean and count per stage from the server's Prometheus histograms."""
    text = _metrics_text(metrics_port)
    sums: dict[str, float] = {}
    counts: dict[str, float] = {}
    pat = re.compile(r"^(\w+?)_(sum|count)\{([^}]*)\}\s+([0-9.eE+-]+)$")
    for line in text.splitlines():
        m = pat.match(line)
        if not m or "latency" not in m.group(1) and "seconds" not in m.group(1):
            continue
        labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(3)))
        key = labels.get("stage") or m.group(1)
        (sums if m.group(2) == "sum" else counts)[key] = float(m.group(4))
    return {
        k: {"mean_ms": 1000 * sums[k] / counts[k], "count": counts[k]}
        for k in sums
        if counts.get(k)
    }


def scrape_counts(metrics_port: int | None) -> dict[str, float]:
    """Frames received and chunks sent per mode (``request`` = infer answers, ``stream``)."""
    text = _metrics_text(metrics_port)
    out: dict[str, float] = {}
    pat = re.compile(
        r"^gendp_(frames_received|chunks_published)_total(\{[^}]*\})?\s+([0-9.eE+-]+)$"
    )
    for line in text.splitlines():
        m = pat.match(line)
        if m:
            mode = re.search(r'mode="([^"]*)"', m.group(2) or "")
            key = m.group(1) if mode is None else f"chunks_{mode.group(1)}"
            out[key] = out.get(key, 0.0) + float(m.group(3))
    return out


def plot_latency(latency: dict[str, dict[str, float]], path: Path) -> bool:
    if not latency:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(latency, key=lambda k: -latency[k]["mean_ms"])
    fig, ax = plt.subplots(figsize=(7, 0.4 * len(names) + 1.2))
    ax.barh(names, [latency[n]["mean_ms"] for n in names], color="#2a9d8f")
    ax.invert_yaxis()
    ax.set_xlabel("mean ms per chunk (server side)")
    ax.set_title("latency breakdown")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# ----------------------------------------------------------------------------- main
IMAGE_SIZE = (320, 240)  # the demo's renders (width, height), the --width/--height default
WORKSPACE_Z_MIN = {"insert_pencil": 0.003, "hang_mug": 0.015}
"""The demo preset's lowest scene point, m above the table, per task. 3 mm drops the table
and keeps insert_pencil's 1 cm-thick pencil. 15 mm drops hang_mug's tree base plate (a 7 cm
disc 12 mm thick that took a third of the K points): over three trainings on the same 50
demonstrations, unseen strict success 19/60 (32%) against 0/20 with the plate, seen 31/60
(52%) against 13/20 (docs/longer-run-report/, "the tree's base plate")."""

TRANSLATE_M = {"insert_pencil": (0.0, 0.0, 0.0), "hang_mug": (0.0, 0.0, 0.04)}
"""Per task, the training's translation augmentation (``augment.translate_m``: each window's
scene and action positions shifted together, uniform per axis in +-this, m).

hang_mug: +-4 cm in z. Unseen trees hang their branch 0.5-6 cm lower than any training tree
(``TREE_RANGES``), and without it the policy carried unseen mugs to the training heights.
On the same 50 demonstrations, backbone and references, one training each: strict 70% seen /
40% unseen (on the branch 9 of 20 unseen) with it, 70% / 20% (4 of 20) without
(docs/demo-report/README.md, 2026-12-25). insert_pencil: off. +-3 cm in z on its own
store and backbone got 60% seen / 30% unseen against 70% / 25% without (one training each):
no lift."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="insert_pencil", choices=["insert_pencil", "hang_mug"])
    ap.add_argument("--episodes", type=int, default=50, help="demonstrations to collect")
    ap.add_argument("--eval-episodes", type=int, default=20, help="per split (seen, unseen)")
    # The cosine schedule spans --train-steps; the default is about what 2 CPU cores do in
    # the default budget, so the learning rate has decayed when the budget ends.
    ap.add_argument("--train-steps", type=int, default=3000, help="steps (cosine schedule length)")
    ap.add_argument("--train-minutes", type=float, default=14.0, help="training time budget")
    ap.add_argument(
        "--preset",
        default="demo",
        help="demo (DP3 encoder [32, 64, 128], U-Net [64, 128, 256], sample prediction, "
        "table dropped, arm removed, gripper points added) or a training preset: tiny, small, "
        "gendp",
    )
    ap.add_argument("--record-every", type=int, default=2, help="keep every k-th sim step")
    ap.add_argument("--pixel-stride", type=int, default=2, help="back-project every k-th pixel")
    ap.add_argument("--backbone", default="auto", choices=["auto", "dinov2", "learned", "rgb"])
    ap.add_argument(
        "--backbone-steps", type=int, default=1500, help="learned backbone training steps"
    )
    ap.add_argument("--backbone-id", default="facebook/dinov2-small")
    ap.add_argument(
        "--calibrate",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="learned backbone: calibrate each channel on the train labels "
        "(gendp-fields calibrate-references; measured in docs/ablation-report/ against the "
        "raw channels on the same demonstrations and backbone: seen success doubled on both "
        "tasks, unseen 5/20 against 0/20 on insert_pencil, unchanged on hang_mug)",
    )
    ap.add_argument("--num-points", type=int, default=512)
    ap.add_argument(
        "--channels",
        type=parse_channels,
        default=None,
        help="semantic channels as NAME=PART,... (parts or objects of the task's part table, "
        "e.g. pencil=pencil,pencil_tip=pencil_tip,sharpener_hole=sharpener_hole; default: "
        "the task's reference_channels)",
    )
    ap.add_argument(
        "--gripper-points", type=int, default=48, help="gripper model points per arm (demo preset)"
    )
    ap.add_argument(
        "--workspace-z-min",
        type=float,
        default=None,
        help="lowest scene point kept, m above the table (demo preset; default per task: "
        + ", ".join(f"{t} {z}" for t, z in WORKSPACE_Z_MIN.items())
        + "; see WORKSPACE_Z_MIN)",
    )
    ap.add_argument(
        "--translate-m",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="training's translation augmentation, m per world axis (default per task: "
        + ", ".join(f"{t} {v}" for t, v in TRANSLATE_M.items())
        + "; see TRANSLATE_M)",
    )
    ap.add_argument("--width", type=int, default=IMAGE_SIZE[0])
    ap.add_argument("--height", type=int, default=IMAGE_SIZE[1])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="default reports/demo/TASK")
    ap.add_argument("--fresh", action="store_true", help="recollect and retrain")
    ap.add_argument(
        "--async-episodes",
        type=int,
        default=10,
        help="asynchronous eval episodes (seen split, same seeds as the first synchronous "
        "ones; 0 skips it)",
    )
    ap.add_argument("--async-rtf", type=float, default=1.0, help="async eval real-time factor")
    args = ap.parse_args()
    if args.workspace_z_min is None:
        args.workspace_z_min = WORKSPACE_Z_MIN[args.task]
    if args.translate_m is None:
        args.translate_m = TRANSLATE_M[args.task]
    if args.channels is None:
        from gendp_sim.tasks import TASKS

        args.channels = dict(TASKS[args.task].reference_channels)

    t_start = time.monotonic()
    async_table: dict[str, Any] | None = None
    out: Path = (args.out or ROOT / "reports" / "demo" / args.task).resolve()
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    # torch's OpenMP threads spin-wait by default; with anything else on the cores that
    # costs more than it saves (measured here, a conv net's training step with one other
    # busy process: 290 ms spinning, 159 ms passive, 165 ms on one thread)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    backbone, model, backbone_note = choose_backbone(args.backbone, args.backbone_id)

    # 1. demonstrations
    store = out / "demos.zarr"
    if args.fresh and store.exists():
        import shutil

        shutil.rmtree(store)
    if store.exists():
        log(f"collect: resuming {store} to {args.episodes} episodes (--fresh to recollect)")
    # --resume continues a killed collection to its count (a no-op when it is complete)
    run(
        [str(BIN / "gendp-sim"), "collect", "--task", args.task, "--episodes", str(args.episodes),
         "--out", str(store), "--workers", str(args.workers), "--split", "train",
         "--width", str(args.width), "--height", str(args.height),
         "--record-every", str(args.record_every), "--resume", "--labels"],
        "collect", timings, env,
    )  # fmt: skip

    # 2. the learned backbone and the reference descriptors
    if backbone == "learned":
        model = str(train_backbone(args, store, out, timings, env))
    refs = out / "references"
    picks = reference_picks(
        args.task, args.width, args.height, out / "reference_images", args.channels
    )
    (out / "reference_picks.json").write_text(json.dumps(picks, indent=2))
    # the parts the channels name: the ablation's oracle codes the task's own
    # (`scripts/ablation.py`), and a run with other parts must not be compared against it
    (out / "channels.json").write_text(json.dumps(args.channels, indent=2))
    cmd = [str(BIN / "gendp-fields"), "make-references", "--backbone", backbone,
           "--images", *sorted({i for p in picks.values() for i in p}),
           "--points", "reference_picks.json", "--out", "references"]  # fmt: skip
    if model:
        cmd += ["--model", model]
    run(cmd, "references", timings, env, cwd=out)

    # 3. training
    train_dir = out / "train"

    # paths relative to the report's folder where they lie in it (gendp-train resolves them
    # beside the config file), so a committed report names no machine's folders
    def beside(p: str | Path) -> str:
        inside = Path(p).resolve().is_relative_to(out.resolve())
        return os.path.relpath(p, out) if inside else str(p)

    cfg: dict[str, Any] = {
        "base": "small" if args.preset == "demo" else args.preset,
        "num_steps": args.train_steps,
        "references": beside(refs),
        "fields": {"backbone": {"kind": backbone, **({"model": beside(model)} if model else {})},
                   "num_points": args.num_points, "pixel_stride": args.pixel_stride},
        "policy": {"num_points": args.num_points},
    }  # fmt: skip
    if args.preset == "demo":
        # GenDP's scene handling: drop the table (keep the 1 cm-thick pencil: z from 3 mm),
        # remove the arm's own points and append points sampled on the gripper model at
        # its measured pose, so the K points go to the objects and the hand.
        cfg["fields"].update(
            workspace={"z": [args.workspace_z_min, 0.5]},
            remove_robot_radius_m=0.02,
            gripper_points_per_arm=args.gripper_points,
        )
        cfg["policy"].update(
            encoder={"kind": "dp3", "hidden_dims": [32, 64, 128], "out_dim": 64},
            denoiser={"down_dims": [64, 128, 256], "step_embed_dim": 64},
            noise={"prediction_type": "sample", "num_inference_steps": 8},
        )
        # bf16 autocast: about 1.5x faster steps on AVX512-BF16 CPUs (weights stay fp32)
        if any(args.translate_m):
            cfg["augment"] = {"translate_m": list(args.translate_m)}
        cfg.update(batch_size=64, val_every=400, checkpoint_every=1000,
                   mixed_precision="bf16" if _cpu_has_bf16() else "auto",
                   optim={"lr": 1.0e-3, "warmup_steps": 200})  # fmt: skip
    (out / "train_config.yaml").write_text(json.dumps(cfg, indent=2))
    if backbone == "learned" and args.calibrate:
        # each channel mapped onto [0, 1] where it separates its part from the task's
        # other parts, measured on the train demonstrations' labels with the training's
        # fields settings
        # (gendp_server.fields.calibration; docs/ablation-report/ for why)
        from gendp_sim.labels import part_table

        (out / "parts.json").write_text(json.dumps(part_table(args.task).to_dict(), indent=2))
        run(
            [str(BIN / "gendp-fields"), "calibrate-references", "--backbone", backbone,
             "--model", model, "--references", "references", "--episodes", str(store),
             "--channels", "channels.json", "--parts", "parts.json",
             "--config", "train_config.yaml"],
            "calibration", timings, env, cwd=out,
        )  # fmt: skip

    help_text = subprocess.run(
        [str(BIN / "gendp-train"), "--help"], capture_output=True, text=True, check=False
    ).stdout
    budget = ["--max-minutes", str(args.train_minutes)] if "--max-minutes" in help_text else []
    if args.fresh or not checkpoint_matches(
        train_dir / "checkpoint", refs, tuple(args.translate_m)
    ):
        if train_dir.exists():
            # a run in another descriptor space (or --fresh): kept aside, never trained on
            stale = train_dir.with_name(f"{train_dir.name}.previous")
            if stale.exists():
                import shutil

                shutil.rmtree(stale)
            train_dir.rename(stale)
            log(f"train: moved the earlier run to {stale}")
        run(
            [str(BIN / "gendp-train"), "--dataset", str(store), "--config",
             str(out / "train_config.yaml"), "--out", str(train_dir), *budget],
            "train", timings, env,
        )  # fmt: skip
    else:
        log(f"train: reusing {train_dir / 'checkpoint'} (--fresh to retrain)")
    ckpt = train_dir / "checkpoint"

    # 4. server
    port, metrics_port = free_port(), free_port()
    server_log = out / "server.log"
    log(f"serve: gendp-server on tcp/127.0.0.1:{port} (log {server_log})")
    with server_log.open("w") as fh:
        server = subprocess.Popen(
            [str(BIN / "gendp-server"), "serve", "--checkpoint", str(ckpt),
             "--listen", f"tcp/127.0.0.1:{port}", "--metrics-port", str(metrics_port),
             "--no-grpc", "--debug-fields", "--log-format", "json"],
            cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip
    try:
        t0 = time.monotonic()
        wait_ready(server, server_log, 300)
        timings["server start-up"] = time.monotonic() - t0
        # 5. evaluation on seen and unseen instances: two sim bridges at once, as two
        # robots of one server (it batches their observations), each with its own log
        cmds = {
            split: [str(BIN / "gendp-sim"), "eval", "--task", args.task, "--split", split,
                    "--episodes", str(args.eval_episodes), "--seed-start", "1000",
                    "--robot-id", f"sim-{split}", "--connect", f"tcp/127.0.0.1:{port}",
                    "--out", str(out / f"eval-{split}")]
            for split in ("seen", "unseen")
        }  # fmt: skip
        run_concurrently(cmds, out, "eval", timings, env)
        tables = {
            split: json.loads((out / f"eval-{split}" / "success.json").read_text())
            for split in cmds
        }
        # 5b. asynchronous eval (seen): the sim runs on while the server infers
        if args.async_episodes:
            async_cmd = {
                "async": [str(BIN / "gendp-sim"), "eval", "--task", args.task, "--split", "seen",
                          "--episodes", str(args.async_episodes), "--seed-start", "1000",
                          "--robot-id", "sim-async", "--connect", f"tcp/127.0.0.1:{port}",
                          "--mode", "async", "--real-time-factor", str(args.async_rtf),
                          "--gif-episodes", "0", "--out", str(out / "eval-async")]
            }  # fmt: skip
            run_concurrently(async_cmd, out, "eval-async", timings, env)
            async_table = json.loads((out / "eval-async" / "success.json").read_text())
        latency = scrape_latency(metrics_port)
        counts = scrape_counts(metrics_port)
    finally:
        stop_server(server)

    # 6. pictures and report
    run(
        [str(BIN / "gendp-fields"), "pictures", "--episodes", str(store), "--episode", "0",
         "--t", "0", "--references", str(refs), "--config", str(out / "train_config.yaml"),
         "--num-points", str(args.num_points),
         "--backbone", backbone, *(["--model", model] if model else []),
         "--out", str(out / "fields")],
        "fields pictures", timings, env,
    )  # fmt: skip
    has_latency = plot_latency(latency, out / "latency.png")
    total = time.monotonic() - t_start
    write_report(
        out, args, backbone_note, tables, latency, has_latency, timings, total, async_table, counts
    )
    log(f"report: {out / 'REPORT.md'} (total {total / 60:.1f} min)")
    for split, t in tables.items():
        g = t["gendp_criterion"]["rate"]
        log(
            f"success {split}: strict {100 * t['success_rate']:.0f}% of {t['episodes']}, "
            f"gendp_criterion {100 * g:.0f}%"
        )
    return 0


TARGETS = {
    "insert_pencil": "strict at least 80% seen and 60% unseen",
    "hang_mug": "strict at least 60% seen and 40% unseen",
}


def write_report(
    out: Path,
    args: argparse.Namespace,
    backbone_note: str,
    tables: dict[str, Any],
    latency: dict[str, dict[str, float]],
    has_latency: bool,
    timings: dict[str, float],
    total: float,
    async_table: dict[str, Any] | None = None,
    counts: dict[str, float] | None = None,
) -> None:
    from gendp_sim.evaluate import GENDP_CHECK, STRICT_CHECK, format_rate, rate_row

    rel = lambda p: os.path.relpath(p, out)  # noqa: E731
    lines = [
        f"# GenDP demo: {args.task}",
        "",
        f"- backbone: {backbone_note}",
        "- semantic channels: "
        + ", ".join(f"`{k}` ({v})" for k, v in args.channels.items())
        + (
            "; each calibrated on the demonstrations' part labels "
            "([references/calibration.png](references/calibration.png))"
            if args.calibrate and (out / "references" / "calibration.png").exists()
            else ""
        ),
        f"- demonstrations: {args.episodes} (train instances), images {args.width}x{args.height}, "
        f"K = {args.num_points} points, preset `{args.preset}`",
        training_line(out / "train" / "checkpoint", args),
        f"- total wall time: {total / 60:.1f} min on {os.cpu_count()} CPU cores",
        "",
        "## Success",
        "",
        f"Check: {STRICT_CHECK}; beside it {GENDP_CHECK}. Episodes run to their step "
        "limit (or end once the strict check has held at rest for a second). Rates with "
        "their Wilson 95% interval.",
        "",
        "| split | check | n | successes | rate | Wilson 95% |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for split, t in tables.items():
        lines.append(f"| {split} | strict " + format_rate(t["success"]))
        lines.append(f"| {split} | gendp_criterion " + format_rate(t["gendp_criterion"]))
    lines += ["", f"Targets (issues 15 and 24): {TARGETS[args.task]}.", ""]
    for split, t in tables.items():
        st = t["steps_to_success"]
        if st["n"]:
            lines.append(
                f"- steps to success ({split}): median {st['median']:.0f}, max {st['max']} "
                f"control steps of 40 ms, over {st['n']} successes"
            )
    lines.append("")
    if async_table:
        a, seen = async_table["async"], tables.get("seen")
        lines += ["## Asynchronous evaluation (seen)", "",
                  f"Simulated time runs at a real-time factor of {a['real_time_factor']:g} "
                  f"while the server infers (sustained {a['sustained_rtf_median']:.2f}); frames "
                  f"are rendered when due and executed through ActionScheduler. Frame -> chunk "
                  f"latency: median {a['latency_ms_median']:.0f} ms, p90 "
                  f"{a['latency_ms_p90']:.0f} ms over {a['chunks']} chunks.", "",
                  "| mode | check | n | successes | rate | Wilson 95% |",
                  "| --- | --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
        k = async_table["episodes"]
        if seen:  # the synchronous figure over the same seeds
            sync_eps = seen["per_episode"][:k]
            for name, key in (("strict", "success"), ("gendp_criterion", "gendp_criterion")):
                row = rate_row([e[key] for e in sync_eps])
                lines.append(f"| sync (same {k} seeds) | {name} " + format_rate(row))
        lines.append("| async | strict " + format_rate(async_table["success"]))
        lines.append("| async | gendp_criterion " + format_rate(async_table["gendp_criterion"]))
        lines.append("")
    names = list(dict.fromkeys(m for t in tables.values() for m in t.get("milestones", {})))
    if names:
        lines += ["Where episodes stop: the episodes that reached each milestone (at any "
                  "step) on the way to success.", "",
                  "| split | milestone | n | successes | rate | Wilson 95% |",
                  "| --- | --- | ---: | ---: | ---: | ---: |"]  # fmt: skip
        for split, t in tables.items():
            for m in names:
                if m in t["milestones"]:
                    lines.append(f"| {split} | {m} " + format_rate(t["milestones"][m]))
        lines.append("")
    missed = {
        split: t["end_checks_failed"] for split, t in tables.items() if t.get("end_checks_failed")
    }
    if missed:
        lines += ["Failed episodes' settled end state: how many missed each part of the strict "
                  "check (an episode may miss several).", "",
                  "| split | failed | " + " | ".join(next(iter(missed.values()))) + " |",
                  "| --- | ---: |" + " ---: |" * len(next(iter(missed.values())))]  # fmt: skip
        for split, m in missed.items():
            failed = tables[split]["success"]["n"] - tables[split]["success"]["successes"]
            lines.append(f"| {split} | {failed} | " + " | ".join(str(v) for v in m.values()) + " |")
        lines.append("")
    for split in tables:
        gif = out / f"eval-{split}" / "rollouts.gif"
        if gif.exists():
            lines += [f"### Rollouts, {split}", "", f"![{split}]({rel(gif)})", ""]
    pics = sorted((out / "fields").glob("*.png")) if (out / "fields").exists() else []
    if pics:
        lines += ["## Semantic fields (episode 0, frame 0)", ""]
        lines += [f"![{p.stem}]({rel(p)})" for p in pics[:6]] + [""]
    if (out / "train" / "loss_curve.png").exists():
        lines += ["## Training", "", f"![loss]({rel(out / 'train' / 'loss_curve.png')})", ""]
    if latency:
        lines += ["## Latency (server side, mean per chunk)", "", "| stage | mean ms | count |",
                  "| --- | ---: | ---: |"]  # fmt: skip
        for k, v in sorted(latency.items(), key=lambda kv: -kv[1]["mean_ms"]):
            lines.append(f"| {k} | {v['mean_ms']:.1f} | {v['count']:.0f} |")
        if counts:
            req, streamed = counts.get("chunks_request", 0), counts.get("chunks_stream", 0)
            frames = counts.get("frames_received", 0)
            lines += ["", f"Chunks sent: {req:.0f} answering infer requests + {streamed:.0f} "
                      f"streamed (asynchronous eval); {frames:.0f} frames received, so "
                      f"{frames - req - streamed:.0f} were history-only (or refused / superseded) "
                      "and cost no forward."]  # fmt: skip
        if has_latency:
            lines += ["", "![latency](latency.png)"]
        lines.append("")
    lines += ["## Wall time per step", "", "| step | seconds |", "| --- | ---: |"]
    lines += [f"| {k} | {v:.0f} |" for k, v in timings.items()]
    (out / "REPORT.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(
        json.dumps(
            {
                "tables": tables,
                "async": async_table,
                "latency": latency,
                "counts": counts or {},
                "timings": timings,
                "total_s": total,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    sys.exit(main())
