"""The one error type every decoder and validator raises."""

from __future__ import annotations


class ProtocolError(ValueError):
    """A message that cannot be accepted.

    ``field`` names what is wrong as a dotted path (``cameras[2].depth``), ``code``
    is a short machine-readable reason that also appears on the wire in
    :class:`gendp_protocols.messages.Error`.
    """

    def __init__(self, field: str, message: str, code: str = "invalid_field") -> None:
        self.field = field
        self.code = code
        self.detail = message
        self.seq: int | None = None
        """The message's ``seq`` when it could be read before the failure (else None)."""
        self.episode_id: str | None = None
        super().__init__(f"{field}: {message}" if field else message)


# Error codes used on the wire (Error.code).
MALFORMED = "malformed"  # not msgpack, truncated, not a map
VERSION = "version_mismatch"  # newer major protocol version
UNKNOWN_TYPE = "unknown_type"
INVALID_FIELD = "invalid_field"  # missing field, wrong dtype, shape or value
TOO_LARGE = "too_large"
CAMERA_MISMATCH = "camera_mismatch"  # camera set or image size the server does not expect
UNKNOWN_ROBOT = "unknown_robot"
STALE = "stale"  # observation older than the server's maximum age
INFERENCE_FAILED = "inference_failed"
NOT_READY = "not_ready"
RESOURCE_EXHAUSTED = "resource_exhausted"  # the server tracks as many robots as it may
PERMISSION_DENIED = "permission_denied"  # the caller's identity may not act for this robot
CONFLICT = "conflict"  # the robot id is being served over another transport right now
