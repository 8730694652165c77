"""A bounds-checked msgpack decoder for the subset protocol v1 uses, and a small encoder.

Decoding follows https://github.com/msgpack/msgpack/blob/master/spec.md (big-endian throughout).
Handled: nil, bool, positive/negative fixint, (u)int8..64, float32/64, fixstr/str8/16/32 (strict
UTF-8), bin8/16/32, fixarray/array16/32, fixmap/map16/32 (keys must be str or int).  Extension
types and the reserved byte 0xc1 are errors.  Every read is checked against the bytes left, every
container's declared length against the bytes left, nesting is limited, and the whole input must be
consumed.  Any problem raises :class:`DecodeError` (code ``malformed`` or ``too_large``) -- never
another exception type, whatever the input.
"""

from __future__ import annotations

import struct
from typing import Any, Dict, List, Optional, Tuple, Union

#: Largest UDP datagram in either direction (PROTOCOL.md section 3.2).
MAX_DATAGRAM = 1200
#: Largest WebSocket message a server sends (preview JPEGs are the big ones).
MAX_SERVER_MESSAGE = 1024 * 1024 + 4096
#: Largest nesting of maps/arrays (PROTOCOL.md section 7): the top-level map counts as 1.
MAX_DEPTH = 8

BytesLike = Union[bytes, bytearray, memoryview]

_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_U64 = struct.Struct(">Q")
_I8 = struct.Struct(">b")
_I16 = struct.Struct(">h")
_I32 = struct.Struct(">i")
_I64 = struct.Struct(">q")
_F32 = struct.Struct(">f")
_F64 = struct.Struct(">d")


class DecodeError(ValueError):
    """A message could not be decoded or accepted.  ``code`` is a protocol error code.

    When the bytes decoded to a map, ``messages.parse_obj`` notes what the rejected message said it was:
    ``message_type``, and for a frame its ``stream`` and ``seq`` (so the receiver can count it once, as
    bad, and not again as a gap in the sequence), for an error its ``error_code``.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(code + ": " + message)
        self.code = code
        self.message = message
        self.message_type: Optional[str] = None
        self.stream: Optional[int] = None
        self.seq: Optional[int] = None
        self.error_code: Optional[str] = None


class _Reader:
    __slots__ = ("buf", "pos", "end", "max_depth")

    def __init__(self, buf: memoryview, max_depth: int) -> None:
        self.buf = buf
        self.pos = 0
        self.end = len(buf)
        self.max_depth = max_depth

    def need(self, n: int) -> int:
        """Position of the next ``n`` bytes; raises when fewer are left."""
        pos = self.pos
        if n > self.end - pos:
            raise DecodeError("malformed", "truncated: needs %d bytes at offset %d, %d left"
                              % (n, pos, self.end - pos))
        self.pos = pos + n
        return pos

    def unpack(self, st: struct.Struct) -> Any:
        pos = self.need(st.size)
        return st.unpack_from(self.buf, pos)[0]

    def raw(self, n: int) -> bytes:
        pos = self.need(n)
        return bytes(self.buf[pos:pos + n])

    def text(self, n: int) -> str:
        data = self.raw(n)
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError:
            raise DecodeError("malformed", "string at offset %d is not valid UTF-8" % (self.pos - n)) from None

    def count(self, n: int, min_item_bytes: int, what: str) -> int:
        """Validate a container length against the bytes left (each item takes >= min_item_bytes)."""
        if n * min_item_bytes > self.end - self.pos:
            raise DecodeError("malformed", "%s of %d entries cannot fit in the %d bytes left"
                              % (what, n, self.end - self.pos))
        return n

    def value(self, depth: int) -> Any:
        b = self.buf[self.need(1)]
        if b <= 0x7F:
            return b
        if b >= 0xE0:
            return b - 0x100
        if 0xA0 <= b <= 0xBF:
            return self.text(b & 0x1F)
        if 0x90 <= b <= 0x9F:
            return self.array(b & 0x0F, depth)
        if 0x80 <= b <= 0x8F:
            return self.map(b & 0x0F, depth)
        if b == 0xC0:
            return None
        if b == 0xC2:
            return False
        if b == 0xC3:
            return True
        if b == 0xCA:
            return self.unpack(_F32)
        if b == 0xCB:
            return self.unpack(_F64)
        if b == 0xCC:
            return self.buf[self.need(1)]
        if b == 0xCD:
            return self.unpack(_U16)
        if b == 0xCE:
            return self.unpack(_U32)
        if b == 0xCF:
            return self.unpack(_U64)
        if b == 0xD0:
            return self.unpack(_I8)
        if b == 0xD1:
            return self.unpack(_I16)
        if b == 0xD2:
            return self.unpack(_I32)
        if b == 0xD3:
            return self.unpack(_I64)
        if b == 0xD9:
            return self.text(self.buf[self.need(1)])
        if b == 0xDA:
            return self.text(self.unpack(_U16))
        if b == 0xDB:
            return self.text(self.unpack(_U32))
        if b == 0xC4:
            return self.raw(self.buf[self.need(1)])
        if b == 0xC5:
            return self.raw(self.unpack(_U16))
        if b == 0xC6:
            return self.raw(self.unpack(_U32))
        if b == 0xDC:
            return self.array(self.unpack(_U16), depth)
        if b == 0xDD:
            return self.array(self.unpack(_U32), depth)
        if b == 0xDE:
            return self.map(self.unpack(_U16), depth)
        if b == 0xDF:
            return self.map(self.unpack(_U32), depth)
        if b in (0xC7, 0xC8, 0xC9) or 0xD4 <= b <= 0xD8:
            raise DecodeError("malformed", "extension type (0x%02x) at offset %d is not allowed" % (b, self.pos - 1))
        raise DecodeError("malformed", "reserved byte 0x%02x at offset %d" % (b, self.pos - 1))

    def array(self, n: int, depth: int) -> List[Any]:
        depth += 1
        if depth > self.max_depth:
            raise DecodeError("malformed", "nested deeper than %d" % self.max_depth)
        self.count(n, 1, "array")
        return [self.value(depth) for _ in range(n)]

    def map(self, n: int, depth: int) -> Dict[Any, Any]:
        depth += 1
        if depth > self.max_depth:
            raise DecodeError("malformed", "nested deeper than %d" % self.max_depth)
        self.count(n, 2, "map")
        out: Dict[Any, Any] = {}
        for _ in range(n):
            at = self.pos
            key = self.value(depth)
            if type(key) is not str and type(key) is not int:
                raise DecodeError("malformed", "map key at offset %d is %s, not str or int"
                                  % (at, type(key).__name__))
            out[key] = self.value(depth)
        return out


def unpackb(data: BytesLike, max_size: int = MAX_DATAGRAM, max_depth: int = MAX_DEPTH) -> Any:
    """Decode exactly one msgpack object that fills ``data``; raises DecodeError only."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("malformed", "expected bytes, got %s" % type(data).__name__)
    try:
        buf = memoryview(data).cast("B") if isinstance(data, memoryview) else memoryview(data)
    except (TypeError, ValueError):
        raise DecodeError("malformed", "buffer is not a contiguous byte buffer") from None
    n = len(buf)
    if n > max_size:
        raise DecodeError("too_large", "%d bytes exceeds the %d-byte limit" % (n, max_size))
    if n == 0:
        raise DecodeError("malformed", "empty message")
    reader = _Reader(buf, max_depth)
    try:
        obj = reader.value(0)
    except DecodeError:
        raise
    except RecursionError:  # cannot happen with a sane max_depth; defensive
        raise DecodeError("malformed", "nested too deeply") from None
    if reader.pos != n:
        raise DecodeError("malformed", "%d trailing bytes after the message" % (n - reader.pos))
    return obj


# --------------------------------------------------------------------------------------------- encoder


def _pack_into(out: bytearray, obj: Any, double: bool, depth: int) -> None:
    if depth > MAX_DEPTH:
        raise ValueError("cannot encode: nested deeper than %d" % MAX_DEPTH)
    if obj is None:
        out.append(0xC0)
    elif obj is True:
        out.append(0xC3)
    elif obj is False:
        out.append(0xC2)
    elif isinstance(obj, int):
        _pack_int(out, obj)
    elif isinstance(obj, float):
        if double:
            out.append(0xCB)
            out += _F64.pack(obj)
        else:
            out.append(0xCA)
            out += _F32.pack(obj)
    elif isinstance(obj, str):
        data = obj.encode("utf-8")
        n = len(data)
        if n <= 31:
            out.append(0xA0 | n)
        elif n <= 0xFF:
            out += b"\xd9" + bytes((n,))
        elif n <= 0xFFFF:
            out += b"\xda" + _U16.pack(n)
        else:
            out += b"\xdb" + _U32.pack(n)
        out += data
    elif isinstance(obj, (bytes, bytearray, memoryview)):
        data = bytes(obj)
        n = len(data)
        if n <= 0xFF:
            out += b"\xc4" + bytes((n,))
        elif n <= 0xFFFF:
            out += b"\xc5" + _U16.pack(n)
        else:
            out += b"\xc6" + _U32.pack(n)
        out += data
    elif isinstance(obj, (list, tuple)):
        n = len(obj)
        if n <= 15:
            out.append(0x90 | n)
        elif n <= 0xFFFF:
            out += b"\xdc" + _U16.pack(n)
        else:
            out += b"\xdd" + _U32.pack(n)
        for item in obj:
            _pack_into(out, item, double, depth + 1)
    elif isinstance(obj, dict):
        n = len(obj)
        if n <= 15:
            out.append(0x80 | n)
        elif n <= 0xFFFF:
            out += b"\xde" + _U16.pack(n)
        else:
            out += b"\xdf" + _U32.pack(n)
        for key, value in obj.items():
            if not isinstance(key, (str, int)) or isinstance(key, bool):
                raise ValueError("cannot encode map key of type %s" % type(key).__name__)
            _pack_into(out, key, double, depth + 1)
            _pack_into(out, value, double, depth + 1)
    else:
        raise ValueError("cannot encode %s" % type(obj).__name__)


def _pack_int(out: bytearray, v: int) -> None:
    if 0 <= v <= 0x7F:
        out.append(v)
    elif -32 <= v < 0:
        out.append(v & 0xFF)
    elif 0 <= v <= 0xFF:
        out += b"\xcc" + bytes((v,))
    elif 0 <= v <= 0xFFFF:
        out += b"\xcd" + _U16.pack(v)
    elif 0 <= v <= 0xFFFFFFFF:
        out += b"\xce" + _U32.pack(v)
    elif 0 <= v <= 0xFFFFFFFFFFFFFFFF:
        out += b"\xcf" + _U64.pack(v)
    elif -0x80 <= v < 0:
        out += b"\xd0" + _I8.pack(v)
    elif -0x8000 <= v < 0:
        out += b"\xd1" + _I16.pack(v)
    elif -0x80000000 <= v < 0:
        out += b"\xd2" + _I32.pack(v)
    elif -0x8000000000000000 <= v < 0:
        out += b"\xd3" + _I64.pack(v)
    else:
        raise ValueError("integer %d does not fit in 64 bits" % v)


def packb(obj: Any, double: bool = False) -> bytes:
    """Encode ``obj`` (None, bool, int, float, str, bytes, list/tuple, dict with str/int keys).

    Floats are float32 (``0xca``) as the protocol requires, unless ``double`` is true.  Integers use
    the smallest encoding, like the reference implementation, so encoded messages are byte-identical
    to the real msgpack's output.
    """
    out = bytearray()
    _pack_into(out, obj, double, 0)
    return bytes(out)


def float32(x: float) -> float:
    """``x`` rounded to the nearest float32 (what a float takes after a trip through the wire)."""
    return _F32.unpack(_F32.pack(x))[0]


__all__: Tuple[str, ...] = ("DecodeError", "unpackb", "packb", "float32", "MAX_DATAGRAM", "MAX_DEPTH",
                            "MAX_SERVER_MESSAGE")
