"""``policy_backend``: the server runs its denoiser (and DP3 encoder) in ONNX Runtime.

A real server in this process (zenoh on a loopback port) loads a random checkpoint:

- with ``policy_backend="onnx"`` it answers an ``infer`` with the chunk the torch pipeline
  computes for the same frame (within ONNX Runtime's float tolerance);
- with ``auto`` (the default) from a read-only checkpoint directory it checks the export
  against torch at load, serves with ONNX Runtime, says so in its info reply (over zenoh),
  its ``gendp_policy_backend`` gauge and one ``policy_backend`` log event, writes nothing
  beside the checkpoint, and a second server reuses the cached export;
- with ``auto`` and an ONNX Runtime whose output is off (monkeypatched) it serves with
  torch and names the mismatch as its reason.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk
from gendp_server import cli
from gendp_server.policy.onnx_runtime import _OrtModule
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.server import PolicyServer, build_service
from gendp_server.service.worker import noise_key_of

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint
from tests.service.test_frame_path import _settings

pytestmark = pytest.mark.timeout(300)


def _infer(port: int, obs) -> ActionChunk:
    with open_session(loopback(port)) as session:
        replies = list(session.get(Keys().infer(obs.robot_id), payload=encode(obs), timeout=60))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return decode(replies[0].ok.payload.to_bytes(), expect=ActionChunk)


def _want(checkpoint: Path, obs, **load) -> np.ndarray:
    """The chunk a freshly loaded pipeline computes for ``obs`` with the noise the server
    draws for it (per request: seeded by the robot, episode and frame)."""
    pipe = CheckpointPipeline.load(checkpoint, "cpu", **load)
    spec = pipe.spec
    feats = pipe.compute_frames([obs])
    key = noise_key_of(obs.robot_id, obs.episode_id, obs.seq)
    out = pipe.predict([[feats[0]] * spec.obs_horizon], noise_keys=[key])
    return out[0, spec.obs_horizon - 1 :]


def _gauge(server: PolicyServer, backend: str, requested: str, reason: str) -> float | None:
    return server.metrics.registry.get_sample_value(
        "gendp_policy_backend", {"backend": backend, "requested": requested, "reason": reason}
    )


def _listing(d: Path) -> dict[str, float]:
    return {str(p.relative_to(d)): p.stat().st_mtime for p in d.rglob("*")}


def test_server_answers_through_onnx_runtime(tmp_path: Path) -> None:
    checkpoint = make_checkpoint(tmp_path)
    port = free_port()
    settings = _settings(checkpoint, port).model_copy(
        update={"policy_backend": "onnx", "cache_dir": tmp_path / "cache"}
    )
    server = build_service(settings)
    server.start()
    try:
        pipe = server.pipeline
        assert isinstance(pipe, CheckpointPipeline)
        assert isinstance(pipe.policy.model.denoiser, _OrtModule)
        assert pipe.backend.backend == "onnx" and pipe.backend.code == "requested"
        assert (Path(pipe.backend.export_dir or "") / "denoiser.onnx").is_file()
        assert not (checkpoint / "onnx").exists()
        obs = FrameSource("robot-a").next()
        want = _want(checkpoint, obs)  # torch
        chunk = _infer(port, obs)
        assert chunk.obs_seq == obs.seq
        np.testing.assert_allclose(chunk.actions, want, atol=2e-4)
    finally:
        server.stop()


def test_auto_serves_onnx_from_a_read_only_checkpoint_and_reuses_the_export(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    checkpoint = make_checkpoint(tmp_path / "ck")
    before = _listing(checkpoint)
    modes = {p: p.stat().st_mode for p in [checkpoint, *checkpoint.rglob("*")]}
    for p in [*checkpoint.rglob("*"), checkpoint]:
        p.chmod(0o555 if p.is_dir() else 0o444)
    cache = tmp_path / "cache"
    port = free_port()
    settings = _settings(checkpoint, port).model_copy(update={"cache_dir": cache})
    assert settings.policy_backend == "auto"  # the default
    caplog.set_level(logging.INFO, logger="gendp_server.service")
    server = build_service(settings)
    server.start()
    try:
        pipe = server.pipeline
        assert isinstance(pipe, CheckpointPipeline)
        choice = pipe.backend
        assert (choice.requested, choice.backend, choice.code) == ("auto", "onnx", "matched")
        assert choice.export_reused is False
        assert isinstance(pipe.policy.model.denoiser, _OrtModule)
        events = [r for r in caplog.records if r.getMessage() == "policy_backend"]
        assert len(events) == 1 and events[0].levelno == logging.INFO
        assert events[0].backend == "onnx" and events[0].reason == choice.reason
        assert _gauge(server, "onnx", "auto", "matched") == 1.0
        with open_session(loopback(port)) as session:
            info = PolicyClient(session, "robot-a").wait_ready(60)
        assert info.policy_backend == "onnx" and info.policy_backend_reason == choice.reason
        assert "match" in info.policy_backend_reason
        assert info.num_inference_steps == pipe.policy.num_inference_steps > 0
        obs = FrameSource("robot-a").next()
        want = _want(checkpoint, obs, backend="onnx", cache_dir=cache)
        np.testing.assert_allclose(_infer(port, obs).actions, want, atol=1e-5)
    finally:
        server.stop()
    assert _listing(checkpoint) == before  # nothing written beside the checkpoint
    stamp = (Path(choice.export_dir or "") / "denoiser.onnx").stat().st_mtime_ns
    again = build_service(
        _settings(checkpoint, free_port()).model_copy(update={"cache_dir": cache})
    )
    again.start()
    try:
        assert isinstance(again.pipeline, CheckpointPipeline)
        second = again.pipeline.backend
        assert second.backend == "onnx" and second.export_reused is True
        assert second.export_dir == choice.export_dir
        assert (Path(choice.export_dir or "") / "denoiser.onnx").stat().st_mtime_ns == stamp
    finally:
        again.stop()
        for p, mode in modes.items():
            p.chmod(mode)


def test_auto_falls_back_to_torch_on_a_mismatch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    checkpoint = make_checkpoint(tmp_path)
    forward = _OrtModule.forward

    def off(self: _OrtModule, *args: torch.Tensor) -> torch.Tensor:
        out = forward(self, *args)
        return out + 0.01 if "sample" in self.input_names else out

    monkeypatch.setattr(_OrtModule, "forward", off)
    port = free_port()
    caplog.set_level(logging.INFO, logger="gendp_server.service")
    server = build_service(
        _settings(checkpoint, port).model_copy(update={"cache_dir": tmp_path / "cache"})
    )
    server.start()
    try:
        pipe = server.pipeline
        assert isinstance(pipe, CheckpointPipeline)
        assert (pipe.backend.backend, pipe.backend.code) == ("torch", "mismatch")
        assert not isinstance(pipe.policy.model.denoiser, _OrtModule)
        events = [r for r in caplog.records if r.getMessage() == "policy_backend"]
        assert len(events) == 1 and events[0].levelno == logging.WARNING
        assert _gauge(server, "torch", "auto", "mismatch") == 1.0
        with open_session(loopback(port)) as session:
            info = PolicyClient(session, "robot-a").wait_ready(60)
        assert info.policy_backend == "torch"
        assert "differ from torch" in info.policy_backend_reason
        obs = FrameSource("robot-a").next()
        want = _want(checkpoint, obs)  # torch
        np.testing.assert_allclose(_infer(port, obs).actions, want, rtol=1e-5, atol=1e-6)
    finally:
        server.stop()


def test_policy_backend_flag_reaches_the_settings(tmp_path: Path) -> None:
    args = cli._parser().parse_args(
        ["serve", "--checkpoint", str(tmp_path), "--policy-backend", "onnx",
         "--cache-dir", str(tmp_path / "c"), "--num-inference-steps", "4"]
    )  # fmt: skip
    st = cli._settings(args, need_checkpoint=True)
    assert (st.policy_backend, st.cache_dir, st.num_inference_steps) == ("onnx", tmp_path / "c", 4)
    args = cli._parser().parse_args(["serve", "--checkpoint", str(tmp_path)])
    st = cli._settings(args, need_checkpoint=True)
    assert (st.policy_backend, st.cache_dir) == ("auto", None)  # auto: onnx when it matches
