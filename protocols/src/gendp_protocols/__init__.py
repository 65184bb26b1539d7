"""GenDP wire protocol v1: messages, codec, key expressions (no torch)."""

from gendp_protocols.codec import COMPRESSED, DEFAULT_MAX_BYTES, RAW, Compression, decode, encode
from gendp_protocols.errors import ProtocolError
from gendp_protocols.keys import DEFAULT_PREFIX, Keys
from gendp_protocols.messages import (
    ACTION_SPACES,
    PROTOCOL_VERSION,
    ActionChunk,
    CameraFrame,
    CommittedPrefix,
    Error,
    FieldsDebug,
    Observation,
    Proprio,
    ServerInfo,
)

__all__ = [
    "ACTION_SPACES",
    "COMPRESSED",
    "DEFAULT_MAX_BYTES",
    "DEFAULT_PREFIX",
    "PROTOCOL_VERSION",
    "RAW",
    "ActionChunk",
    "CameraFrame",
    "CommittedPrefix",
    "Compression",
    "Error",
    "FieldsDebug",
    "Keys",
    "Observation",
    "ProtocolError",
    "Proprio",
    "ServerInfo",
    "decode",
    "encode",
]
