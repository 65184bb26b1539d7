"""A frame's way through the server, as docs/ARCHITECTURE.md lists it, serves a frame.

The list is parsed from the doc. This file imports from ``gendp_server`` only the listed
modules (plus what builds the server, :data:`SETUP`), and every listed module is used to
check the frame's way: a real server in this process, on a loopback zenoh port, answers one
``infer`` request with exactly the chunk the listed pipeline computes for that frame,
streams a chunk for a published frame, and refuses a bad frame with an Error naming the
field. Moving a step of the path into a file the list does not name breaks this test.
"""

from __future__ import annotations

import ast
import re
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode, encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, Error, Observation
from gendp_server.fields.pipeline import FieldsPipeline
from gendp_server.policy.loaded import LoadedPolicy
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.config import ServerSettings
from gendp_server.service.frontends.zenoh import ZenohFrontend
from gendp_server.service.intake import Intake
from gendp_server.service.server import PolicyServer, build_service
from gendp_server.service.sessions import SessionRegistry
from gendp_server.service.validation import check_observation
from gendp_server.service.worker import InferenceWorker, noise_key_of

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, make_checkpoint

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "ARCHITECTURE.md"
SECTION = "## A frame's way through the server"
SETUP = {"gendp_server.service.config", "gendp_server.service.server"}
"""The settings and the composition that wires the listed parts: not on the frame's way."""


def frame_path() -> list[str]:
    """The files of the doc's list, in order (paths relative to the repository)."""
    text = DOC.read_text()
    assert SECTION in text, f"{DOC} has no section {SECTION!r}"
    body = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\d+\. `([^`]+\.py)`", body, flags=re.M)


def module_of(path: str) -> str:
    assert path.startswith("server/src/"), path
    return path[len("server/src/") : -len(".py")].replace("/", ".")


def server_imports() -> set[str]:
    tree = ast.parse(Path(__file__).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("gendp_server"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("gendp_server")}
    return found


def test_the_list_is_short_and_names_real_files() -> None:
    files = frame_path()
    assert 3 <= len(files) <= 8, files
    for f in files:
        assert (ROOT / f).is_file(), f"{f} is listed in {DOC.name} but does not exist"


def test_this_file_imports_only_the_listed_modules_and_all_of_them() -> None:
    listed = {module_of(f) for f in frame_path()}
    imported = server_imports()
    assert imported - SETUP <= listed, f"not in the list: {sorted(imported - SETUP - listed)}"
    assert listed <= imported, f"listed but not on the way: {sorted(listed - imported)}"


def test_every_server_module_is_in_the_module_table() -> None:
    text = DOC.read_text()
    table = set(re.findall(r"^\| `([^`]+\.py)` \| \d+ \|", text, flags=re.M))
    pkg = ROOT / "server" / "src" / "gendp_server"
    modules = {
        p.relative_to(pkg).as_posix()
        for p in pkg.rglob("*.py")
        if p.parent != pkg or p.name != "__init__.py"
    }
    assert modules - table == set(), f"add to {DOC.name}: {sorted(modules - table)}"
    assert table - modules == set(), f"gone, drop from {DOC.name}: {sorted(table - modules)}"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("frame_path"))


def _settings(checkpoint: Path, port: int) -> ServerSettings:
    return ServerSettings(
        checkpoint=checkpoint,
        server_id="frame-path",
        device="cpu",
        zenoh=loopback(port, listen=True),
        grpc_port=None,
        metrics_port=None,
        warmup_iterations=0,
        max_obs_age_s=30.0,
    )


def test_one_frame_end_to_end_in_process(checkpoint: Path) -> None:
    port = free_port()
    server = build_service(_settings(checkpoint, port))
    server.start()
    try:
        _serve_and_check(server, checkpoint, port)
    finally:
        server.stop()


def _serve_and_check(server: PolicyServer, checkpoint: Path, port: int) -> None:
    pipe = server.pipeline
    assert isinstance(pipe, CheckpointPipeline)
    assert isinstance(pipe.fields, FieldsPipeline)
    assert isinstance(pipe.policy, LoadedPolicy)
    assert isinstance(server.zenoh, ZenohFrontend) and server.grpc is None
    assert isinstance(server.intake, Intake)
    assert isinstance(server.worker, InferenceWorker)
    assert isinstance(server.registry, SessionRegistry)
    spec = pipe.spec
    keys = Keys()
    source = FrameSource("robot-a")
    obs = source.next()
    check_observation(obs, spec, obs.robot_id)  # the frame passes the checks the intake makes

    # what the listed pipeline computes for this frame, alone, with its own freshly loaded
    # policy on the backend the server's ``policy_backend: auto`` picked (ONNX Runtime when
    # it matched torch at load) and the noise the server draws for this frame (per request:
    # seeded by the robot, episode and frame)
    reference = CheckpointPipeline.load(checkpoint, "cpu", backend=pipe.backend.backend)
    feats = reference.compute_frames([obs])
    key = noise_key_of(obs.robot_id, obs.episode_id, obs.seq)
    want = reference.predict([[feats[0]] * spec.obs_horizon], noise_keys=[key])
    want = want[0, spec.obs_horizon - 1 :]

    with open_session(loopback(port)) as session:
        replies = list(session.get(keys.infer(obs.robot_id), payload=encode(obs), timeout=60))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        chunk = decode(replies[0].ok.payload.to_bytes(), expect=ActionChunk)
        assert (chunk.robot_id, chunk.obs_seq, chunk.action_space) == (
            obs.robot_id,
            obs.seq,
            spec.action_space,
        )
        assert chunk.actions.shape == (spec.chunk_horizon, spec.action_dim)
        np.testing.assert_allclose(chunk.actions, want, rtol=1e-4, atol=1e-5)
        assert chunk.start_time_ns >= obs.capture_time_ns
        assert {"fields", "policy", "server_total"} <= set(chunk.timings)
        session_state = server.registry.sessions[obs.robot_id]
        assert session_state.episode_id == obs.episode_id

        got: list[ActionChunk] = []
        arrived = threading.Event()

        def on_chunk(sample: zenoh.Sample) -> None:
            got.append(decode(sample.payload.to_bytes(), expect=ActionChunk))
            arrived.set()

        sub = session.declare_subscriber(keys.actions(obs.robot_id), on_chunk)
        pub = session.declare_publisher(
            keys.obs(obs.robot_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        streamed = source.next()
        for _ in range(50):  # until the subscriber is matched and the frame arrives
            pub.put(encode(streamed))
            if arrived.wait(1.0):
                break
            streamed = source.next()
        assert got, "no chunk for a streamed frame"
        assert got[0].obs_seq == streamed.seq and got[0].actions.shape == chunk.actions.shape
        sub.undeclare()
        pub.undeclare()

        bad = source.next()
        bad = bad.model_copy(
            update={
                "cameras": [bad.cameras[0].model_copy(update={"name": "nope"})] + bad.cameras[1:]
            }
        )
        replies = list(session.get(keys.infer(bad.robot_id), payload=encode(bad), timeout=30))
        assert len(replies) == 1 and replies[0].err is not None, replies
        err = decode(replies[0].err.payload.to_bytes(), expect=Error)
        assert err.field.startswith("cameras") and err.seq == bad.seq, err
        assert isinstance(obs, Observation)
