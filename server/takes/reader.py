"""Reading takes: header, records up to the last whole one, clear errors for corrupt files."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
from pydantic import ValidationError

from protocol.messages import Frame, StateMsg
from protocol.names import PROTOCOL_VERSION

from .format import (
    KIND_END,
    KIND_FRAME,
    KIND_NAMES,
    KIND_STATE,
    MAX_HEADER,
    MAX_RECORD,
    REC_HEAD,
    U32,
    TakeError,
    TakeHeader,
    crc32,
    parse_prelude,
)

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Record:
    """One record: its kind (format.KIND_*), payload bytes, index and byte offset in the file."""

    kind: int
    payload: bytes
    index: int
    offset: int


@dataclass
class TakeStats:
    """What a full scan of a take found."""

    frames: int = 0
    states: int = 0
    first_t: float | None = None
    last_t: float | None = None
    first_t_cap: int | None = None
    last_t_cap: int | None = None
    state_counts: dict[str, int] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        """Source-time span from the first to the last frame, seconds."""
        if self.first_t is None or self.last_t is None:
            return 0.0
        return max(0.0, self.last_t - self.first_t)


class TakeReader:
    """An open take.  Iterating stops at the last whole record of a truncated take.

    After iterating to the end: ``truncated`` says whether the file ended inside a record (or
    without the clean-stop ``end`` record: see ``complete``), ``end`` is the stop summary when present.
    Corrupt data (bad magic, checksum mismatch, impossible lengths, a record that is not a protocol
    message) raises :class:`TakeError` with the byte offset.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._where = str(self.path)
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except FileNotFoundError:
            raise TakeError(f"{self._where}: no such take") from None
        except IsADirectoryError:
            raise TakeError(f"{self._where}: is a directory, not a take") from None
        except OSError as exc:
            raise TakeError(f"{self._where}: cannot open ({exc.strerror or exc})") from None
        try:
            head = self._file.read(MAX_HEADER + 64)
            header, self.data_offset = parse_prelude(head, self._where)
            self.header: TakeHeader = header
        except BaseException:
            self._file.close()
            raise
        self.size = os.fstat(self._file.fileno()).st_size
        #: True once iteration hit a partial record at the end of the file
        self.truncated = False
        #: byte offset where the whole records end (valid after a full iteration)
        self.valid_size = self.data_offset
        #: summary map of the ``end`` record, when the recording was stopped cleanly
        self.end: dict[str, Any] | None = None
        #: bytes after the ``end`` record (ignored)
        self.trailing = 0

    # ---- context manager ------------------------------------------------------------------------
    def __enter__(self) -> TakeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    @property
    def complete(self) -> bool:
        """The take ends with the ``end`` record a clean stop writes."""
        return self.end is not None

    # ---- records --------------------------------------------------------------------------------
    def records(self, *, progress: Any = None, skip_corrupt: bool = False) -> Iterator[Record]:
        """Every whole record from the start; ``progress(bytes_done)`` is called now and then.

        ``skip_corrupt``: instead of raising at a corrupt record, skip to the next record whose
        framing and checksum are intact (a replay plays past a damaged spot) and note the damaged
        span in ``damaged`` as ``(offset, reason, bytes_skipped)``; a span that reaches the end of
        the file has ``resumed`` False.
        """
        f = self._file
        f.seek(self.data_offset)
        offset = self.data_offset
        index = 0
        self.truncated = False
        self.end = None
        self.trailing = 0
        #: damaged spans skipped by the last iteration with ``skip_corrupt``
        self.damaged: list[tuple[int, str, int]] = []
        #: the last damaged span was followed by intact records
        self.resumed = True
        hsize = REC_HEAD.size
        while True:
            head = f.read(hsize)
            if len(head) < hsize:
                if head:
                    self._mark_truncated(offset, head)
                break
            length, kind = REC_HEAD.unpack(head)
            problem = ""
            if kind not in KIND_NAMES or length > MAX_RECORD:
                problem = f"unknown record kind {kind}" if kind not in KIND_NAMES else f"impossible length {length}"
            else:
                body = f.read(length + U32.size)
                if len(body) < length + U32.size:  # a killed recording's partial last record
                    self._mark_truncated(offset, body)
                    break
                else:
                    payload = body[:length]
                    (crc,) = U32.unpack_from(body, length)
                    if crc != crc32(kind, payload):
                        problem = "checksum mismatch"
            if problem:
                if self._zero_tail(offset):
                    self._mark_truncated(offset, b"")
                    break
                where = f"{self._where}: corrupt record #{index} at byte {offset}: {problem}"
                if not skip_corrupt:
                    raise TakeError(where)
                nxt = self._next_intact(offset + 1)
                self.damaged.append((offset, where, (nxt if nxt is not None else self.size) - offset))
                if nxt is None:
                    self.resumed = False
                    break
                log.debug("%s: skipped %d damaged bytes", where, nxt - offset)
                offset = nxt
                f.seek(offset)
                index += 1
                continue
            start = offset
            offset += hsize + length + U32.size
            self.valid_size = offset
            if kind == KIND_END:
                try:
                    summary = msgpack.unpackb(payload, raw=False)
                except Exception:
                    raise TakeError(f"{self._where}: corrupt end record at byte {start}") from None
                self.end = summary if isinstance(summary, dict) else {}
                self.trailing = self.size - offset
                if self.trailing:
                    log.warning("%s: %d bytes after the end record ignored", self._where, self.trailing)
                yield Record(kind, payload, index, start)
                break
            yield Record(kind, payload, index, start)
            index += 1
            if progress is not None and index % 256 == 0:
                progress(offset)
        if progress is not None:
            progress(self.size)

    def _next_intact(self, start: int) -> int | None:
        """The offset of the first record at or after ``start`` whose kind, length and checksum
        hold (a CRC-32 match makes a false resync about 1 in 4 billion), else None."""
        f = self._file
        hsize = REC_HEAD.size
        kinds = [bytes((k,)) for k in KIND_NAMES]
        chunk_size = 1 << 16
        pos = start
        while pos + hsize + U32.size <= self.size:
            f.seek(pos)
            chunk = f.read(chunk_size + hsize)
            i = 0  # candidate record start within the chunk; its kind byte is at i + 4
            while i < chunk_size and i + hsize <= len(chunk):
                found = [j for j in (chunk.find(k, i + 4) for k in kinds) if j >= 0]
                if not found:
                    break
                i = min(found) - 4
                if i >= chunk_size:
                    break
                length, kind = REC_HEAD.unpack_from(chunk, i)
                at = pos + i
                if length <= MAX_RECORD and at + hsize + length + U32.size <= self.size:
                    f.seek(at + hsize)
                    body = f.read(length + U32.size)
                    if len(body) == length + U32.size and U32.unpack_from(body, length)[0] == crc32(kind, body[:length]):
                        return at
                i += 1
            pos += chunk_size
        return None

    def _mark_truncated(self, offset: int, _partial: bytes) -> None:
        self.truncated = True
        log.info("%s: truncated at byte %d (partial last record dropped)", self._where, offset)

    def _zero_tail(self, offset: int) -> bool:
        """Whether everything from ``offset`` to the end is zero bytes (a file extended by a crash)."""
        pos = self._file.tell()
        try:
            self._file.seek(offset)
            while chunk := self._file.read(1 << 16):
                if chunk.count(0) != len(chunk):
                    return False
            return True
        finally:
            self._file.seek(pos)

    def _decode(self, rec: Record) -> Frame | StateMsg:
        """A record's protocol message, validated by its pydantic model.

        Records are checksummed and were encoded by the server, so this skips the codec's
        pure-Python nesting walk (3x faster on long exports) but validates every field.
        """
        want = Frame if rec.kind == KIND_FRAME else StateMsg
        try:
            obj = msgpack.unpackb(rec.payload, raw=False, strict_map_key=True, max_ext_len=0)
        except Exception as exc:
            raise TakeError(f"{self._where}: record #{rec.index} at byte {rec.offset} is not a valid "
                            f"protocol message (malformed: {type(exc).__name__})") from None
        kind = obj.get("type") if isinstance(obj, dict) else None
        if kind != want.model_fields["type"].default:
            found = repr(kind) if isinstance(kind, str) else "no message map"
            raise TakeError(f"{self._where}: record #{rec.index} at byte {rec.offset}: expected a "
                            f"{KIND_NAMES[rec.kind]} message, found {found[:40]}")
        v = obj.get("v")
        if not (isinstance(v, list) and len(v) == 2 and v[0] == PROTOCOL_VERSION[0]):
            raise TakeError(f"{self._where}: record #{rec.index} at byte {rec.offset}: protocol version "
                            f"{v!r:.20} is not {PROTOCOL_VERSION[0]}.x")
        try:
            return want.model_validate(obj)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first.get("loc", ())) or "message"
            raise TakeError(f"{self._where}: record #{rec.index} at byte {rec.offset} is not a valid "
                            f"protocol message ({where}: {first.get('msg', 'invalid')})") from None

    def messages(self, *, progress: Any = None) -> Iterator[Frame | StateMsg]:
        """Decoded frame and state messages in file order."""
        for rec in self.records(progress=progress):
            if rec.kind in (KIND_FRAME, KIND_STATE):
                yield self._decode(rec)

    def frames(self, *, progress: Any = None, skip_corrupt: bool = False) -> Iterator[Frame]:
        """Decoded frames in file order (state records skipped); ``skip_corrupt`` as for :meth:`records`."""
        for rec in self.records(progress=progress, skip_corrupt=skip_corrupt):
            if rec.kind == KIND_FRAME:
                try:
                    msg = self._decode(rec)
                except TakeError as exc:
                    if not skip_corrupt:
                        raise
                    self.damaged.append((rec.offset, str(exc), 0))
                    continue
                assert isinstance(msg, Frame)
                yield msg

    def scan(self, *, progress: Any = None) -> TakeStats:
        """Read (and validate) every record; counts, time span and states."""
        st = TakeStats()
        for msg in self.messages(progress=progress):
            if isinstance(msg, Frame):
                st.frames += 1
                if st.first_t is None:
                    st.first_t, st.first_t_cap = msg.t, msg.t_cap
                st.last_t, st.last_t_cap = msg.t, msg.t_cap
                st.state_counts[msg.state] = st.state_counts.get(msg.state, 0) + 1
            else:
                st.states += 1
        return st


def open_take(path: str | os.PathLike[str]) -> TakeReader:
    """Open a take for reading (raises TakeError with a readable message)."""
    return TakeReader(path)
