"""pydantic messages <-> protocol buffers, with the same validation and errors as the codec."""

from __future__ import annotations

from typing import Any

import numpy as np
import pydantic

from gendp_protocols.codec import (
    DEFAULT_MAX_BYTES,
    RAW,
    Compression,
    DecodeBudget,
    decode_array,
    encode_array,
    validation_error,
)
from gendp_protocols.errors import VERSION, ProtocolError
from gendp_protocols.messages import (
    PROTOCOL_MAJOR,
    PROTOCOL_VERSION,
    ActionChunk,
    Error,
    Observation,
    ServerInfo,
)
from gendp_protocols.rpc import gendp_v1_pb2 as pb


def array_to_pb(a: np.ndarray, codec: str = "raw", opts: Compression = RAW) -> pb.NdArray:
    d = encode_array(a, codec, opts)
    return pb.NdArray(dtype=d["dtype"], shape=d["shape"], data=bytes(d["data"]), codec=codec)


def array_from_pb(
    m: pb.NdArray,
    path: str,
    max_bytes: int = DEFAULT_MAX_BYTES,
    budget: DecodeBudget | None = None,
) -> np.ndarray:
    d = {"__nd__": m.codec or "raw", "dtype": m.dtype, "shape": list(m.shape), "data": m.data}
    return decode_array(d, path, max_bytes, budget)


def _opt(
    parent: Any, name: str, path: str, max_bytes: int, budget: DecodeBudget | None = None
) -> np.ndarray | None:
    if not parent.HasField(name):
        return None
    return array_from_pb(getattr(parent, name), path, max_bytes, budget)


def _check_version(version: str) -> None:
    try:
        major, _minor = (int(p) for p in version.split("."))
    except ValueError:
        raise ProtocolError("protocol_version", f"{version!r} is not 'MAJOR.MINOR'") from None
    if major != PROTOCOL_MAJOR:
        raise ProtocolError(
            "protocol_version", f"{version} is not compatible with {PROTOCOL_VERSION}", VERSION
        )


def _validate(cls: type[pydantic.BaseModel], body: dict[str, Any]) -> Any:
    try:
        return cls.model_validate(body)
    except pydantic.ValidationError as e:
        raise validation_error(e) from None


def observation_to_pb(obs: Observation, compression: Compression = RAW) -> pb.Observation:
    m = pb.Observation(
        protocol_version=PROTOCOL_VERSION,
        robot_id=obs.robot_id,
        episode_id=obs.episode_id,
        seq=obs.seq,
        capture_time_ns=obs.capture_time_ns,
        demo_action_space=obs.demo_action_space or "",
        history_only=obs.history_only,
    )
    for c in obs.cameras:
        m.cameras.append(
            pb.CameraFrame(
                name=c.name,
                capture_time_ns=c.capture_time_ns,
                color=array_to_pb(c.color, compression.color, compression),
                depth=array_to_pb(c.depth, compression.depth, compression),
                K=array_to_pb(c.K),
                T_world_camera=array_to_pb(c.T_world_camera),
            )
        )
    p = obs.proprio
    m.proprio.joint_pos.CopyFrom(array_to_pb(p.joint_pos))
    for name in ("ee_pose", "gripper", "T_world_base"):
        if getattr(p, name) is not None:
            getattr(m.proprio, name).CopyFrom(array_to_pb(getattr(p, name)))
    if obs.demo_action is not None:
        m.demo_action.CopyFrom(array_to_pb(obs.demo_action))
    cp = obs.committed_prefix
    if cp is not None:
        m.committed_prefix.CopyFrom(
            pb.CommittedPrefix(
                actions=array_to_pb(cp.actions),
                start_time_ns=cp.start_time_ns,
                dt=cp.dt,
                committed_steps=cp.committed_steps or 0,
                delay_ms=cp.delay_ms,
            )
        )
    return m


def _prefix_from_pb(
    m: pb.Observation, max_bytes: int, budget: DecodeBudget
) -> dict[str, Any] | None:
    if not m.HasField("committed_prefix"):
        return None
    p = m.committed_prefix
    if not p.HasField("actions"):
        raise ProtocolError("committed_prefix.actions", "Field required")
    return {
        "actions": array_from_pb(p.actions, "committed_prefix.actions", max_bytes, budget),
        "start_time_ns": p.start_time_ns,
        "dt": p.dt,
        "committed_steps": p.committed_steps or None,
        "delay_ms": p.delay_ms,
    }


def observation_from_pb(m: pb.Observation, max_bytes: int = DEFAULT_MAX_BYTES) -> Observation:
    """The Observation of ``m``; a ProtocolError carries ``m``'s seq and episode id. The
    arrays' decoded sizes together are bounded by ``max_bytes`` (checked before any
    decompression)."""
    try:
        return _observation_from_pb(m, max_bytes)
    except ProtocolError as e:
        e.seq = m.seq if m.seq >= 0 else None
        e.episode_id = m.episode_id or None
        raise


def _observation_from_pb(m: pb.Observation, max_bytes: int) -> Observation:
    _check_version(m.protocol_version)
    budget = DecodeBudget(max_bytes)
    cameras = []
    for i, c in enumerate(m.cameras):
        path = f"cameras[{i}]"
        cam: dict[str, Any] = {"name": c.name, "capture_time_ns": c.capture_time_ns}
        for name in ("color", "depth", "K", "T_world_camera"):
            if not c.HasField(name):
                raise ProtocolError(f"{path}.{name}", "Field required")
            cam[name] = array_from_pb(getattr(c, name), f"{path}.{name}", max_bytes, budget)
        cameras.append(cam)
    if not m.HasField("proprio") or not m.proprio.HasField("joint_pos"):
        raise ProtocolError("proprio.joint_pos", "Field required")
    proprio = {
        name: _opt(m.proprio, name, f"proprio.{name}", max_bytes, budget)
        for name in ("joint_pos", "ee_pose", "gripper", "T_world_base")
    }
    body = {
        "robot_id": m.robot_id,
        "episode_id": m.episode_id,
        "seq": m.seq,
        "capture_time_ns": m.capture_time_ns,
        "cameras": cameras,
        "proprio": proprio,
        "demo_action": _opt(m, "demo_action", "demo_action", max_bytes, budget),
        "demo_action_space": m.demo_action_space or None,
        "history_only": m.history_only,
        "committed_prefix": _prefix_from_pb(m, max_bytes, budget),
    }
    return _validate(Observation, body)


def chunk_to_pb(c: ActionChunk) -> pb.ActionChunk:
    return pb.ActionChunk(
        protocol_version=PROTOCOL_VERSION,
        robot_id=c.robot_id,
        episode_id=c.episode_id,
        obs_seq=c.obs_seq,
        obs_capture_time_ns=c.obs_capture_time_ns,
        start_time_ns=c.start_time_ns,
        dt=c.dt,
        actions=array_to_pb(c.actions),
        action_space=c.action_space,
        expires_time_ns=c.expires_time_ns or 0,
        server_id=c.server_id,
        timings=dict(c.timings),
        prefix_steps=c.prefix_steps,
    )


def chunk_from_pb(m: pb.ActionChunk, max_bytes: int = DEFAULT_MAX_BYTES) -> ActionChunk:
    _check_version(m.protocol_version)
    if not m.HasField("actions"):
        raise ProtocolError("actions", "Field required")
    body = {
        "robot_id": m.robot_id,
        "episode_id": m.episode_id,
        "obs_seq": m.obs_seq,
        "obs_capture_time_ns": m.obs_capture_time_ns,
        "start_time_ns": m.start_time_ns,
        "dt": m.dt,
        "actions": array_from_pb(m.actions, "actions", max_bytes),
        "action_space": m.action_space,
        "expires_time_ns": m.expires_time_ns or None,
        "server_id": m.server_id,
        "timings": dict(m.timings),
        "prefix_steps": m.prefix_steps,
    }
    return _validate(ActionChunk, body)


def error_to_pb(e: Error) -> pb.Error:
    return pb.Error(
        code=e.code,
        field=e.field,
        message=e.message,
        robot_id=e.robot_id,
        seq=-1 if e.seq is None else e.seq,
        server_id=e.server_id,
        episode_id=e.episode_id,
    )


def error_from_pb(m: pb.Error) -> Error:
    return Error(
        code=m.code,
        field=m.field,
        message=m.message,
        robot_id=m.robot_id,
        seq=None if m.seq < 0 else m.seq,
        server_id=m.server_id,
        episode_id=m.episode_id,
    )


def info_to_pb(i: ServerInfo) -> pb.ServerInfo:
    """Every `ServerInfo` field under its own name, ``image_size`` as height and width."""
    h, w = i.image_size
    return pb.ServerInfo(**i.model_dump(exclude={"image_size"}), image_height=h, image_width=w)


def info_from_pb(m: pb.ServerInfo) -> ServerInfo:
    body: dict[str, Any] = {
        name: getattr(m, name) for name in ServerInfo.model_fields if name != "image_size"
    }
    body.update(
        cameras=list(m.cameras),
        counters=dict(m.counters),
        workspace_box=list(m.workspace_box),
        image_size=(m.image_height, m.image_width),
    )
    return _validate(ServerInfo, body)
