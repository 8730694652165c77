"""Decoding server messages with the shared protocol package, plus forward-compatible array trimming.

PROTOCOL.md section 1: receivers must accept arrays longer than a tuple's defined length and ignore
the extra trailing elements (a minor version may append).  The shared pydantic models use fixed-length
tuples, so the SDK trims those arrays to their v1.0 length before validation.
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from .protocol import codec, messages

ProtocolError = codec.ProtocolError

#: Server -> client message types the SDK handles.
SERVER_TYPES = frozenset({"hello", "frame", "state", "ack", "error", "preview"})


def _trim(seq: Any, n: int) -> Any:
    if isinstance(seq, list) and len(seq) > n:
        return seq[:n]
    return seq


def _trim_each(items: Any, n: int) -> Any:
    if isinstance(items, list):
        return [_trim(x, n) for x in items]
    return items


def _forward_compat(obj: dict[str, Any]) -> None:
    """In place: cut tuple-typed arrays down to their v1.0 length (extra elements are ignored)."""
    kind = obj["type"]
    if kind == "frame":
        if "size" in obj:
            obj["size"] = _trim(obj["size"], 2)
        if "face" in obj:
            obj["face"] = _trim(obj["face"], 4)
        if "points" in obj:
            obj["points"] = _trim_each(obj["points"], 4)
        if "markers" in obj:
            obj["markers"] = _trim_each(obj["markers"], 3)
    elif kind == "hello" and "arkit" in obj:
        obj["arkit"] = _trim_each(obj["arkit"], 3)


def decode_server(data: bytes | bytearray | memoryview, max_size: int) -> messages.Message:
    """Bytes from the server -> a validated message model.

    Raises :class:`facerelay.protocol.codec.ProtocolError` (``VersionError`` for another major).
    """
    obj = codec.unpack(data, max_size=max_size)
    kind = obj["type"]
    model = messages.MESSAGE_TYPES.get(kind)
    if model is None:
        raise ProtocolError("unknown_type", f"unknown message type {kind[:32]!r}")
    if kind not in SERVER_TYPES:
        raise ProtocolError("unknown_type", f"a server does not send {kind[:32]!r} messages")
    _forward_compat(obj)
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "message"
        raise ProtocolError("bad_message", f"{kind}: {where}: {first.get('msg', 'invalid')}") from None
    except Exception as exc:  # defensive: validation must never crash the client
        raise ProtocolError("bad_message", f"{kind}: {type(exc).__name__}") from None
