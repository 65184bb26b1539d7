"""gendp-view headless against a live loopback stream: fake server and bridge -> .rrd.

The viewer runs as its own process (the installed ``gendp-view`` script) and connects
to this test's zenoh session, which plays the bridge (Observations) and the server
(ActionChunks, FieldsDebug, Errors). The .rrd it writes is read back with rerun's
chunk reader and every entity is checked for shape, values and timestamps.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug, Observation
from gendp_protocols.synthetic import synthetic_observation
from gendp_view.colormap import viridis

from tests.viewer.rrd import read_rrd, times_ns, values

ROBOT = "aloha-test"
H, W = 48, 64
N_STEPS = 3
CHANNELS = ["mug_handle", "knife_handle"]
TIMINGS = {"fields": 41.5, "policy": 23.25, "total": 70.0}
T0_NS = 1_700_000_000_000_000_000


def make_observation(seq: int) -> Observation:
    """Two cameras: camera_0 uint16 mm depth, camera_1 float32 m depth; 2 arm bases."""
    t = T0_NS + seq * 100_000_000
    obs = synthetic_observation(
        n_cameras=2, height=H, width=W, seq=seq, seed=seq, robot_id=ROBOT, capture_time_ns=t
    )
    cam1 = obs.cameras[1].model_copy(update={"depth": obs.cameras[1].depth_m()})
    bases = np.stack([np.eye(4), np.eye(4)])
    bases[0, 1, 3], bases[1, 1, 3] = 0.3, -0.3
    proprio = obs.proprio.model_copy(update={"T_world_base": bases})
    return obs.model_copy(update={"cameras": [obs.cameras[0], cam1], "proprio": proprio})


def make_chunk(obs: Observation, rng: np.random.Generator) -> ActionChunk:
    actions = rng.uniform(-0.5, 0.5, size=(16, 20)).astype(np.float32)  # ee_pose, 2 arms
    return ActionChunk(
        robot_id=ROBOT,
        episode_id=obs.episode_id,
        obs_seq=obs.seq,
        obs_capture_time_ns=obs.capture_time_ns,
        start_time_ns=obs.capture_time_ns + 100_000_000,
        dt=0.1,
        actions=actions,
        action_space="ee_pose",
        server_id="fake-server",
        timings=TIMINGS,
    )


def make_fields(obs: Observation, rng: np.random.Generator) -> FieldsDebug:
    return FieldsDebug(
        robot_id=ROBOT,
        obs_seq=obs.seq,
        capture_time_ns=obs.capture_time_ns,
        points=rng.uniform(-0.4, 0.4, size=(300, 3)).astype(np.float32),
        semantic=rng.uniform(0, 1, size=(300, len(CHANNELS))).astype(np.float32),
        channels=CHANNELS,
    )


def _lines(proc: subprocess.Popen) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:
            q.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _wait_for_line(
    proc: subprocess.Popen, lines: queue.Queue[str], needle: str, timeout_s: float
) -> list[str]:
    seen, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            seen.append(lines.get(timeout=0.2))
        except queue.Empty:
            if proc.poll() is not None and lines.empty():
                break
            continue
        if needle in seen[-1]:
            return seen
    raise AssertionError(f"no {needle!r} from gendp-view within {timeout_s}s; output: {seen}")


def run_stream(rrd: Path, port: int) -> dict:
    """Start gendp-view, play N_STEPS of bridge + server traffic, stop it."""
    keys = Keys()
    rng = np.random.default_rng(0)
    sent: dict = {"obs": [], "chunks": [], "fields": [], "errors": []}
    script = Path(sys.executable).parent / "gendp-view"
    with open_session(loopback(port, listen=True)) as session:
        pubs = {
            name: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for name, key in {
                "obs": keys.obs(ROBOT),
                "actions": keys.actions(ROBOT),
                "fields": keys.fields(ROBOT),
                "errors": keys.errors(ROBOT),
            }.items()
        }
        proc = subprocess.Popen(
            [
                str(script),
                "--robot",
                ROBOT,
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--save",
                str(rrd),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "GENDP_ZENOH_SHM": "0"},
        )
        try:
            lines = _lines(proc)
            _wait_for_line(proc, lines, "subscribed to", timeout_s=30)
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in pubs.values()):
                assert time.monotonic() < deadline, "viewer's subscriptions never matched"
                time.sleep(0.02)
            pubs["errors"].put(b"not msgpack")  # a bad payload must not stop the view
            for seq in range(N_STEPS):
                obs = make_observation(seq)
                pubs["obs"].put(encode(obs))
                fields = make_fields(obs, rng)
                pubs["fields"].put(encode(fields))
                chunk = make_chunk(obs, rng)
                pubs["actions"].put(encode(chunk))
                sent["obs"].append(obs)
                sent["fields"].append(fields)
                sent["chunks"].append(chunk)
                if seq == 1:
                    err = Error(
                        code="invalid_field",
                        field="cameras[0].depth",
                        message="bad depth",
                        robot_id=ROBOT,
                        seq=seq,
                        server_id="fake-server",
                    )
                    pubs["errors"].put(encode(err))
                    sent["errors"].append(err)
                time.sleep(0.3)  # one step at a time: the viewer keeps only the latest obs
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
            out = _wait_for_line(proc, lines, "received", timeout_s=5)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, out
    return sent


def test_live_view_records_every_entity(tmp_path: Path, port: int) -> None:
    rrd = tmp_path / "live.rrd"
    sent = run_stream(rrd, port)
    e = read_rrd(rrd)
    obs_times = [o.capture_time_ns for o in sent["obs"]]
    seqs = list(range(N_STEPS))

    # Cameras: pose, pinhole, colour and depth, one row per observation.
    for i, name in enumerate(["camera_0", "camera_1"]):
        base = f"world/cameras/{name}"
        for entity in (base, f"{base}/image", f"{base}/image/color", f"{base}/image/depth"):
            assert entity in e, f"missing {entity}; have {sorted(e)}"
            assert times_ns(e[entity]) == obs_times, entity
            assert e[entity].column("seq").to_pylist() == seqs, entity
        T = sent["obs"][-1].cameras[i].T_world_camera
        np.testing.assert_allclose(
            values(e[base], "Transform3D:translation")[-1][0], T[:3, 3], atol=1e-6
        )
        R = values(e[base], "Transform3D:mat3x3")[-1][0].reshape(3, 3).T  # column-major
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)
        pinhole = e[f"{base}/image"]
        np.testing.assert_allclose(values(pinhole, "Pinhole:resolution")[-1][0], [W, H])
        K = values(pinhole, "Pinhole:image_from_camera")[-1][0].reshape(3, 3).T
        np.testing.assert_allclose(K, sent["obs"][-1].cameras[i].K, rtol=1e-6)
        fmt = e[f"{base}/image/color"].column("Image:format").to_pylist()[-1][0]
        assert (fmt["width"], fmt["height"]) == (W, H)
        assert len(values(e[f"{base}/image/color"], "Image:buffer")[-1][0]) == H * W * 3
        depth = e[f"{base}/image/depth"]
        dfmt = depth.column("DepthImage:format").to_pylist()[-1][0]
        assert (dfmt["width"], dfmt["height"]) == (W, H)
        bytes_per_px = 2 if i == 0 else 4  # uint16 mm, float32 m
        assert len(values(depth, "DepthImage:buffer")[-1][0]) == H * W * bytes_per_px
        assert depth.column("DepthImage:meter").to_pylist()[-1] == [1000.0 if i == 0 else 1.0]

    # Proprio: joints and the end effectors in 3D.
    joints = values(e["robot/joint_pos"], "Scalars:scalars")
    assert [j.shape for j in joints] == [(14,)] * N_STEPS
    np.testing.assert_allclose(joints[-1], sent["obs"][-1].proprio.joint_pos)
    left_ee = values(e["world/robot/left/ee"], "Points3D:positions")[-1]
    np.testing.assert_allclose(left_ee, sent["obs"][-1].proprio.ee_pose[:1, :3, 3], atol=1e-6)

    # Semantic fields: one cloud per channel, coloured by that channel.
    for m, channel in enumerate(CHANNELS):
        cloud = e[f"world/fields/{channel}"]
        assert times_ns(cloud) == obs_times
        pos = values(cloud, "Points3D:positions")
        assert [p.shape for p in pos] == [(300, 3)] * N_STEPS
        np.testing.assert_allclose(pos[-1], sent["fields"][-1].points, atol=1e-6)
        colors = np.array(
            [
                [c >> 24, (c >> 16) & 255, (c >> 8) & 255]
                for c in values(cloud, "Points3D:colors")[-1]
            ]
        )
        np.testing.assert_array_equal(colors, viridis(sent["fields"][-1].semantic[:, m]))

    # Predicted trajectories (ee_pose: xyz per arm) and the executed (first) action.
    for a, arm in enumerate(["left", "right"]):
        traj = e[f"world/chunk/{arm}/trajectory"]
        assert times_ns(traj) == obs_times
        assert traj.column("seq").to_pylist() == seqs
        strips = traj.column("LineStrips3D:strips").to_pylist()
        assert [len(s) for s in strips] == [1] * N_STEPS  # one strip per chunk
        for strip, chunk in zip(strips, sent["chunks"]):
            np.testing.assert_allclose(
                np.array(strip[0]), chunk.actions[:, a * 10 : a * 10 + 3], atol=1e-6
            )
        executed = values(e[f"world/chunk/{arm}/executed"], "Points3D:positions")[-1]
        np.testing.assert_allclose(
            executed[0], sent["chunks"][-1].actions[0, a * 10 : a * 10 + 3], atol=1e-6
        )
    action = values(e["action/executed"], "Scalars:scalars")
    assert [x.shape for x in action] == [(20,)] * N_STEPS
    np.testing.assert_allclose(action[-1], sent["chunks"][-1].actions[0], rtol=1e-6)

    # Latency: every server stage plus frame-to-chunk, at the observation's capture time.
    for stage, ms in TIMINGS.items():
        series = e[f"latency/{stage}_ms"]
        assert times_ns(series) == obs_times
        assert [v.tolist() for v in values(series, "Scalars:scalars")] == [[ms]] * N_STEPS
    f2c = e["latency/frame_to_chunk_ms"]
    assert times_ns(f2c) == obs_times
    assert all(v[0] > 0 for v in values(f2c, "Scalars:scalars"))  # T0 lies in the past

    # Errors: text events at the capture time of the observation they name.
    log = e["errors"]
    assert times_ns(log) == [obs_times[1]]
    assert log.column("seq").to_pylist() == [1]
    text = log.column("TextLog:text").to_pylist()[0][0]
    assert "invalid_field" in text and "cameras[0].depth" in text and "bad depth" in text
    assert log.column("TextLog:level").to_pylist()[0] == ["ERROR"]
    warnings = [t[0] for t in e["viewer/warnings"].column("TextLog:text").to_pylist()]
    assert len(warnings) == 1 and "undecodable errors payload" in warnings[0]
