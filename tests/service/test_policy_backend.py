"""``policy_backend: onnx``: the server runs its denoiser (and DP3 encoder) in ONNX Runtime.

A real server in this process (zenoh on a loopback port) loads a random checkpoint with
``policy_backend="onnx"`` and answers an ``infer`` with the chunk the torch pipeline
computes for the same frame (within ONNX Runtime's float tolerance); the command line's
``--policy-backend`` reaches the settings.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk
from gendp_server import cli
from gendp_server.policy.onnx_runtime import _OrtModule
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.server import build_service

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint
from tests.service.test_frame_path import _settings

pytestmark = pytest.mark.timeout(300)


def test_server_answers_through_onnx_runtime(tmp_path: Path) -> None:
    checkpoint = make_checkpoint(tmp_path)
    port = free_port()
    settings = _settings(checkpoint, port).model_copy(update={"policy_backend": "onnx"})
    server = build_service(settings)
    server.start()
    try:
        pipe = server.pipeline
        assert isinstance(pipe, CheckpointPipeline)
        assert isinstance(pipe.policy.model.denoiser, _OrtModule)
        assert (checkpoint / "onnx" / "denoiser.onnx").is_file()
        spec = pipe.spec
        obs = FrameSource("robot-a").next()
        torch_pipe = CheckpointPipeline.load(checkpoint, "cpu")  # fresh noise, like the server
        feats = torch_pipe.compute_frames([obs])
        want = torch_pipe.predict([[feats[0]] * spec.obs_horizon])[0, spec.obs_horizon - 1 :]
        with open_session(loopback(port)) as session:
            replies = list(session.get(Keys().infer(obs.robot_id), payload=encode(obs), timeout=60))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        chunk = decode(replies[0].ok.payload.to_bytes(), expect=ActionChunk)
        assert chunk.obs_seq == obs.seq
        np.testing.assert_allclose(chunk.actions, want, atol=2e-4)
    finally:
        server.stop()


def test_policy_backend_flag_reaches_the_settings(tmp_path: Path) -> None:
    args = cli._parser().parse_args(
        ["serve", "--checkpoint", str(tmp_path), "--policy-backend", "onnx"]
    )
    assert cli._settings(args, need_checkpoint=True).policy_backend == "onnx"
    args = cli._parser().parse_args(["serve", "--checkpoint", str(tmp_path)])
    assert cli._settings(args, need_checkpoint=True).policy_backend == "torch"
