"""Protocol error codes <-> gRPC status codes, and the Error carried in trailing metadata.

A failed RPC carries the full :class:`~gendp_protocols.messages.Error` as serialized
protobuf in the trailing metadata key ``gendp-error-bin``; the status message repeats it
as ``"<field>: <message>"`` for generic gRPC tools.
"""

from __future__ import annotations

import grpc

from gendp_protocols import errors
from gendp_protocols.messages import Error
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import error_from_pb, error_to_pb

ERROR_METADATA_KEY = "gendp-error-bin"

STATUS_OF_CODE: dict[str, grpc.StatusCode] = {
    errors.MALFORMED: grpc.StatusCode.INVALID_ARGUMENT,
    errors.INVALID_FIELD: grpc.StatusCode.INVALID_ARGUMENT,
    errors.UNKNOWN_TYPE: grpc.StatusCode.INVALID_ARGUMENT,
    errors.CAMERA_MISMATCH: grpc.StatusCode.INVALID_ARGUMENT,
    errors.VERSION: grpc.StatusCode.FAILED_PRECONDITION,
    errors.TOO_LARGE: grpc.StatusCode.RESOURCE_EXHAUSTED,
    errors.RESOURCE_EXHAUSTED: grpc.StatusCode.RESOURCE_EXHAUSTED,
    errors.UNKNOWN_ROBOT: grpc.StatusCode.NOT_FOUND,
    errors.STALE: grpc.StatusCode.DEADLINE_EXCEEDED,
    errors.NOT_READY: grpc.StatusCode.UNAVAILABLE,
    errors.INFERENCE_FAILED: grpc.StatusCode.INTERNAL,
    errors.PERMISSION_DENIED: grpc.StatusCode.PERMISSION_DENIED,
    errors.CONFLICT: grpc.StatusCode.ABORTED,
}

CODE_OF_STATUS: dict[grpc.StatusCode, str] = {
    grpc.StatusCode.INVALID_ARGUMENT: errors.INVALID_FIELD,
    grpc.StatusCode.FAILED_PRECONDITION: errors.VERSION,
    grpc.StatusCode.RESOURCE_EXHAUSTED: errors.TOO_LARGE,
    grpc.StatusCode.NOT_FOUND: errors.UNKNOWN_ROBOT,
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline_exceeded",
    grpc.StatusCode.UNAVAILABLE: "unavailable",
    grpc.StatusCode.INTERNAL: errors.INFERENCE_FAILED,
    grpc.StatusCode.PERMISSION_DENIED: errors.PERMISSION_DENIED,
    grpc.StatusCode.ABORTED: errors.CONFLICT,
}


def status_of(error: Error) -> grpc.StatusCode:
    return STATUS_OF_CODE.get(error.code, grpc.StatusCode.UNKNOWN)


def error_metadata(error: Error) -> tuple[tuple[str, bytes], ...]:
    return ((ERROR_METADATA_KEY, error_to_pb(error).SerializeToString()),)


def error_details(error: Error) -> str:
    return f"{error.field}: {error.message}" if error.field else error.message


def error_from_rpc(e: grpc.RpcError) -> Error:
    """The Error a failed call carries, or one made from its status code and details."""
    for key, value in e.trailing_metadata() or ():
        if key == ERROR_METADATA_KEY:
            return error_from_pb(pb.Error.FromString(value))
    code = e.code()
    return Error(
        code=CODE_OF_STATUS.get(code, code.name.lower() if code else "unknown"),
        message=e.details() or "",
    )
