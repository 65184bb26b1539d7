from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class NdArray(_message.Message):
    __slots__ = ("dtype", "shape", "data", "codec")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    CODEC_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    codec: str
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ..., codec: _Optional[str] = ...) -> None: ...

class CameraFrame(_message.Message):
    __slots__ = ("name", "capture_time_ns", "color", "depth", "K", "T_world_camera")
    NAME_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_CAMERA_FIELD_NUMBER: _ClassVar[int]
    name: str
    capture_time_ns: int
    color: NdArray
    depth: NdArray
    K: NdArray
    T_world_camera: NdArray
    def __init__(self, name: _Optional[str] = ..., capture_time_ns: _Optional[int] = ..., color: _Optional[_Union[NdArray, _Mapping]] = ..., depth: _Optional[_Union[NdArray, _Mapping]] = ..., K: _Optional[_Union[NdArray, _Mapping]] = ..., T_world_camera: _Optional[_Union[NdArray, _Mapping]] = ...) -> None: ...

class Proprio(_message.Message):
    __slots__ = ("joint_pos", "ee_pose", "gripper", "T_world_base")
    JOINT_POS_FIELD_NUMBER: _ClassVar[int]
    EE_POSE_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_BASE_FIELD_NUMBER: _ClassVar[int]
    joint_pos: NdArray
    ee_pose: NdArray
    gripper: NdArray
    T_world_base: NdArray
    def __init__(self, joint_pos: _Optional[_Union[NdArray, _Mapping]] = ..., ee_pose: _Optional[_Union[NdArray, _Mapping]] = ..., gripper: _Optional[_Union[NdArray, _Mapping]] = ..., T_world_base: _Optional[_Union[NdArray, _Mapping]] = ...) -> None: ...

class CommittedPrefix(_message.Message):
    __slots__ = ("actions", "start_time_ns", "dt", "committed_steps", "delay_ms")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    START_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_STEPS_FIELD_NUMBER: _ClassVar[int]
    DELAY_MS_FIELD_NUMBER: _ClassVar[int]
    actions: NdArray
    start_time_ns: int
    dt: float
    committed_steps: int
    delay_ms: float
    def __init__(self, actions: _Optional[_Union[NdArray, _Mapping]] = ..., start_time_ns: _Optional[int] = ..., dt: _Optional[float] = ..., committed_steps: _Optional[int] = ..., delay_ms: _Optional[float] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("protocol_version", "robot_id", "episode_id", "seq", "capture_time_ns", "cameras", "proprio", "demo_action", "demo_action_space", "history_only", "committed_prefix")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    PROPRIO_FIELD_NUMBER: _ClassVar[int]
    DEMO_ACTION_FIELD_NUMBER: _ClassVar[int]
    DEMO_ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    HISTORY_ONLY_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_PREFIX_FIELD_NUMBER: _ClassVar[int]
    protocol_version: str
    robot_id: str
    episode_id: str
    seq: int
    capture_time_ns: int
    cameras: _containers.RepeatedCompositeFieldContainer[CameraFrame]
    proprio: Proprio
    demo_action: NdArray
    demo_action_space: str
    history_only: bool
    committed_prefix: CommittedPrefix
    def __init__(self, protocol_version: _Optional[str] = ..., robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., seq: _Optional[int] = ..., capture_time_ns: _Optional[int] = ..., cameras: _Optional[_Iterable[_Union[CameraFrame, _Mapping]]] = ..., proprio: _Optional[_Union[Proprio, _Mapping]] = ..., demo_action: _Optional[_Union[NdArray, _Mapping]] = ..., demo_action_space: _Optional[str] = ..., history_only: _Optional[bool] = ..., committed_prefix: _Optional[_Union[CommittedPrefix, _Mapping]] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("protocol_version", "robot_id", "episode_id", "obs_seq", "obs_capture_time_ns", "start_time_ns", "dt", "actions", "action_space", "expires_time_ns", "server_id", "timings", "prefix_steps")
    class TimingsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OBS_SEQ_FIELD_NUMBER: _ClassVar[int]
    OBS_CAPTURE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    START_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    EXPIRES_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    PREFIX_STEPS_FIELD_NUMBER: _ClassVar[int]
    protocol_version: str
    robot_id: str
    episode_id: str
    obs_seq: int
    obs_capture_time_ns: int
    start_time_ns: int
    dt: float
    actions: NdArray
    action_space: str
    expires_time_ns: int
    server_id: str
    timings: _containers.ScalarMap[str, float]
    prefix_steps: int
    def __init__(self, protocol_version: _Optional[str] = ..., robot_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., obs_seq: _Optional[int] = ..., obs_capture_time_ns: _Optional[int] = ..., start_time_ns: _Optional[int] = ..., dt: _Optional[float] = ..., actions: _Optional[_Union[NdArray, _Mapping]] = ..., action_space: _Optional[str] = ..., expires_time_ns: _Optional[int] = ..., server_id: _Optional[str] = ..., timings: _Optional[_Mapping[str, float]] = ..., prefix_steps: _Optional[int] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "field", "message", "robot_id", "seq", "server_id", "episode_id")
    CODE_FIELD_NUMBER: _ClassVar[int]
    FIELD_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    code: str
    field: str
    message: str
    robot_id: str
    seq: int
    server_id: str
    episode_id: str
    def __init__(self, code: _Optional[str] = ..., field: _Optional[str] = ..., message: _Optional[str] = ..., robot_id: _Optional[str] = ..., seq: _Optional[int] = ..., server_id: _Optional[str] = ..., episode_id: _Optional[str] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("protocol_version", "server_id", "state", "policy_name", "checkpoint_hash", "cameras", "image_height", "image_width", "action_space", "action_dim", "obs_horizon", "obs_interval_s", "action_horizon", "chunk_horizon", "dt", "counters", "started_time_ns", "workspace_box", "workspace_frame", "prefix_mode", "inject_delay_ms", "policy_backend", "policy_backend_reason", "num_inference_steps")
    class CountersEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    POLICY_NAME_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_HASH_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    IMAGE_WIDTH_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    OBS_HORIZON_FIELD_NUMBER: _ClassVar[int]
    OBS_INTERVAL_S_FIELD_NUMBER: _ClassVar[int]
    ACTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    CHUNK_HORIZON_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    STARTED_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    WORKSPACE_BOX_FIELD_NUMBER: _ClassVar[int]
    WORKSPACE_FRAME_FIELD_NUMBER: _ClassVar[int]
    PREFIX_MODE_FIELD_NUMBER: _ClassVar[int]
    INJECT_DELAY_MS_FIELD_NUMBER: _ClassVar[int]
    POLICY_BACKEND_FIELD_NUMBER: _ClassVar[int]
    POLICY_BACKEND_REASON_FIELD_NUMBER: _ClassVar[int]
    NUM_INFERENCE_STEPS_FIELD_NUMBER: _ClassVar[int]
    protocol_version: str
    server_id: str
    state: str
    policy_name: str
    checkpoint_hash: str
    cameras: _containers.RepeatedScalarFieldContainer[str]
    image_height: int
    image_width: int
    action_space: str
    action_dim: int
    obs_horizon: int
    obs_interval_s: float
    action_horizon: int
    chunk_horizon: int
    dt: float
    counters: _containers.ScalarMap[str, int]
    started_time_ns: int
    workspace_box: _containers.RepeatedScalarFieldContainer[float]
    workspace_frame: str
    prefix_mode: str
    inject_delay_ms: float
    policy_backend: str
    policy_backend_reason: str
    num_inference_steps: int
    def __init__(self, protocol_version: _Optional[str] = ..., server_id: _Optional[str] = ..., state: _Optional[str] = ..., policy_name: _Optional[str] = ..., checkpoint_hash: _Optional[str] = ..., cameras: _Optional[_Iterable[str]] = ..., image_height: _Optional[int] = ..., image_width: _Optional[int] = ..., action_space: _Optional[str] = ..., action_dim: _Optional[int] = ..., obs_horizon: _Optional[int] = ..., obs_interval_s: _Optional[float] = ..., action_horizon: _Optional[int] = ..., chunk_horizon: _Optional[int] = ..., dt: _Optional[float] = ..., counters: _Optional[_Mapping[str, int]] = ..., started_time_ns: _Optional[int] = ..., workspace_box: _Optional[_Iterable[float]] = ..., workspace_frame: _Optional[str] = ..., prefix_mode: _Optional[str] = ..., inject_delay_ms: _Optional[float] = ..., policy_backend: _Optional[str] = ..., policy_backend_reason: _Optional[str] = ..., num_inference_steps: _Optional[int] = ...) -> None: ...

class GetInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class StreamReply(_message.Message):
    __slots__ = ("chunk", "error")
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    chunk: ActionChunk
    error: Error
    def __init__(self, chunk: _Optional[_Union[ActionChunk, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...
