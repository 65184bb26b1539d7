"""Protocol v1 messages.

Every message is a pydantic model. Arrays are numpy arrays whose dtype and shape
are checked on construction and on decode; the codec (:mod:`gendp_protocols.codec`)
turns them into msgpack. Units: metres, seconds (``dt``), nanoseconds since the Unix
epoch for every ``*_time_ns`` (host clock of the sender), milliseconds in ``timings``.
Frames: ``T_a_b`` maps coordinates in frame ``b`` to frame ``a``; cameras follow the
OpenCV convention (x right, y down, z forward).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

PROTOCOL_VERSION = "1.2"
"""1.1 adds ``Observation.history_only``; 1.2 ``Observation.committed_prefix`` and
``ActionChunk.prefix_steps`` (real-time chunking)."""
PROTOCOL_MAJOR = 1

ARM_JOINTS = 6
"""Joint angles per arm (vx300s); in the ``joint_pos`` layout the normalized gripper follows
them, so arm ``a`` is ``[7a, 7a + 6)`` joints and ``7a + 6`` gripper."""

ACTION_SPACES: dict[str, int] = {"joint_pos": ARM_JOINTS + 1, "ee_pose": 10}
"""Action-space name -> dimension per arm (joint_pos: 6 joints + gripper, also the proprio
``joint_pos`` layout; ee_pose: xyz + 6D rotation (first two columns of R) + gripper)."""

ServerState = Literal["starting", "warming", "ready", "stopping"]

_FLOAT = ("float32", "float64")


def check_array(
    value: Any,
    dtypes: tuple[str, ...],
    shape: tuple[int | None, ...],
    finite: bool = False,
) -> np.ndarray:
    """Validate an array's dtype and shape (``None`` = any size on that axis)."""
    if not isinstance(value, np.ndarray):
        raise ValueError(f"expected a numpy array, got {type(value).__name__}")
    if value.dtype.name not in dtypes:
        raise ValueError(f"dtype {value.dtype.name} not allowed (expected {' or '.join(dtypes)})")
    if value.ndim != len(shape) or any(
        s is not None and s != v for s, v in zip(shape, value.shape)
    ):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise ValueError(f"shape {tuple(value.shape)} does not match ({want})")
    if finite and value.dtype.kind == "f" and not np.isfinite(value).all():
        raise ValueError("contains NaN or infinite values")
    return value


class WireMessage(BaseModel):
    """Base of every protocol message: ``TYPE`` is its name on the wire."""

    model_config = ConfigDict(
        arbitrary_types_allowed=True, extra="ignore", validate_assignment=False
    )
    TYPE: ClassVar[str] = ""


class CameraFrame(WireMessage):
    """One RGBD view.

    color: (H, W, 3) uint8 RGB. depth: (H, W) uint16 millimetres or float32 metres,
    aligned to color; 0 (or NaN for float) means no measurement. K: (3, 3) pinhole
    intrinsics of color. T_world_camera: (4, 4) camera pose in the world frame.
    """

    name: str = Field(min_length=1)
    capture_time_ns: int = Field(ge=0)
    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray

    @field_validator("color")
    @classmethod
    def _color(cls, v: Any) -> np.ndarray:
        return check_array(v, ("uint8",), (None, None, 3))

    @field_validator("depth")
    @classmethod
    def _depth(cls, v: Any) -> np.ndarray:
        return check_array(v, ("uint16", "float32"), (None, None))

    @field_validator("K")
    @classmethod
    def _k(cls, v: Any) -> np.ndarray:
        return check_array(v, _FLOAT, (3, 3), finite=True)

    @field_validator("T_world_camera")
    @classmethod
    def _t(cls, v: Any) -> np.ndarray:
        v = check_array(v, _FLOAT, (4, 4), finite=True)
        if not np.allclose(v[3], [0, 0, 0, 1], atol=1e-6):
            raise ValueError("last row must be [0, 0, 0, 1]")
        return v

    @model_validator(mode="after")
    def _aligned(self) -> CameraFrame:
        if self.color.shape[:2] != self.depth.shape:
            raise ValueError(
                f"depth: shape {self.depth.shape} is not aligned to color {self.color.shape[:2]}"
            )
        return self

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width)."""
        return self.color.shape[0], self.color.shape[1]

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32, 0 where there is no measurement."""
        if self.depth.dtype == np.uint16:
            return self.depth.astype(np.float32) * np.float32(1e-3)
        return np.nan_to_num(self.depth, nan=0.0, posinf=0.0, neginf=0.0)


class Proprio(WireMessage):
    """Robot state at capture time.

    joint_pos: (J,) radians (ALOHA: 14 = per arm 6 joints + normalized gripper).
    ee_pose: (A, 4, 4) end-effector poses in the world frame, optional.
    gripper: (A,) normalized opening, 0 closed .. 1 open, optional.
    T_world_base: (A, 4, 4) arm base poses in the world frame, optional.
    """

    joint_pos: np.ndarray
    ee_pose: np.ndarray | None = None
    gripper: np.ndarray | None = None
    T_world_base: np.ndarray | None = None

    @field_validator("joint_pos")
    @classmethod
    def _q(cls, v: Any) -> np.ndarray:
        return check_array(v, _FLOAT, (None,), finite=True)

    @field_validator("ee_pose", "T_world_base")
    @classmethod
    def _poses(cls, v: Any) -> np.ndarray | None:
        return None if v is None else check_array(v, _FLOAT, (None, 4, 4), finite=True)

    @field_validator("gripper")
    @classmethod
    def _g(cls, v: Any) -> np.ndarray | None:
        return None if v is None else check_array(v, _FLOAT, (None,), finite=True)


class CommittedPrefix(WireMessage):
    """The actions a robot will execute before a chunk answering this observation can
    arrive (since 1.2, ``Observation.committed_prefix``; real-time chunking).

    actions: (n, D) float in the chunk's action space, action ``k`` for ``start_time_ns +
    k * dt * 1e9``. The first ``committed_steps`` (default: all n) are committed: the robot
    executes them whatever the server answers. Rows after them, when sent, are the rest
    of the plan the robot would follow (RTC's overlap: a soft target, never binding).
    ``delay_ms``: the delay estimate the client used (e.g. p90 of its recent
    capture -> chunk round trips), for logs and metrics.
    """

    actions: np.ndarray
    start_time_ns: int = Field(ge=0)
    dt: float = Field(gt=0, allow_inf_nan=False)
    committed_steps: int | None = Field(default=None, ge=1)
    delay_ms: float = Field(default=0.0, ge=0, allow_inf_nan=False)

    @field_validator("actions")
    @classmethod
    def _actions(cls, v: Any) -> np.ndarray:
        v = check_array(v, _FLOAT, (None, None), finite=True)
        if v.shape[0] < 1 or v.shape[1] < 1:
            raise ValueError(f"shape {tuple(v.shape)} holds no action")
        return v

    @model_validator(mode="after")
    def _committed(self) -> CommittedPrefix:
        if self.committed_steps is not None and self.committed_steps > self.actions.shape[0]:
            raise ValueError(
                f"committed_steps: {self.committed_steps} > the {self.actions.shape[0]} "
                "actions sent"
            )
        return self

    @property
    def n_committed(self) -> int:
        return self.actions.shape[0] if self.committed_steps is None else self.committed_steps

    def action_time_ns(self, k: int) -> int:
        return self.start_time_ns + round(k * self.dt * 1e9)


class Observation(WireMessage):
    """Bridge -> server, on ``{prefix}/robots/{robot_id}/obs`` (or the ``infer`` query).

    ``seq`` increases by one per observation within a bridge run; ``capture_time_ns``
    is the time the observation stands for (the bridge uses the latest camera time).
    ``demo_action`` (D,) is the teleoperator's or expert's action, for recording only.
    ``history_only`` (since 1.1): the server keeps this frame in the robot's history for
    the observation horizon but never answers it with a chunk nor runs a forward for it;
    False (and a sender older than 1.1) means a chunk for every streamed observation.
    ``committed_prefix`` (since 1.2, optional): the actions the robot executes before the
    answer can arrive; a server that conditions on it (``ActionChunk.prefix_steps > 0``)
    makes the chunk continue them. None (and a sender older than 1.2, and a server older
    than 1.2, which drops the key unread) means an unconditioned chunk.
    """

    TYPE: ClassVar[str] = "Observation"
    robot_id: str = Field(min_length=1)
    episode_id: str = Field(min_length=1)
    seq: int = Field(ge=0)
    capture_time_ns: int = Field(ge=0)
    cameras: list[CameraFrame] = Field(min_length=1)
    proprio: Proprio
    demo_action: np.ndarray | None = None
    demo_action_space: str | None = None
    history_only: bool = False
    committed_prefix: CommittedPrefix | None = None

    @field_validator("demo_action")
    @classmethod
    def _a(cls, v: Any) -> np.ndarray | None:
        return None if v is None else check_array(v, _FLOAT, (None,), finite=True)

    @model_validator(mode="after")
    def _unique_cameras(self) -> Observation:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"cameras: duplicate camera names {names}")
        return self

    def camera(self, name: str) -> CameraFrame:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)


class ActionChunk(WireMessage):
    """Server -> bridge, on ``{prefix}/robots/{robot_id}/actions``.

    actions: (H, D) float32; action ``i`` is meant for ``start_time_ns + i * dt * 1e9``.
    ``expires_time_ns``: a bridge must not start executing this chunk after it.
    ``timings``: per-stage server time in milliseconds (``fields``, ``policy``, ...).
    ``prefix_steps`` (since 1.2): how many leading actions were conditioned to reproduce the
    observation's ``committed_prefix`` (0: not conditioned, or an older server).
    """

    TYPE: ClassVar[str] = "ActionChunk"
    robot_id: str = Field(min_length=1)
    episode_id: str = ""
    obs_seq: int = Field(ge=0)
    obs_capture_time_ns: int = Field(ge=0)
    start_time_ns: int = Field(ge=0)
    dt: float = Field(gt=0, allow_inf_nan=False)
    actions: np.ndarray
    action_space: str
    # > 0: protobuf has no presence for scalars, so 0 there means "none"; an expiry
    # at the epoch would turn into "never expires" over gRPC.
    expires_time_ns: int | None = Field(default=None, gt=0)
    server_id: str = ""
    timings: dict[str, float] = Field(default_factory=dict)
    prefix_steps: int = Field(default=0, ge=0)

    @field_validator("actions")
    @classmethod
    def _actions(cls, v: Any) -> np.ndarray:
        return check_array(v, ("float32",), (None, None), finite=True)

    @field_validator("action_space")
    @classmethod
    def _space(cls, v: str) -> str:
        if v not in ACTION_SPACES:
            raise ValueError(f"unknown action space {v!r} (known: {', '.join(ACTION_SPACES)})")
        return v

    @model_validator(mode="after")
    def _dims(self) -> ActionChunk:
        per_arm = ACTION_SPACES[self.action_space]
        if self.actions.shape[1] % per_arm:
            raise ValueError(
                f"actions: dimension {self.actions.shape[1]} is not a multiple of "
                f"{per_arm} ({self.action_space})"
            )
        return self

    def action_time_ns(self, i: int) -> int:
        return self.start_time_ns + round(i * self.dt * 1e9)


class ServerInfo(WireMessage):
    """Reply of the ``{prefix}/servers/{server_id}/info`` queryable."""

    TYPE: ClassVar[str] = "ServerInfo"
    protocol_version: str = PROTOCOL_VERSION
    server_id: str
    state: ServerState
    policy_name: str = ""
    checkpoint_hash: str = ""
    cameras: list[str] = Field(default_factory=list)
    image_size: tuple[int, int] = (480, 640)  # (height, width)
    action_space: str = "joint_pos"
    action_dim: int = 14
    obs_horizon: int = 2
    obs_interval_s: float = Field(default=0.1, gt=0, allow_inf_nan=False)
    action_horizon: int = 8  # actions a bridge should execute per chunk
    chunk_horizon: int = 16  # actions in a chunk
    dt: float = Field(default=0.1, gt=0, allow_inf_nan=False)
    counters: dict[str, int] = Field(default_factory=dict)
    started_time_ns: int = 0
    workspace_box: list[float] = Field(default_factory=list)
    """(x0, y0, z0, x1, y1, z1) metres in ``workspace_frame``: an observation is served only
    when some depth point lands inside (empty: not known). Added in 1.0 as optional."""
    workspace_frame: str = ""
    """``world``, or ``base`` (the base of the arm the checkpoint names)."""
    prefix_mode: str = ""
    """How chunks honour an observation's committed prefix: ``none``, ``inpaint`` or ``rtc``
    (the server's ``--prefix-mode``); empty: not said (a server older than 1.2, or no
    model loaded yet). Added in 1.2 as optional."""
    inject_delay_ms: float = Field(default=0.0, ge=0, allow_inf_nan=False)
    """Experiments: the delay the server adds before sending each chunk (its
    ``--inject-delay-ms``; 0: none). Added in 1.2 as optional."""
    policy_backend: str = ""
    """The runtime serving the policy's encoder and denoiser: ``torch`` or ``onnx`` (empty:
    not said). Added in 1.2 as optional."""
    policy_backend_reason: str = ""
    """Why that backend: e.g. the ONNX-vs-torch check of ``policy_backend: auto`` and its
    measured difference, or why it fell back to torch. Added in 1.2 as optional."""
    num_inference_steps: int = Field(default=0, ge=0)
    """Denoising steps per chunk the server runs (0: not said). Added in 1.2 as optional."""


class Error(WireMessage):
    """Server -> bridge on ``{prefix}/robots/{robot_id}/errors`` or as a query's error reply."""

    TYPE: ClassVar[str] = "Error"
    code: str
    field: str = ""
    message: str
    robot_id: str = ""
    seq: int | None = None
    server_id: str = ""
    episode_id: str = ""
    """The episode of the frame at fault, when it could be read (with ``seq``)."""


class FieldsDebug(WireMessage):
    """Server -> viewers on ``{prefix}/robots/{robot_id}/fields``: what a chunk was computed from.

    points: (K, 3) float32 world frame; semantic: (K, M) float32 in [0, 1].
    """

    TYPE: ClassVar[str] = "FieldsDebug"
    robot_id: str
    obs_seq: int
    capture_time_ns: int
    points: np.ndarray
    semantic: np.ndarray
    channels: list[str] = Field(default_factory=list)

    @field_validator("points")
    @classmethod
    def _p(cls, v: Any) -> np.ndarray:
        return check_array(v, ("float32",), (None, 3))

    @field_validator("semantic")
    @classmethod
    def _s(cls, v: Any) -> np.ndarray:
        return check_array(v, ("float32",), (None, None))


MESSAGE_TYPES: dict[str, type[WireMessage]] = {
    m.TYPE: m for m in (Observation, ActionChunk, ServerInfo, Error, FieldsDebug)
}
Message = Observation | ActionChunk | ServerInfo | Error | FieldsDebug
