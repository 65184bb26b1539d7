"""gendp-view --episode STORE:INDEX against a real episode store on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gendp_protocols.episodes import EpisodeStore
from gendp_protocols.synthetic import synthetic_observation
from gendp_view.cli import main
from gendp_view.episode import parse_episode_ref
from gendp_view.trajectory import ee_positions

from tests.viewer.rrd import read_rrd, times_ns

T = 4


def _write_store(path: Path) -> tuple[list, np.ndarray, np.ndarray]:
    store = EpisodeStore(path)
    bases = np.stack([np.eye(4), np.eye(4)])
    bases[0, 1, 3], bases[1, 1, 3] = 0.4, -0.4
    rng = np.random.default_rng(3)
    actions = rng.uniform(-0.3, 0.3, size=(T, 14)).astype(np.float32)
    observations = []
    writer = store.begin_episode({"task": "mug_hang", "action_space": "joint_pos"})
    for t in range(T):
        obs = synthetic_observation(
            n_cameras=2,
            height=24,
            width=32,
            seq=t,
            seed=t,
            robot_id="sim-1",
            capture_time_ns=5_000_000_000 + t * 50_000_000,
        )
        obs = obs.model_copy(
            update={"proprio": obs.proprio.model_copy(update={"T_world_base": bases})}
        )
        writer.append(obs, actions[t])
        observations.append(obs)
    writer.finish(success=True)
    return observations, actions, bases


def test_episode_replay_logs_cameras_proprio_and_actions(tmp_path: Path) -> None:
    observations, actions, bases = _write_store(tmp_path / "demos.zarr")
    rrd = tmp_path / "ep0.rrd"
    assert main(["--episode", f"{tmp_path / 'demos.zarr'}:0", "--save", str(rrd)]) == 0
    e = read_rrd(rrd)
    want = [o.capture_time_ns for o in observations]
    for cam in ("camera_0", "camera_1"):
        for sub in ("", "/image", "/image/color", "/image/depth"):
            assert times_ns(e[f"world/cameras/{cam}{sub}"]) == want
    assert e["world/cameras/camera_0/image/color"].column("seq").to_pylist() == list(range(T))
    joints = [np.array(j) for j in e["robot/joint_pos"].column("Scalars:scalars").to_pylist()]
    np.testing.assert_allclose(joints[-1], observations[-1].proprio.joint_pos, rtol=1e-6)
    executed = [np.array(a) for a in e["action/executed"].column("Scalars:scalars").to_pylist()]
    np.testing.assert_allclose(np.stack(executed), actions, rtol=1e-6)
    xyz = ee_positions(actions, "joint_pos", bases)  # (2, T, 3)
    for a, arm in enumerate(["left", "right"]):
        strip = e[f"world/episode/actions/{arm}"].column("LineStrips3D:strips").to_pylist()
        np.testing.assert_allclose(np.array(strip[0][0]), xyz[a], atol=1e-5)  # static, whole
        assert times_ns(e[f"world/actions/{arm}"]) == want
        pts = [p[0] for p in e[f"world/actions/{arm}"].column("Points3D:positions").to_pylist()]
        np.testing.assert_allclose(np.array(pts), xyz[a], atol=1e-5)
    note = e["episode"].column("TextLog:text").to_pylist()[0][0]
    assert "success" in note and "mug_hang" in note


def test_episode_reference_errors_are_clear(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _write_store(tmp_path / "demos.zarr")
    with pytest.raises(ValueError, match="STORE:INDEX"):
        parse_episode_ref("demos.zarr")
    assert (
        main(["--episode", f"{tmp_path / 'demos.zarr'}:7", "--save", str(tmp_path / "x.rrd")]) == 2
    )
    assert "episode 7 is not in" in capsys.readouterr().err
    assert (
        main(["--episode", f"{tmp_path / 'none.zarr'}:0", "--save", str(tmp_path / "y.rrd")]) == 2
    )
    assert "no episode store" in capsys.readouterr().err
