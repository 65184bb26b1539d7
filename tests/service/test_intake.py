"""The Intake against a real checkpoint's spec: the checks the checkpoint implies, the one
robot-id rule, future capture times, errors that name their frame, the robot cap, and
bounded history. Items 2, 3, 5, 6 and 7 of issue 16."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from gendp_protocols.codec import decode, encode
from gendp_protocols.errors import RESOURCE_EXHAUSTED
from gendp_protocols.messages import Error, Observation
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.intake import Admitted, Intake, IntakeLimits
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.sessions import SessionRegistry

from tests.e2e.server_fixture import FrameSource, make_checkpoint

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return CheckpointPipeline.load(make_checkpoint(tmp_path_factory.mktemp("ckpt"))).spec


def _intake(spec, **registry_kw) -> Intake:
    reg = SessionRegistry(spec.obs_horizon, spec.obs_interval_s, 60, **registry_kw)
    limits = IntakeLimits(max_message_bytes=8_000_000, max_obs_age_s=0.5, max_future_skew_s=5.0)
    return Intake(limits, spec, reg, ServiceMetrics("t"), "t", is_open=lambda: True)


def _zenoh_decode(payload: bytes, max_bytes: int) -> Observation:
    return decode(payload, expect=Observation, max_bytes=max_bytes)


def _admit(intake: Intake, payload: bytes, key_robot: str | None, mode="stream"):
    return intake.admit(payload, key_robot, _zenoh_decode, mode, "zenoh")


def _camera(obs: Observation, i: int, **update) -> Observation:
    cams = list(obs.cameras)
    cams[i] = cams[i].model_copy(update=update)
    return obs.model_copy(update={"cameras": cams})


def _proprio(obs: Observation, **update) -> Observation:
    return obs.model_copy(update={"proprio": obs.proprio.model_copy(update=update)})


def _wire(obs: Observation, **update) -> bytes:
    d = msgpack.unpackb(encode(obs), raw=False)
    d.update(update)
    return msgpack.packb(d, use_bin_type=True)


def _far_depth(obs: Observation) -> Observation:
    for i, c in enumerate(obs.cameras):
        obs = _camera(obs, i, depth=np.full_like(c.depth, 9000))  # 9 m: beyond the box
    return obs


K_ZERO = np.zeros((3, 3))
K_OFF_IMAGE = np.array([[100.0, 0, 900], [0, 100, 60], [0, 0, 1]])

# name -> (payload from a good observation of robot "r", key robot, code, field)
CASES = {
    "joint_pos_0": (lambda o: encode(_proprio(o, joint_pos=np.zeros(0))), "r", "invalid_field", "proprio.joint_pos"),
    "joint_pos_13": (lambda o: encode(_proprio(o, joint_pos=np.zeros(13))), "r", "invalid_field", "proprio.joint_pos"),
    "joint_pos_1000": (lambda o: encode(_proprio(o, joint_pos=np.zeros(1000))), "r", "invalid_field", "proprio.joint_pos"),
    "gripper_3": (lambda o: encode(_proprio(o, gripper=np.zeros(3))), "r", "invalid_field", "proprio.gripper"),
    "K_zero": (lambda o: encode(_camera(o, 1, K=K_ZERO)), "r", "invalid_field", "cameras[1].K"),
    "K_off_image": (lambda o: encode(_camera(o, 2, K=K_OFF_IMAGE)), "r", "invalid_field", "cameras[2].K"),
    "depth_all_zero": (lambda o: encode(_camera(o, 3, depth=np.zeros_like(o.cameras[3].depth))), "r", "invalid_field", "cameras[3].depth"),
    "depth_all_far": (lambda o: encode(_far_depth(o)), "r", "invalid_field", "cameras[0].depth"),
    "future_1h": (lambda o: encode(o.model_copy(update={"capture_time_ns": time.time_ns() + 3600 * 10**9})), "r", "invalid_field", "capture_time_ns"),
    "capture_u64_max": (lambda o: encode(o.model_copy(update={"capture_time_ns": 2**64 - 1})), "r", "invalid_field", "capture_time_ns"),
    "key_wildcard": (lambda o: encode(o), "*", "invalid_field", "robot_id"),
    "key_double_wildcard": (lambda o: encode(o), "**", "invalid_field", "robot_id"),
    "body_wildcard": (lambda o: encode(o.model_copy(update={"robot_id": "*"})), None, "invalid_field", "robot_id"),
    "id_too_long": (lambda o: encode(o.model_copy(update={"robot_id": "x" * 129})), None, "invalid_field", "robot_id"),
    "key_body_differ": (lambda o: encode(o), "other", "invalid_field", "robot_id"),
    "version_not_int": (lambda o: _wire(o, v="1.x"), "r", "malformed", "v"),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(CASES))
def test_intake_refuses_with_the_field_and_the_frames_seq(spec, name) -> None:
    make, key_robot, code, field = CASES[name]
    intake = _intake(spec)
    source = FrameSource("r")
    source.seq = 41
    result = _admit(intake, make(source.next()), key_robot)
    assert isinstance(result, Error), result
    assert (result.code, result.field) == (code, field), result.message
    if name not in ("version_not_int",):  # a body that decodes names its frame
        assert (result.seq, result.episode_id) == (41, "ep0")
    assert intake.metrics.counters()[f"frames_rejected_{code}"] == 1
    assert intake.metrics.counters()["frames_received"] == 1
    assert len(intake.registry) == 0  # nothing of a refused frame is kept


def test_a_newer_minor_version_is_served_and_extra_fields_ignored(spec) -> None:
    intake = _intake(spec)
    payload = _wire(FrameSource("r").next(), v="1.7", some_future_field=[1, 2, 3])
    assert isinstance(_admit(intake, payload, "r"), Admitted)


def test_request_errors_carry_the_seq_too(spec) -> None:
    intake = _intake(spec)
    source = FrameSource("r")
    source.seq = 7
    stale = source.next(capture_time_ns=time.time_ns() - 2 * 10**9)
    err = _admit(intake, encode(stale), "r", mode="request")
    assert isinstance(err, Error) and (err.code, err.seq) == ("stale", 7)
    assert intake.metrics.counters()["frames_dropped_stale"] == 1


def test_robot_cap_refuses_new_ids_until_one_expires(spec) -> None:
    intake = _intake(spec, max_robots=2)
    for r in ("a", "b"):
        assert isinstance(_admit(intake, encode(FrameSource(r).next()), r), Admitted)
    err = _admit(intake, encode(FrameSource("c").next()), "c")
    assert isinstance(err, Error) and (err.code, err.field) == (RESOURCE_EXHAUSTED, "robot_id")
    assert isinstance(_admit(intake, encode(FrameSource("a").next()), "a"), Admitted)
    intake.registry.release(["a", "b"])
    assert sorted(intake.registry.expire_idle(time.time_ns() + 61 * 10**9)) == ["a", "b"]
    assert isinstance(_admit(intake, encode(FrameSource("c").next()), "c"), Admitted)


def test_a_new_robot_beyond_the_cap_is_refused_before_its_frame_is_decoded(spec) -> None:
    """A flood of new ids must cost the served robots little: no decode for a refused id."""
    intake = _intake(spec, max_robots=1)
    decoded: list[str] = []

    def counting_decode(payload: bytes, max_bytes: int) -> Observation:
        obs = _zenoh_decode(payload, max_bytes)
        decoded.append(obs.robot_id)
        return obs

    assert isinstance(
        intake.admit(encode(FrameSource("a").next()), "a", counting_decode, "stream", "zenoh"),
        Admitted,
    )
    err = intake.admit(encode(FrameSource("b").next()), "b", counting_decode, "stream", "zenoh")
    assert isinstance(err, Error) and (err.code, err.robot_id) == (RESOURCE_EXHAUSTED, "b")
    assert decoded == ["a"]
    # a robot the server tracks is still decoded and served
    assert isinstance(
        intake.admit(encode(FrameSource("a").next()), "a", counting_decode, "stream", "zenoh"),
        Admitted,
    )
    assert intake.metrics.counters()["frames_rejected_resource_exhausted"] == 1


def test_history_is_flat_over_1000_frames_after_a_future_stamped_one(spec) -> None:
    """A frame stamped +1 h (skew check off, as with a clock stepping back) pinned the ring:
    it was trimmed from the front only, relative to the newest capture time."""
    reg = SessionRegistry(
        spec.obs_horizon, spec.obs_interval_s, 60, max_frames=16, max_bytes=4_000_000
    )
    source = FrameSource("r")
    t0 = time.time_ns()
    reg.receive(source.next(capture_time_ns=t0 + 3600 * 10**9), t0, 0.0)
    sizes, nbytes = [], []
    for i in range(1000):
        reg.receive(source.next(capture_time_ns=t0 + i * 33_000_000), t0, 0.0)
        s = reg.session("r")
        sizes.append(len(s.ring))
        nbytes.append(s.history_bytes())
    frame_bytes = s.ring[-1].nbytes
    assert max(sizes[100:]) == sizes[-1] <= 16
    assert max(nbytes) <= 4_000_000 and nbytes[-1] == sizes[-1] * frame_bytes
    assert all(f.capture_time_ns < t0 + 3600 * 10**9 for f in s.ring)
    # byte cap alone (huge window): never more than max_bytes, whatever the count
    reg2 = SessionRegistry(
        spec.obs_horizon, 100.0, 60, max_frames=10_000, max_bytes=3 * frame_bytes
    )
    for i in range(50):
        reg2.receive(source.next(capture_time_ns=t0 + i * 33_000_000), t0, 0.0)
    assert len(reg2.session("r").ring) == 3
