"""Decoding server messages with the shared protocol package.

Longer arrays from a newer minor version (PROTOCOL.md section 1) are trimmed by the shared
models themselves; this module only adds the rule that a server sends server messages.
"""

from __future__ import annotations

from .protocol import codec, messages

ProtocolError = codec.ProtocolError

#: Server -> client message types the SDK handles.
SERVER_TYPES = frozenset({"hello", "frame", "state", "ack", "error", "preview"})


def decode_server(data: bytes | bytearray | memoryview, max_size: int) -> messages.Message:
    """Bytes from the server -> a validated message model.

    Raises :class:`facerelay.protocol.codec.ProtocolError` (``VersionError`` for another major).
    """
    obj = codec.unpack(data, max_size=max_size)
    kind = obj["type"]
    if kind in messages.MESSAGE_TYPES and kind not in SERVER_TYPES:
        raise ProtocolError("unknown_type", f"a server does not send {kind[:32]!r} messages")
    return codec.from_map(obj)
