"""msgpack codec for protocol v1 messages. No pickle anywhere.

Wire layout: a msgpack map ``{"v": "1.0", "type": "Observation", ...fields}``.
An array is a map ``{"__nd__": codec, "dtype": str, "shape": [...], "data": bytes}``
with codec ``raw`` (C-order bytes), ``jpeg`` (uint8 HxWx3 colour, lossy), ``zstd`` or
``lz4`` (lossless, any dtype). Raw arrays decode with ``np.frombuffer`` on the bytes
msgpack produced, so they are read-only views and no further copy is made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import msgpack
import numpy as np
import pydantic

from gendp_protocols.errors import MALFORMED, TOO_LARGE, UNKNOWN_TYPE, VERSION, ProtocolError
from gendp_protocols.messages import (
    MESSAGE_TYPES,
    PROTOCOL_MAJOR,
    PROTOCOL_VERSION,
    CameraFrame,
    _Message,
)

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
"""Default payload limit: four 1280x720 RGBD frames fit with room to spare."""

_ALLOWED_DTYPES = {"uint8", "uint16", "int32", "int64", "float16", "float32", "float64", "bool"}

M = TypeVar("M", bound=_Message)


@dataclass(frozen=True)
class Compression:
    """How camera images travel. ``raw`` is fastest on one host; across a network
    use JPEG colour and lossless (zstd/lz4) depth."""

    color: Literal["raw", "jpeg"] = "raw"
    depth: Literal["raw", "zstd", "lz4"] = "raw"
    jpeg_quality: int = 90
    zstd_level: int = 1


RAW = Compression()
COMPRESSED = Compression(color="jpeg", depth="zstd")


def _encode_array(a: np.ndarray, codec: str = "raw", opts: Compression = RAW) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    if codec == "raw":
        data: bytes | memoryview = memoryview(a).cast("B")
    elif codec == "jpeg":
        import simplejpeg

        data = simplejpeg.encode_jpeg(a, quality=opts.jpeg_quality, colorspace="RGB")
    elif codec == "zstd":
        from numcodecs import Zstd

        data = Zstd(level=opts.zstd_level).encode(a)
    elif codec == "lz4":
        from numcodecs import LZ4

        data = LZ4().encode(a)
    else:
        raise ValueError(f"unknown array codec {codec!r}")
    return {"__nd__": codec, "dtype": a.dtype.name, "shape": list(a.shape), "data": data}


def _decode_array(d: dict[str, Any], path: str, max_bytes: int) -> np.ndarray:
    try:
        codec, dtype, shape, data = d["__nd__"], d["dtype"], d["shape"], d["data"]
    except KeyError as e:
        raise ProtocolError(path, f"array is missing {e.args[0]!r}", MALFORMED) from None
    if dtype not in _ALLOWED_DTYPES:
        raise ProtocolError(path, f"dtype {dtype!r} is not allowed", "invalid_field")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ProtocolError(path, f"shape {shape!r} is not a list of non-negative ints", MALFORMED)
    if not isinstance(data, bytes):
        raise ProtocolError(path, "array data is not bytes", MALFORMED)
    dt = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if nbytes > max_bytes:
        raise ProtocolError(
            path, f"array of {nbytes} bytes exceeds the limit {max_bytes}", TOO_LARGE
        )
    try:
        if codec == "raw":
            raw: bytes = data
        elif codec == "jpeg":
            import simplejpeg

            img = simplejpeg.decode_jpeg(data, colorspace="RGB")
            if list(img.shape) != shape or dtype != "uint8":
                raise ProtocolError(path, f"JPEG decodes to {img.shape}, header says {shape}")
            return img
        elif codec in ("zstd", "lz4"):
            from numcodecs import LZ4, Zstd

            raw = bytes((Zstd() if codec == "zstd" else LZ4()).decode(data))
        else:
            raise ProtocolError(path, f"unknown array codec {codec!r}", MALFORMED)
    except ProtocolError:
        raise
    except Exception as e:  # corrupt compressed data
        raise ProtocolError(path, f"cannot decode {codec} data: {e}", MALFORMED) from None
    if len(raw) != nbytes:
        raise ProtocolError(
            path,
            f"data has {len(raw)} bytes, dtype {dtype} and shape {shape} need {nbytes}",
            MALFORMED,
        )
    return np.frombuffer(raw, dtype=dt).reshape(shape)


def _to_wire(value: Any, opts: Compression) -> Any:
    if isinstance(value, np.ndarray):
        return _encode_array(value)
    if isinstance(value, CameraFrame):
        out = {k: _to_wire(getattr(value, k), opts) for k in type(value).model_fields}
        out["color"] = _encode_array(value.color, opts.color, opts)
        depth_codec = opts.depth
        out["depth"] = _encode_array(value.depth, depth_codec, opts)
        return out
    if isinstance(value, pydantic.BaseModel):
        return {k: _to_wire(getattr(value, k), opts) for k in type(value).model_fields}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v, opts) for v in value]
    if isinstance(value, dict):
        return {k: _to_wire(v, opts) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _from_wire(value: Any, path: str, max_bytes: int) -> Any:
    if isinstance(value, dict):
        if "__nd__" in value:
            return _decode_array(value, path, max_bytes)
        return {
            k: _from_wire(v, f"{path}.{k}" if path else str(k), max_bytes) for k, v in value.items()
        }
    if isinstance(value, list):
        return [_from_wire(v, f"{path}[{i}]", max_bytes) for i, v in enumerate(value)]
    return value


def _loc_to_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def validation_error(e: pydantic.ValidationError) -> ProtocolError:
    """The first problem of a pydantic error, as a ProtocolError naming its field."""
    first = e.errors()[0]
    msg = first["msg"].removeprefix("Value error, ")
    path = _loc_to_path(first["loc"])
    # model-level validators name their field in the message ("depth: ...").
    if ": " in msg and " " not in msg.split(": ", 1)[0]:
        sub, msg = msg.split(": ", 1)
        path = f"{path}.{sub}" if path else sub
    return ProtocolError(path, msg, "invalid_field")


def encode(msg: _Message, compression: Compression = RAW) -> bytes:
    """Encode a message to bytes."""
    if not msg.TYPE:
        raise TypeError(f"{type(msg).__name__} is not a top-level message")
    body = _to_wire(msg, compression)
    body["v"] = PROTOCOL_VERSION
    body["type"] = msg.TYPE
    return msgpack.packb(body, use_bin_type=True)


def decode(
    buf: bytes | bytearray | memoryview,
    expect: type[M] | tuple[type[_Message], ...] | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Any:
    """Decode and validate a message. Raises :class:`ProtocolError` naming the field.

    ``expect`` restricts the accepted type(s); ``max_bytes`` bounds the payload and
    every decoded array.
    """
    if len(buf) > max_bytes:
        raise ProtocolError(
            "payload", f"{len(buf)} bytes exceed the limit of {max_bytes}", TOO_LARGE
        )
    try:
        raw = msgpack.unpackb(buf, raw=False, strict_map_key=True, max_bin_len=max_bytes)
    except Exception as e:
        raise ProtocolError(
            "payload", f"not a valid msgpack message ({type(e).__name__}: {e})", MALFORMED
        ) from None
    if not isinstance(raw, dict):
        raise ProtocolError("payload", f"expected a map, got {type(raw).__name__}", MALFORMED)
    version = raw.pop("v", None)
    if not isinstance(version, str):
        raise ProtocolError("v", "protocol version is missing or not a string", MALFORMED)
    try:
        major = int(version.split(".", 1)[0])
    except ValueError:
        raise ProtocolError(
            "v", f"protocol version {version!r} is not 'MAJOR.MINOR'", MALFORMED
        ) from None
    if major != PROTOCOL_MAJOR:
        raise ProtocolError(
            "v", f"protocol version {version} is not compatible with {PROTOCOL_VERSION}", VERSION
        )
    type_name = raw.pop("type", None)
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise ProtocolError("type", f"unknown message type {type_name!r}", UNKNOWN_TYPE)
    if expect is not None:
        allowed = expect if isinstance(expect, tuple) else (expect,)
        if cls not in allowed:
            names = ", ".join(c.TYPE for c in allowed)
            raise ProtocolError("type", f"expected {names}, got {type_name}", UNKNOWN_TYPE)
    body = _from_wire(raw, "", max_bytes)
    try:
        return cls.model_validate(body)
    except pydantic.ValidationError as e:
        raise validation_error(e) from None
