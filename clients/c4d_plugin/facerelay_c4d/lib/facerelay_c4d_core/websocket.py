"""A minimal RFC 6455 WebSocket client protocol layer (no I/O here; ``transport`` owns the socket).

- opening handshake: ``build_request`` / ``check_response`` (status 101, ``Upgrade``, ``Connection``,
  ``Sec-WebSocket-Accept`` = base64(SHA-1(key + GUID)));
- ``encode_frame``: client frames are always masked (RFC 6455 5.3), FIN set, 7/16/64-bit lengths;
- ``FrameParser``: incremental parser for server frames -- rejects masked server frames, reserved
  bits, unknown opcodes, fragmented or oversized control frames, and messages over ``max_message``;
  reassembles fragmented data messages.  Errors raise :class:`WebSocketError` with a close code.
"""

from __future__ import annotations

import base64
import hashlib
import os
import struct
from typing import Callable, List, Optional, Tuple

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

OP_CONT = 0x0
OP_TEXT = 0x1
OP_BINARY = 0x2
OP_CLOSE = 0x8
OP_PING = 0x9
OP_PONG = 0xA
_KNOWN = (OP_CONT, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG)

CLOSE_NORMAL = 1000
CLOSE_PROTOCOL_ERROR = 1002
CLOSE_TOO_BIG = 1009
MAX_HANDSHAKE = 16 * 1024


class WebSocketError(Exception):
    """A WebSocket protocol violation (``close_code`` is the code to close with)."""

    def __init__(self, message: str, close_code: int = CLOSE_PROTOCOL_ERROR) -> None:
        super().__init__(message)
        self.close_code = close_code


def make_key(rand: Callable[[int], bytes] = os.urandom) -> str:
    return base64.b64encode(rand(16)).decode("ascii")


def accept_for(key: str) -> str:
    return base64.b64encode(hashlib.sha1((key + GUID).encode("ascii")).digest()).decode("ascii")


def build_request(host: str, port: int, path: str, key: str) -> bytes:
    host_header = host if port == 80 else "%s:%d" % (host, port)
    if ":" in host and not host.startswith("["):  # IPv6 literal
        host_header = "[%s]:%d" % (host, port)
    lines = [
        "GET %s HTTP/1.1" % (path or "/"),
        "Host: %s" % host_header,
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: %s" % key,
        "Sec-WebSocket-Version: 13",
        "User-Agent: facerelay-c4d",
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("ascii")


def split_response(buf: bytes) -> Optional[Tuple[bytes, bytes]]:
    """(head, rest) once ``buf`` holds the whole response head, else None; raises when too long."""
    end = buf.find(b"\r\n\r\n")
    if end < 0:
        if len(buf) > MAX_HANDSHAKE:
            raise WebSocketError("handshake response longer than %d bytes" % MAX_HANDSHAKE)
        return None
    return buf[:end], buf[end + 4:]


def check_response(head: bytes, key: str) -> None:
    """Validate the server's handshake response head (without the blank line)."""
    try:
        text = head.decode("iso-8859-1")
    except Exception:  # pragma: no cover - iso-8859-1 decodes any bytes
        raise WebSocketError("unreadable handshake response") from None
    lines = text.split("\r\n")
    status = lines[0].split(" ", 2)
    if len(status) < 2 or not status[0].startswith("HTTP/1.") or status[1] != "101":
        raise WebSocketError("server refused the WebSocket upgrade: %r" % lines[0][:80])
    headers = {}
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if sep:
            headers[name.strip().lower()] = value.strip()
    if headers.get("upgrade", "").lower() != "websocket":
        raise WebSocketError("handshake response lacks 'Upgrade: websocket'")
    if "upgrade" not in [t.strip().lower() for t in headers.get("connection", "").split(",")]:
        raise WebSocketError("handshake response lacks 'Connection: Upgrade'")
    if headers.get("sec-websocket-accept") != accept_for(key):
        raise WebSocketError("Sec-WebSocket-Accept does not match the key sent")
    if headers.get("sec-websocket-extensions"):
        raise WebSocketError("server chose an extension this client did not offer")


def _mask(payload: bytes, key: bytes) -> bytes:
    if not payload:
        return b""
    n = len(payload)
    k = (key * (n // 4 + 1))[:n]
    return (int.from_bytes(payload, "big") ^ int.from_bytes(k, "big")).to_bytes(n, "big")


def encode_frame(opcode: int, payload: bytes, mask_key: Optional[bytes] = None) -> bytes:
    """One masked client frame with FIN set."""
    if mask_key is None:
        mask_key = os.urandom(4)
    if len(mask_key) != 4:
        raise ValueError("mask key is 4 bytes")
    n = len(payload)
    if opcode >= 0x8 and n > 125:
        raise ValueError("control frame payload is at most 125 bytes")
    head = bytearray([0x80 | opcode])
    if n <= 125:
        head.append(0x80 | n)
    elif n <= 0xFFFF:
        head.append(0x80 | 126)
        head += struct.pack(">H", n)
    else:
        head.append(0x80 | 127)
        head += struct.pack(">Q", n)
    return bytes(head) + mask_key + _mask(payload, mask_key)


def close_payload(code: int, reason: str = "") -> bytes:
    return struct.pack(">H", code) + reason.encode("utf-8")[:120]


class FrameParser:
    """Feed bytes from the server; get complete messages ``(opcode, payload)`` back.

    Data messages come back reassembled (opcode TEXT or BINARY); control frames (CLOSE, PING,
    PONG) come back as they arrive, also in the middle of a fragmented message.
    """

    def __init__(self, max_message: int) -> None:
        self.max_message = max_message
        self._buf = bytearray()
        self._frag_op: Optional[int] = None
        self._frag = bytearray()

    def feed(self, data: bytes) -> List[Tuple[int, bytes]]:
        self._buf += data
        out: List[Tuple[int, bytes]] = []
        while True:
            msg = self._one()
            if msg is None:
                return out
            if msg[0] >= 0:
                out.append(msg)

    def _one(self) -> Optional[Tuple[int, bytes]]:
        buf = self._buf
        if len(buf) < 2:
            return None
        b0, b1 = buf[0], buf[1]
        fin = bool(b0 & 0x80)
        if b0 & 0x70:
            raise WebSocketError("reserved bits set without a negotiated extension")
        opcode = b0 & 0x0F
        if opcode not in _KNOWN:
            raise WebSocketError("unknown opcode 0x%x" % opcode)
        if b1 & 0x80:
            raise WebSocketError("server frames must not be masked")
        n = b1 & 0x7F
        pos = 2
        if n == 126:
            if len(buf) < 4:
                return None
            n = struct.unpack_from(">H", buf, 2)[0]
            pos = 4
        elif n == 127:
            if len(buf) < 10:
                return None
            n = struct.unpack_from(">Q", buf, 2)[0]
            if n >> 63:
                raise WebSocketError("64-bit length with the high bit set")
            pos = 10
        if opcode >= 0x8:
            if not fin:
                raise WebSocketError("fragmented control frame")
            if n > 125:
                raise WebSocketError("control frame longer than 125 bytes")
        elif n + len(self._frag) > self.max_message:
            raise WebSocketError("message longer than %d bytes" % self.max_message, CLOSE_TOO_BIG)
        if len(buf) < pos + n:
            return None
        payload = bytes(buf[pos:pos + n])
        del buf[:pos + n]
        if opcode >= 0x8:
            return (opcode, payload)
        if opcode == OP_CONT:
            if self._frag_op is None:
                raise WebSocketError("continuation frame without a message to continue")
            self._frag += payload
            if not fin:
                return (-1, b"")
            op, whole = self._frag_op, bytes(self._frag)
            self._frag_op = None
            self._frag = bytearray()
            return (op, whole)
        if self._frag_op is not None:
            raise WebSocketError("new data frame inside a fragmented message")
        if fin:
            return (opcode, payload)
        self._frag_op = opcode
        self._frag = bytearray(payload)
        return (-1, b"")
