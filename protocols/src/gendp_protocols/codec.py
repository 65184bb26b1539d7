"""msgpack codec for protocol v1 messages. No pickle anywhere.

Wire layout: a msgpack map ``{"v": "1.0", "type": "Observation", ...fields}``.
An array is a map ``{"__nd__": codec, "dtype": str, "shape": [...], "data": bytes}``
with codec ``raw`` (C-order little-endian bytes), ``jpeg`` (uint8 (H, W, 3) colour,
lossy), ``zstd`` or ``lz4`` (lossless, any dtype). Raw arrays decode with
``np.frombuffer`` on the bytes msgpack produced, so they are read-only views and no
further copy is made; compressed arrays decompress straight into one buffer whose size
is fixed by dtype and shape before any work is done. The decoded sizes of all arrays of a
message together may not exceed ``max_bytes`` and a message holds at most
:data:`MAX_ARRAYS` arrays, both checked before an array is decompressed (no decompression
bombs, one array or many).

Decoding is schema-guided: fields the receiver does not know are dropped unread (the
minor-version rule), so a newer sender's extra arrays never cost a decode.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import msgpack
import numpy as np
import pydantic

from gendp_protocols.errors import (
    INVALID_FIELD,
    MALFORMED,
    TOO_LARGE,
    UNKNOWN_TYPE,
    VERSION,
    ProtocolError,
)
from gendp_protocols.messages import (
    MESSAGE_TYPES,
    PROTOCOL_MAJOR,
    PROTOCOL_VERSION,
    CameraFrame,
    WireMessage,
)

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
"""Default payload limit: four 1280x720 RGBD frames fit with room to spare."""

_ALLOWED_DTYPES = {"uint8", "uint16", "int32", "int64", "float16", "float32", "float64", "bool"}
ARRAY_CODECS = ("raw", "jpeg", "zstd", "lz4")
MAX_ARRAYS = 128
"""Most arrays one message may carry (an observation has 4 per camera and 4 of proprio)."""

M = TypeVar("M", bound=WireMessage)


@dataclass(frozen=True)
class Compression:
    """How camera images travel. ``raw`` is fastest on one host; across a network
    use JPEG colour and lossless (zstd/lz4) depth. Only ``CameraFrame.color`` and
    ``CameraFrame.depth`` are ever compressed; every other array travels raw."""

    color: Literal["raw", "jpeg"] = "raw"
    depth: Literal["raw", "zstd", "lz4"] = "raw"
    jpeg_quality: int = 90
    zstd_level: int = 1

    def __post_init__(self) -> None:
        if self.color not in ("raw", "jpeg"):
            raise ValueError(f"Compression.color {self.color!r} must be 'raw' or 'jpeg'")
        if self.depth not in ("raw", "zstd", "lz4"):
            raise ValueError(f"Compression.depth {self.depth!r} must be 'raw', 'zstd' or 'lz4'")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"Compression.jpeg_quality {self.jpeg_quality} must be in 1..100")
        if not 1 <= self.zstd_level <= 22:
            raise ValueError(f"Compression.zstd_level {self.zstd_level} must be in 1..22")


RAW = Compression()
COMPRESSED = Compression(color="jpeg", depth="zstd")


def encode_array(a: np.ndarray, codec: str = "raw", opts: Compression = RAW) -> dict[str, Any]:
    """One array as its wire map (``data`` may be a memoryview of ``a`` for ``raw``)."""
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    if codec == "raw":
        data: bytes | memoryview = memoryview(a).cast("B") if a.size else b""
    elif codec == "jpeg":
        import simplejpeg

        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"jpeg needs a uint8 (H, W, 3) array, got {a.dtype} {a.shape}")
        data = simplejpeg.encode_jpeg(a, quality=opts.jpeg_quality, colorspace="RGB")
    elif codec == "zstd":
        from numcodecs import Zstd

        data = Zstd(level=opts.zstd_level).encode(a)
    elif codec == "lz4":
        from numcodecs import LZ4

        data = LZ4().encode(a)
    else:
        raise ValueError(f"unknown array codec {codec!r} (known: {', '.join(ARRAY_CODECS)})")
    return {"__nd__": codec, "dtype": a.dtype.name, "shape": list(a.shape), "data": data}


def _zstd_content_size(data: bytes) -> int | None:
    """The decompressed size a zstd frame header declares, or None if it declares none."""
    if len(data) < 5 or data[:4] != b"\x28\xb5\x2f\xfd":
        raise ValueError("not a zstd frame")
    fhd = data[4]
    fcs_flag, single_segment, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    pos = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dict_flag]
    n = (1 if single_segment else 0, 2, 4, 8)[fcs_flag]
    if n == 0:
        return None
    if len(data) < pos + n:
        raise ValueError("truncated zstd frame header")
    size = int.from_bytes(data[pos : pos + n], "little")
    return size + 256 if n == 2 else size


def _declared_size(codec: str, data: bytes) -> int | None:
    if codec == "zstd":
        return _zstd_content_size(data)
    if len(data) < 4:  # numcodecs LZ4: 4-byte little-endian size, then one LZ4 block
        raise ValueError("truncated lz4 header")
    return int.from_bytes(data[:4], "little")


class DecodeBudget:
    """What is left of one message's decode allowance: bytes and number of arrays."""

    def __init__(self, max_bytes: int) -> None:
        self.limit = max_bytes
        self.bytes = max_bytes
        self.arrays = MAX_ARRAYS

    def take(self, path: str, nbytes: int) -> None:
        self.arrays -= 1
        if self.arrays < 0:
            raise ProtocolError(path, f"more than {MAX_ARRAYS} arrays in one message", TOO_LARGE)
        self.bytes -= nbytes
        if self.bytes < 0:
            raise ProtocolError(
                path,
                f"arrays of the message decode to more than the limit of {self.limit} bytes",
                TOO_LARGE,
            )


def decode_array(
    d: dict[str, Any], path: str, max_bytes: int, budget: DecodeBudget | None = None
) -> np.ndarray:
    """A wire map back to an array; every failure is a ProtocolError naming ``path``.
    ``budget`` (the message's allowance) is charged before anything is decompressed."""
    try:
        codec, dtype, shape, data = d["__nd__"], d["dtype"], d["shape"], d["data"]
    except KeyError as e:
        raise ProtocolError(path, f"array is missing {e.args[0]!r}", MALFORMED) from None
    if codec not in ARRAY_CODECS:
        raise ProtocolError(path, f"unknown array codec {codec!r}", MALFORMED)
    if not isinstance(dtype, str) or dtype not in _ALLOWED_DTYPES:
        raise ProtocolError(path, f"dtype {dtype!r} is not allowed", INVALID_FIELD)
    if not isinstance(shape, (list, tuple)) or not all(type(s) is int and s >= 0 for s in shape):
        raise ProtocolError(path, f"shape {shape!r} is not a list of non-negative ints", MALFORMED)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(path, "array data is not bytes", MALFORMED)
    shape = list(shape)
    dt = np.dtype(dtype)
    nbytes = math.prod(shape) * dt.itemsize
    if nbytes > max_bytes:
        raise ProtocolError(
            path, f"array of {nbytes} bytes exceeds the limit {max_bytes}", TOO_LARGE
        )
    if budget is not None:
        budget.take(path, nbytes)
    if codec == "raw":
        if len(data) != nbytes:
            raise ProtocolError(
                path,
                f"data has {len(data)} bytes, dtype {dtype} and shape {shape} need {nbytes}",
                MALFORMED,
            )
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if codec == "jpeg":
        import simplejpeg

        if dtype != "uint8" or len(shape) != 3 or shape[2] != 3:
            raise ProtocolError(
                path, f"jpeg carries uint8 (H, W, 3), header says {dtype} {shape}", INVALID_FIELD
            )
        try:
            h, w, _, _ = simplejpeg.decode_jpeg_header(bytes(data))
            if [h, w] != shape[:2]:
                raise ProtocolError(path, f"JPEG is {h}x{w}, header says {shape}", MALFORMED)
            return simplejpeg.decode_jpeg(bytes(data), colorspace="RGB")
        except ProtocolError:
            raise
        except Exception as e:
            raise ProtocolError(path, f"cannot decode jpeg data: {e}", MALFORMED) from None
    from numcodecs import LZ4, Zstd

    try:
        declared = _declared_size(codec, bytes(data[:32]))
        if declared is not None and declared != nbytes:
            raise ProtocolError(
                path,
                f"{codec} data decompresses to {declared} bytes, dtype {dtype} and shape "
                f"{shape} need {nbytes}",
                MALFORMED,
            )
        out = np.empty(nbytes, dtype=np.uint8)
        if nbytes:
            (Zstd() if codec == "zstd" else LZ4()).decode(data, out=out)
    except ProtocolError:
        raise
    except Exception as e:  # corrupt compressed data
        raise ProtocolError(path, f"cannot decode {codec} data: {e}", MALFORMED) from None
    return out.view(dt).reshape(shape)


def _to_wire(value: Any, opts: Compression) -> Any:
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, CameraFrame):
        out: dict[str, Any] = {}
        for k in type(value).model_fields:
            v = getattr(value, k)
            if k == "color":
                out[k] = encode_array(v, opts.color, opts)
            elif k == "depth":
                out[k] = encode_array(v, opts.depth, opts)
            else:
                out[k] = _to_wire(v, opts)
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


def _nested_model(annotation: Any) -> tuple[type[pydantic.BaseModel] | None, bool]:
    """(model class, is_list) when a field holds a model or a list of models."""
    if isinstance(annotation, type) and issubclass(annotation, pydantic.BaseModel):
        return annotation, False
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        for a in args:
            m, is_list = _nested_model(a)
            if m is not None:
                return m, is_list
    if origin in (list, tuple) and args:
        m, _ = _nested_model(args[0])
        if m is not None:
            return m, True
    return None, False


def _from_wire(
    value: Any,
    path: str,
    max_bytes: int,
    model: type[pydantic.BaseModel] | None = None,
    budget: DecodeBudget | None = None,
) -> Any:
    """Wire values to python; arrays decoded; with ``model``, unknown keys dropped."""
    if budget is None:
        budget = DecodeBudget(max_bytes)
    if isinstance(value, dict):
        if "__nd__" in value:
            return decode_array(value, path, max_bytes, budget)
        if model is not None:
            out = {}
            for name, info in model.model_fields.items():
                if name in value:
                    sub, is_list = _nested_model(info.annotation)
                    p = f"{path}.{name}" if path else name
                    v = value[name]
                    if is_list and isinstance(v, list):
                        out[name] = [
                            _from_wire(x, f"{p}[{i}]", max_bytes, sub, budget)
                            for i, x in enumerate(v)
                        ]
                    else:
                        out[name] = _from_wire(v, p, max_bytes, sub, budget)
            return out
        return {
            k: _from_wire(v, f"{path}.{k}" if path else str(k), max_bytes, None, budget)
            for k, v in value.items()
        }
    if isinstance(value, list):
        return [_from_wire(v, f"{path}[{i}]", max_bytes, None, budget) for i, v in enumerate(value)]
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
    return ProtocolError(path, msg, INVALID_FIELD)


def encode(msg: WireMessage, compression: Compression = RAW) -> bytes:
    """Encode a top-level message to bytes (colour/depth compressed per ``compression``)."""
    if not msg.TYPE:
        raise TypeError(f"{type(msg).__name__} is not a top-level message")
    body = _to_wire(msg, compression)
    body["v"] = PROTOCOL_VERSION
    body["type"] = msg.TYPE
    return msgpack.packb(body, use_bin_type=True)


def decode(
    buf: bytes | bytearray | memoryview,
    expect: type[M] | tuple[type[WireMessage], ...] | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> Any:
    """Decode and validate a message. Raises :class:`ProtocolError` naming the field.

    ``expect`` restricts the accepted type(s); ``max_bytes`` bounds the payload and the
    decoded (decompressed) arrays of the message together. A ProtocolError raised once the
    message's map is read carries its ``seq`` and ``episode_id`` when those are readable.
    """
    size = memoryview(buf).nbytes
    if size > max_bytes:
        raise ProtocolError("payload", f"{size} bytes exceed the limit of {max_bytes}", TOO_LARGE)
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
        major, _minor = (int(p) for p in version.split("."))
    except ValueError:
        raise ProtocolError(
            "v", f"protocol version {version!r} is not 'MAJOR.MINOR'", MALFORMED
        ) from None
    if major != PROTOCOL_MAJOR:
        raise ProtocolError(
            "v", f"protocol version {version} is not compatible with {PROTOCOL_VERSION}", VERSION
        )
    try:
        return _decode_map(raw, version, expect, max_bytes)
    except ProtocolError as e:
        seq, episode = raw.get("seq"), raw.get("episode_id")
        e.seq = seq if type(seq) is int and seq >= 0 else None
        e.episode_id = episode if isinstance(episode, str) else None
        raise


def _decode_map(
    raw: dict[Any, Any],
    version: str,
    expect: type[WireMessage] | tuple[type[WireMessage], ...] | None,
    max_bytes: int,
) -> Any:
    type_name = raw.pop("type", None)
    cls = MESSAGE_TYPES.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise ProtocolError("type", f"unknown message type {type_name!r}", UNKNOWN_TYPE)
    if expect is not None:
        allowed = expect if isinstance(expect, tuple) else (expect,)
        if cls not in allowed:
            names = ", ".join(c.TYPE for c in allowed)
            raise ProtocolError("type", f"expected {names}, got {type_name}", UNKNOWN_TYPE)
    try:
        body = _from_wire(raw, "", max_bytes, cls)
    except RecursionError:
        raise ProtocolError("payload", "nested too deeply", MALFORMED) from None
    try:
        return cls.model_validate(body)
    except pydantic.ValidationError as e:
        raise validation_error(e) from None
