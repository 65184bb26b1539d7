"""hypothesis strategies for protocol v1 messages (small arrays, every optional field)."""

from __future__ import annotations

import numpy as np
from gendp_protocols.messages import (
    ACTION_SPACES,
    ActionChunk,
    CameraFrame,
    Error,
    FieldsDebug,
    Observation,
    Proprio,
    ServerInfo,
)
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

ids = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1, max_size=12)
times = st.integers(min_value=0, max_value=2**63 - 1)
finite = {"allow_nan": False, "allow_infinity": False}


def float_arrays(shape, dtype="float64", lo=-1e6, hi=1e6):
    return hnp.arrays(dtype, shape, elements=st.floats(lo, hi, width=32, **finite))


@st.composite
def poses(draw, n: int | None = None) -> np.ndarray:
    """(4, 4) or (n, 4, 4) rigid-ish transforms with a valid last row."""
    shape = (4, 4) if n is None else (n, 4, 4)
    T = draw(float_arrays(shape, draw(st.sampled_from(["float32", "float64"])), -10, 10))
    T[..., 3, :] = [0, 0, 0, 1]
    return T


@st.composite
def smooth_images(draw, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 made of 8x8 blocks of one colour: JPEG reproduces these closely."""
    small = draw(hnp.arrays("uint8", (h // 8, w // 8, 3)))
    return np.repeat(np.repeat(small, 8, axis=0), 8, axis=1)


@st.composite
def camera_frames(draw, name: str) -> CameraFrame:
    h = draw(st.integers(1, 4)) * 8
    w = draw(st.integers(1, 4)) * 8
    if draw(st.booleans()):
        depth = draw(hnp.arrays("uint16", (h, w)))
    else:
        depth = draw(
            hnp.arrays(
                "float32", (h, w), elements=st.floats(0, 10, width=32) | st.just(float("nan"))
            )
        )
    return CameraFrame(
        name=name,
        capture_time_ns=draw(times),
        color=draw(smooth_images(h, w)),
        depth=depth,
        K=draw(float_arrays((3, 3), draw(st.sampled_from(["float32", "float64"])))),
        T_world_camera=draw(poses()),
    )


@st.composite
def proprios(draw) -> Proprio:
    arms = draw(st.integers(1, 2))
    opt = st.booleans()
    return Proprio(
        joint_pos=draw(float_arrays((draw(st.integers(0, 14)),), lo=-7, hi=7)),
        ee_pose=draw(poses(arms)) if draw(opt) else None,
        gripper=draw(float_arrays((arms,), lo=0, hi=1)) if draw(opt) else None,
        T_world_base=draw(poses(arms)) if draw(opt) else None,
    )


@st.composite
def observations(draw) -> Observation:
    names = draw(st.lists(ids, min_size=1, max_size=3, unique=True))
    demo = draw(st.none() | float_arrays((draw(st.integers(1, 20)),), "float32"))
    return Observation(
        robot_id=draw(ids),
        episode_id=draw(ids),
        seq=draw(st.integers(0, 2**63 - 1)),
        capture_time_ns=draw(times),
        cameras=[draw(camera_frames(n)) for n in names],
        proprio=draw(proprios()),
        demo_action=demo,
        demo_action_space=None if demo is None else draw(st.sampled_from(list(ACTION_SPACES))),
    )


@st.composite
def action_chunks(draw) -> ActionChunk:
    space = draw(st.sampled_from(list(ACTION_SPACES)))
    d = ACTION_SPACES[space] * draw(st.integers(1, 2))
    return ActionChunk(
        robot_id=draw(ids),
        episode_id=draw(st.just("") | ids),
        obs_seq=draw(st.integers(0, 2**40)),
        obs_capture_time_ns=draw(times),
        start_time_ns=draw(times),
        dt=draw(st.floats(1e-4, 10, **finite)),
        actions=draw(float_arrays((draw(st.integers(1, 32)), d), "float32")),
        action_space=space,
        expires_time_ns=draw(st.none() | st.integers(min_value=1, max_value=2**63 - 1)),
        server_id=draw(st.just("") | ids),
        timings=draw(st.dictionaries(ids, st.floats(0, 1e4, **finite), max_size=4)),
    )


@st.composite
def server_infos(draw) -> ServerInfo:
    return ServerInfo(
        server_id=draw(ids),
        state=draw(st.sampled_from(["starting", "warming", "ready", "stopping"])),
        policy_name=draw(st.text(max_size=20)),
        checkpoint_hash=draw(st.text(alphabet="0123456789abcdef", max_size=64)),
        cameras=draw(st.lists(ids, max_size=4)),
        image_size=(draw(st.integers(1, 4000)), draw(st.integers(1, 4000))),
        action_space=draw(st.sampled_from(list(ACTION_SPACES))),
        action_dim=draw(st.integers(1, 40)),
        obs_horizon=draw(st.integers(1, 4)),
        obs_interval_s=draw(st.floats(1e-3, 1, **finite)),
        action_horizon=draw(st.integers(1, 16)),
        chunk_horizon=draw(st.integers(1, 64)),
        dt=draw(st.floats(1e-3, 1, **finite)),
        counters=draw(st.dictionaries(ids, st.integers(0, 2**62), max_size=4)),
        started_time_ns=draw(times),
        policy_backend=draw(st.sampled_from(["", "torch", "onnx"])),
        policy_backend_reason=draw(st.text(max_size=40)),
        num_inference_steps=draw(st.integers(0, 1000)),
    )


@st.composite
def errors(draw) -> Error:
    return Error(
        code=draw(ids),
        field=draw(st.text(max_size=30)),
        message=draw(st.text(max_size=100)),
        robot_id=draw(st.just("") | ids),
        seq=draw(st.none() | st.integers(0, 2**62)),
        server_id=draw(st.just("") | ids),
    )


@st.composite
def fields_debugs(draw) -> FieldsDebug:
    k = draw(st.integers(0, 50))
    m = draw(st.integers(1, 3))
    return FieldsDebug(
        robot_id=draw(ids),
        obs_seq=draw(st.integers(0, 2**40)),
        capture_time_ns=draw(times),
        points=draw(float_arrays((k, 3), "float32", -5, 5)),
        semantic=draw(float_arrays((k, m), "float32", 0, 1)),
        channels=draw(st.lists(ids, min_size=m, max_size=m)),
    )


messages = st.one_of(observations(), action_chunks(), server_infos(), errors(), fields_debugs())
