"""Raw frame logs: ``facerelay.record(path)`` writes, ``facerelay.read_recording(path)`` reads.

File format (little-endian): the 8-byte magic ``b"FRLOG\\x00\\x01\\n"``, then records of
``u32 length, u64 received_us, length bytes`` where the bytes are one encoded protocol message
exactly as received (the ``hello`` a frame needs is written before it).  A file cut short (a
crash mid-write) reads up to its last whole record.
"""

from __future__ import annotations

import logging
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from ._wire import decode_server
from .errors import RecordingError
from .frame import Frame, Layout, ServerState
from .protocol import codec, messages

log = logging.getLogger("facerelay")

MAGIC = b"FRLOG\x00\x01\n"
_HEADER = struct.Struct("<IQ")
#: largest record accepted (a server message is at most 1 MiB + 4 KiB)
MAX_RECORD = codec.MAX_SERVER_MESSAGE


@dataclass(frozen=True)
class Record:
    """One raw record: receipt time (epoch seconds) and the message bytes."""

    received: float
    data: bytes


class Recorder:
    """Appends received messages to a frame log.  Use :func:`record`."""

    def __init__(self, path: str | os.PathLike[str], *, flush_every: int = 30) -> None:
        self.path = Path(path)
        self._f: BinaryIO = open(self.path, "wb")
        self._f.write(MAGIC)
        self._layout: Layout | None = None
        self._flush_every = max(1, flush_every)
        self._since_flush = 0
        #: records written
        self.records = 0

    def write_raw(self, data: bytes, received: float | None = None) -> None:
        """Append one encoded message as received."""
        if self._f.closed:
            raise ValueError("recorder is closed")
        if not data or len(data) > MAX_RECORD:
            raise ValueError(f"record of {len(data)} bytes out of range 1..{MAX_RECORD}")
        t = time.time() if received is None else received
        self._f.write(_HEADER.pack(len(data), max(0, round(t * 1e6))))
        self._f.write(data)
        self.records += 1
        self._since_flush += 1
        if self._since_flush >= self._flush_every:
            self._f.flush()
            self._since_flush = 0

    def write(self, frame: Frame) -> None:
        """Append a received frame (and, first, its ``hello`` when the layout changed)."""
        if frame.raw is None:
            raise ValueError("only received frames (with .raw bytes) can be recorded, not interpolated ones")
        if frame.layout is not self._layout:
            if frame.layout.raw is not None:
                self.write_raw(frame.layout.raw, frame.received)
            self._layout = frame.layout
        self.write_raw(frame.raw, frame.received)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def record(path: str | os.PathLike[str], *, flush_every: int = 30) -> Recorder:
    """Open a frame log for writing: ``with facerelay.record("take.frlog") as rec: rec.write(frame)``."""
    return Recorder(path, flush_every=flush_every)


class Recording:
    """A frame log being read: iterate for frames (or :meth:`records` for raw records).

    After iteration, ``truncated`` tells whether the file ended inside a record and ``skipped``
    how many records could not be decoded (or came before any hello) and were skipped.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.truncated = False
        self.skipped = 0
        with open(self.path, "rb") as f:
            magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise RecordingError(f"{self.path}: not a FaceRelay frame log (bad magic {magic[:8]!r})")

    def records(self) -> Iterator[Record]:
        """Raw records in file order (stops at a truncated tail; raises RecordingError on a bad length)."""
        self.truncated = False
        with open(self.path, "rb") as f:
            f.seek(len(MAGIC))
            while True:
                head = f.read(_HEADER.size)
                if not head:
                    return
                if len(head) < _HEADER.size:
                    self._cut(f"a record header of {len(head)} bytes")
                    return
                n, t_us = _HEADER.unpack(head)
                if not 0 < n <= MAX_RECORD:
                    raise RecordingError(f"{self.path}: corrupt record length {n} at offset {f.tell() - _HEADER.size}")
                data = f.read(n)
                if len(data) < n:
                    self._cut(f"{len(data)} of {n} record bytes")
                    return
                yield Record(t_us * 1e-6, data)

    def _cut(self, what: str) -> None:
        self.truncated = True
        log.warning("%s: truncated (ends inside a record: %s); read up to the last whole record", self.path, what)

    def messages(self) -> Iterator[Frame | ServerState | Layout]:
        """Decoded frames, server states and layouts (one per hello) in file order."""
        layout: Layout | None = None
        self.skipped = 0
        for rec in self.records():
            try:
                msg = decode_server(rec.data, MAX_RECORD)
            except codec.ProtocolError as exc:
                self.skipped += 1
                log.warning("%s: skipped an undecodable record: %s", self.path, exc)
                continue
            if isinstance(msg, messages.Hello):
                layout = Layout.from_hello(msg, rec.data)
                yield layout
            elif isinstance(msg, messages.Frame):
                if layout is None:
                    self.skipped += 1
                    continue
                yield Frame.from_message(msg, layout, rec.received, rec.data)
            elif isinstance(msg, messages.StateMsg):
                yield ServerState.from_message(msg, rec.received)

    def __iter__(self) -> Iterator[Frame]:
        for item in self.messages():
            if isinstance(item, Frame):
                yield item


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Open a frame log: ``for frame in facerelay.read_recording(path): ...`` (a truncated file
    reads up to its last whole record; see ``Recording.truncated``)."""
    return Recording(path)
