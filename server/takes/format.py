"""The take file format (see docs/takes.md): header and record framing, no I/O policy.

Layout (all integers little-endian)::

    magic      8 bytes  b"\\x89FRTAKE\\n"
    version    u16      take format version (FORMAT_VERSION)
    hlen       u32      length of the header map
    header     hlen     msgpack map (TakeHeader)
    hcrc       u32      CRC-32 of the header bytes
    records    ...      until end of file, each:
        length u32      payload length
        kind   u8       KIND_FRAME / KIND_STATE / KIND_END
        payload length  the exact protocol message bytes (frame, state) or a msgpack map (end)
        crc    u32      CRC-32 of kind byte + payload
"""

from __future__ import annotations

import struct
import zlib
from typing import Annotated, Any

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protocol.codec import MAX_SERVER_MESSAGE
from protocol.names import CHANNEL_NAMES, POINT_NAMES, PROTOCOL_VERSION

MAGIC = b"\x89FRTAKE\n"
FORMAT_VERSION = 1
#: file name suffix of a take
SUFFIX = ".frtake"

KIND_FRAME = 1   # payload: protocol.codec.encode(Frame) exactly as broadcast
KIND_STATE = 2   # payload: protocol.codec.encode(StateMsg) at a state change
KIND_END = 3     # payload: msgpack map summary written by a clean stop
KIND_NAMES = {KIND_FRAME: "frame", KIND_STATE: "state", KIND_END: "end"}

_PRELUDE = struct.Struct("<8sHI")     # magic, version, header length
_U32 = struct.Struct("<I")
_REC_HEAD = struct.Struct("<IB")      # payload length, kind
REC_OVERHEAD = _REC_HEAD.size + _U32.size
MAX_HEADER = 64 * 1024
#: no record payload is larger than the largest server -> client protocol message
MAX_RECORD = MAX_SERVER_MESSAGE


class TakeError(Exception):
    """A take cannot be created, opened or read; the message says why, in plain words."""


class TakeHeader(BaseModel):
    """What a take is: written once at the start of the file (pydantic: a file boundary)."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    format: int = FORMAT_VERSION
    protocol: tuple[int, int] = PROTOCOL_VERSION
    name: Annotated[str, Field(max_length=256)] = ""
    stream: Annotated[int, Field(ge=0, le=255)] = 0
    points: list[str] = list(POINT_NAMES)
    channels: list[str] = list(CHANNEL_NAMES)
    #: wall-clock start of the recording, µs since the Unix epoch
    start_us: Annotated[int, Field(ge=0)] = 0
    source: Annotated[str, Field(max_length=512)] = ""
    mode: str = "markerless"
    width: Annotated[int, Field(ge=0, le=65535)] = 0
    height: Annotated[int, Field(ge=0, le=65535)] = 0
    fps: Annotated[float, Field(ge=0.0, le=1000.0)] = 0.0
    server: str = "facerelay"
    server_version: str = ""
    #: "record" (live server) or "track" (offline tracking of a video)
    origin: str = "record"
    #: file name (beside the take) of the recorded source video, if any
    video: str | None = None


def crc32(kind: int, payload: bytes | memoryview) -> int:
    return zlib.crc32(payload, zlib.crc32(bytes((kind,)))) & 0xFFFFFFFF


def encode_prelude(header: TakeHeader) -> bytes:
    """Magic, version and header block: the first bytes of every take."""
    body = msgpack.packb(header.model_dump(mode="python"), use_bin_type=True)
    if len(body) > MAX_HEADER:
        raise TakeError(f"take header is {len(body)} bytes, limit {MAX_HEADER}")
    return _PRELUDE.pack(MAGIC, FORMAT_VERSION, len(body)) + body + _U32.pack(zlib.crc32(body) & 0xFFFFFFFF)


def encode_record(kind: int, payload: bytes) -> bytes:
    """One record, ready to append."""
    if kind not in KIND_NAMES:
        raise ValueError(f"unknown record kind {kind}")
    n = len(payload)
    if n > MAX_RECORD:
        raise TakeError(f"record of {n} bytes exceeds the {MAX_RECORD}-byte limit")
    return _REC_HEAD.pack(n, kind) + payload + _U32.pack(crc32(kind, payload))


def encode_end(summary: dict[str, Any]) -> bytes:
    return encode_record(KIND_END, msgpack.packb(summary, use_bin_type=True))


def parse_prelude(data: bytes, where: str) -> tuple[TakeHeader, int]:
    """Header from the first bytes of a file -> (header, offset of the first record).

    ``data`` must hold at least the whole header (callers read MAX_HEADER + some bytes).
    """
    if len(data) < len(MAGIC) or data[: len(MAGIC)] != MAGIC:
        if len(data) == 0:
            raise TakeError(f"{where}: empty file, not a take")
        raise TakeError(f"{where}: not a FaceRelay take (bad magic bytes)")
    if len(data) < _PRELUDE.size:
        raise TakeError(f"{where}: truncated inside the take header")
    _, version, hlen = _PRELUDE.unpack_from(data)
    if version != FORMAT_VERSION:
        raise TakeError(f"{where}: take format version {version} is not supported "
                        f"(this program reads version {FORMAT_VERSION})")
    if hlen > MAX_HEADER:
        raise TakeError(f"{where}: corrupt take header (length {hlen} exceeds {MAX_HEADER})")
    end = _PRELUDE.size + hlen
    if len(data) < end + _U32.size:
        raise TakeError(f"{where}: truncated inside the take header")
    body = data[_PRELUDE.size:end]
    (crc,) = _U32.unpack_from(data, end)
    if crc != zlib.crc32(body) & 0xFFFFFFFF:
        raise TakeError(f"{where}: corrupt take header (checksum mismatch)")
    try:
        obj = msgpack.unpackb(body, raw=False, strict_map_key=True)
        header = TakeHeader.model_validate(obj)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first.get("loc", ())) or "header"
        raise TakeError(f"{where}: invalid take header: {loc}: {first.get('msg', 'invalid')}") from None
    except Exception as exc:  # msgpack raises several types on garbage
        raise TakeError(f"{where}: corrupt take header ({type(exc).__name__})") from None
    if header.protocol[0] != PROTOCOL_VERSION[0]:
        raise TakeError(f"{where}: take holds protocol {header.protocol[0]}.{header.protocol[1]} frames, "
                        f"this program speaks {PROTOCOL_VERSION[0]}.x")
    return header, end + _U32.size


REC_HEAD = _REC_HEAD
U32 = _U32
