"""msgpack codec for protocol v1: bytes <-> validated messages, no I/O.

``decode`` never raises anything but :class:`ProtocolError` (with a ``code`` from
``messages.ErrorCode``), whatever bytes it is given.
"""

from __future__ import annotations

import time
from typing import Any

import msgpack
from pydantic import ValidationError

from .messages import CONTROL_OPS, MESSAGE_TYPES, Control, Message
from .names import PROTOCOL_MAJOR

#: Largest datagram either side sends or accepts over UDP (no IP fragmentation on any path).
MAX_DATAGRAM = 1200
#: Largest message a client may send over WebSocket (server enforces it).
MAX_CLIENT_MESSAGE = 16 * 1024
#: Largest message a server sends over WebSocket (preview JPEGs are the big ones).
MAX_SERVER_MESSAGE = 1024 * 1024 + 4096
MAX_DEPTH = 8


class ProtocolError(ValueError):
    """A message could not be accepted.  ``code`` is a protocol error code."""

    def __init__(self, code: str, message: str, request_id: int | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        #: the ``id`` of the control request that failed, when it could be read
        self.request_id = request_id


class VersionError(ProtocolError):
    """The peer speaks an incompatible major version."""

    def __init__(self, version: Any, request_id: int | None = None) -> None:
        super().__init__(
            "version_mismatch",
            f"peer speaks protocol {_fmt_version(version)}, this side speaks {PROTOCOL_MAJOR}.x",
            request_id=request_id,
        )
        self.version = version


def _request_id(obj: dict[str, Any]) -> int | None:
    """The ``id`` of a control request whose other parts may be wrong, so that the error answering
    it carries the id (PROTOCOL.md 3.1: a UDP client retries until it gets the ack or error for
    its id, so an error without it was retried forever)."""
    if obj.get("type") != "control":
        return None
    rid = obj.get("id")
    return rid if type(rid) is int and 0 <= rid <= 0xFFFFFFFF else None


def _fmt_version(v: Any) -> str:
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return f"{v[0]}.{v[1]}"
    return repr(v)[:32]


def now_us() -> int:
    """Wall-clock time in integer microseconds since the Unix epoch (the protocol's clock)."""
    return time.time_ns() // 1000


def _depth_ok(obj: Any, depth: int = 0) -> bool:
    if depth > MAX_DEPTH:
        return False
    if isinstance(obj, dict):
        return all(_depth_ok(v, depth + 1) for v in obj.values())
    if isinstance(obj, list):
        return all(_depth_ok(v, depth + 1) for v in obj)
    return True


def unpack(data: bytes | bytearray | memoryview, *, max_size: int = MAX_CLIENT_MESSAGE) -> dict[str, Any]:
    """msgpack bytes -> a plain map with a compatible ``v``; raises ProtocolError."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("malformed", f"expected bytes, got {type(data).__name__}")
    n = len(data)
    if n > max_size:
        raise ProtocolError("too_large", f"{n} bytes exceeds the {max_size}-byte limit")
    if n == 0:
        raise ProtocolError("malformed", "empty message")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=max_size,
            max_bin_len=max_size,
            max_array_len=min(max_size, 4096),
            max_map_len=min(max_size, 256),
            max_ext_len=0,
        )
    except msgpack.ExtraData:
        raise ProtocolError("malformed", "trailing bytes after the message") from None
    except Exception as exc:  # msgpack raises several types for bad input; all are "malformed"
        raise ProtocolError("malformed", f"not valid msgpack ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise ProtocolError("malformed", f"a message is a map, got {type(obj).__name__}")
    if not _depth_ok(obj):
        raise ProtocolError("malformed", f"nested deeper than {MAX_DEPTH}")
    v = obj.get("v")
    # [major, minor]; like every array in the protocol a longer one is accepted and its extra
    # trailing elements ignored (PROTOCOL.md section 1: a minor version may append)
    if not (isinstance(v, list) and len(v) >= 2 and all(type(x) is int and 0 <= x <= 255 for x in v[:2])):
        raise ProtocolError("bad_message", "missing or invalid 'v' (expected [major, minor])",
                            request_id=_request_id(obj))
    if len(v) > 2:
        v = obj["v"] = v[:2]
    if v[0] != PROTOCOL_MAJOR:
        raise VersionError(v, request_id=_request_id(obj))
    if not isinstance(obj.get("type"), str):
        raise ProtocolError("bad_message", "missing or invalid 'type'")
    return obj


def from_map(obj: dict[str, Any]) -> Message:
    """A map from :func:`unpack` -> a validated message model; raises ProtocolError only."""
    kind = obj["type"]
    model = MESSAGE_TYPES.get(kind)
    if model is None:
        raise ProtocolError("unknown_type", f"unknown message type {kind[:32]!r}")
    try:
        msg = model.model_validate(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "message"
        raise ProtocolError("bad_message", f"{kind}: {where}: {first.get('msg', 'invalid')}",
                            request_id=_request_id(obj)) from None
    except Exception as exc:  # defensive: validation must never crash a receiver
        raise ProtocolError("bad_message", f"{kind}: {type(exc).__name__}", request_id=_request_id(obj)) from None
    if isinstance(msg, Control) and msg.op not in CONTROL_OPS:
        raise ProtocolError("unknown_op", f"unknown control operation {msg.op[:32]!r}", request_id=msg.id)
    return msg


def decode(data: bytes | bytearray | memoryview, *, max_size: int = MAX_CLIENT_MESSAGE) -> Message:
    """msgpack bytes -> a validated message model; raises ProtocolError only.

    ``max_size`` defaults to the client -> server WebSocket limit; a client decoding server
    messages passes ``MAX_SERVER_MESSAGE`` (WebSocket) or ``MAX_DATAGRAM`` (UDP).
    """
    return from_map(unpack(data, max_size=max_size))


def to_wire(msg: Message) -> dict[str, Any]:
    """A message as the plain map that goes on the wire (tuples become arrays)."""
    return msg.model_dump(mode="python")


def encode(msg: Message, *, max_size: int | None = None) -> bytes:
    """A message -> msgpack bytes.  Floats go out as float32 (timestamps are integers).

    Raises ProtocolError: ``too_large`` over ``max_size``, ``bad_message`` for content msgpack
    cannot carry (an object of no msgpack type, a float beyond float32's range, an integer
    beyond 64 bits)."""
    try:
        data: bytes = msgpack.packb(to_wire(msg), use_bin_type=True, use_single_float=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError("bad_message", f"{msg.type} cannot be encoded: {exc}") from None
    if max_size is not None and len(data) > max_size:
        raise ProtocolError("too_large", f"{msg.type} encodes to {len(data)} bytes, limit {max_size}")
    return data
