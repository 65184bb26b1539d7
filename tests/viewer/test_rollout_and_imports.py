"""The rollout recorder the sim evaluation calls, and the viewer's no-torch promise."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from gendp_protocols.messages import ActionChunk
from gendp_protocols.synthetic import synthetic_observation
from gendp_view.rollout import RolloutRecording, log_rollout

from tests.viewer.rrd import read_rrd, times_ns


def _rollout(n: int) -> tuple[list, list]:
    obs = [
        synthetic_observation(
            n_cameras=2, height=24, width=32, seq=i, seed=i, capture_time_ns=1_000_000_000 * (i + 1)
        )
        for i in range(n)
    ]
    chunks = [
        ActionChunk(
            robot_id="synthetic",
            obs_seq=o.seq,
            obs_capture_time_ns=o.capture_time_ns,
            start_time_ns=o.capture_time_ns,
            dt=0.1,
            action_space="joint_pos",
            actions=np.full((8, 14), 0.1 * o.seq, dtype=np.float32),
            timings={"policy": 5.0},
        )
        for o in obs
    ]
    return obs, chunks


def test_log_rollout_writes_cameras_chunks_and_outcome(tmp_path: Path) -> None:
    obs, chunks = _rollout(3)
    path = log_rollout(tmp_path / "eval" / "ep0.rrd", obs, chunks, success=True, name="ep0")
    e = read_rrd(path)
    want = [o.capture_time_ns for o in obs]
    assert times_ns(e["world/cameras/camera_1/image/color"]) == want
    assert times_ns(e["world/chunk/left/trajectory"]) == want
    assert times_ns(e["latency/policy_ms"]) == want
    # colour is JPEG-compressed by default for rollouts (smaller files)
    assert "EncodedImage:blob" in e["world/cameras/camera_0/image/color"].column_names
    assert e["rollout"].column("TextLog:text").to_pylist() == [["rollout success"]]
    assert times_ns(e["rollout"]) == [want[-1]]


def test_recording_logs_executed_actions_step_by_step(tmp_path: Path) -> None:
    obs, _ = _rollout(2)
    with RolloutRecording(tmp_path / "r.rrd", name="steps", jpeg_quality=None) as view:
        for o in obs:
            view.observation(o)
            view.action(np.full(14, 0.2, np.float32), "joint_pos", o.capture_time_ns, o.seq)
        view.finish(success=False, note="timeout")
    e = read_rrd(tmp_path / "r.rrd")
    assert times_ns(e["world/actions/left"]) == [o.capture_time_ns for o in obs]
    assert (
        e["action/executed"].column("Scalars:scalars").to_pylist()[0]
        == [np.float32(0.2).item()] * 14
    )
    assert e["rollout"].column("TextLog:text").to_pylist() == [["rollout failure: timeout"]]


def test_viewer_never_imports_torch_or_the_server() -> None:
    code = (
        "import sys, gendp_view.cli, gendp_view.live, gendp_view.episode, gendp_view.rollout;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'gendp_server', "
        "'gendp_sim', 'gendp_robot')]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_screenshot_renders_the_view_headless(tmp_path: Path, port: int) -> None:
    """A real rerun viewer (headless, lavapipe on CPU) renders the rollout to a PNG."""
    import imageio.v3 as iio
    from gendp_view.screenshot import screenshot_rrd

    obs, chunks = _rollout(2)
    rrd = log_rollout(tmp_path / "shot.rrd", obs, chunks)
    png = screenshot_rrd(rrd, tmp_path / "shot.png", port=port, max_size=800, settle_s=2.0)
    img = iio.imread(png)
    assert img.ndim == 3 and max(img.shape[:2]) == 800
    assert img[..., :3].std() > 10  # views were drawn, not a blank frame
