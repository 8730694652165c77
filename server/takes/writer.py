"""Writing takes: a new, uniquely named file; append-only records; summary at a clean stop.

:class:`TakeWriter` is synchronous (it does file I/O): the live server uses it from the
recorder's writer thread, offline tracking calls it directly.
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from protocol.codec import encode, now_us
from protocol.messages import Frame

from .format import KIND_FRAME, KIND_STATE, SUFFIX, TakeError, TakeHeader, encode_end, encode_prelude, encode_record

log = logging.getLogger(__name__)

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
MAX_NAME = 64


def safe_take_name(name: str | None) -> str:
    """A file-system-safe take name (``take-YYYYmmdd-HHMMSS`` when none is given)."""
    if name is not None:
        stem = name[: -len(SUFFIX)] if name.endswith(SUFFIX) else name
        stem = _UNSAFE.sub("_", stem).strip("._-")[:MAX_NAME]
        if stem:
            return stem
    return time.strftime("take-%Y%m%d-%H%M%S")


def open_new_take(directory: str | os.PathLike[str], name: str | None = None) -> tuple[Path, BinaryIO]:
    """Create a NEW take file under ``directory`` (made if needed); never overwrites.

    A name already taken gets ``-2``, ``-3``, ... appended; creation is exclusive, so two
    recorders never share a file.
    """
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TakeError(f"cannot create take directory {d}: {exc.strerror or exc}") from None
    stem = safe_take_name(name)
    for n in range(1, 10000):
        path = d / f"{stem}{'' if n == 1 else f'-{n}'}{SUFFIX}"
        try:
            return path, open(path, "xb")  # noqa: SIM115 - owned by the TakeWriter
        except FileExistsError:
            continue
        except OSError as exc:
            raise TakeError(f"cannot create take {path}: {exc.strerror or exc}") from None
    raise TakeError(f"too many takes named {stem!r} in {d}")


def _frame_t(data: bytes) -> float | None:
    """Source time ``t`` of an encoded frame, without full validation (writer thread)."""
    try:
        obj = msgpack.unpackb(data, raw=False)
        t = obj.get("t") if isinstance(obj, dict) else None
        return float(t) if isinstance(t, (int, float)) else None
    except Exception:
        return None


class TakeWriter:
    """Appends records to one take file.  Not thread-safe: one owner at a time."""

    def __init__(self, file: BinaryIO, path: Path, header: TakeHeader) -> None:
        self.path = path
        self.header = header
        self._f = file
        self.frames = 0
        self.states = 0
        self.bytes = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.closed = False
        #: frames known to be in the file (handed to the OS by a flush that succeeded), their last t
        self._flushed_frames = 0
        self._flushed_last_t: float | None = None
        #: (end offset, t) of the frames written since that flush (still in the buffer, or not)
        self._unflushed: list[tuple[int, float | None]] = []
        try:
            self._write(encode_prelude(header))
            self._f.flush()  # the header is always on disk, so even a take killed at once opens
        except OSError as exc:
            # a full disk fails the flush, and the close's own flush again: a take without its
            # header is no take, so it goes
            self.closed = True
            try:
                self._f.close()
            except OSError:
                pass
            try:
                path.unlink()
            except OSError:
                pass
            raise TakeError(f"cannot create take {path}: {exc.strerror or exc}") from None

    @classmethod
    def create(cls, directory: str | os.PathLike[str], name: str | None, header: TakeHeader, *,
               video_ext: str | None = None) -> TakeWriter:
        """A new uniquely named take under ``directory``; ``header.name`` is set to its stem and,
        with ``video_ext``, ``header.video`` to the name of the video file beside it."""
        path, f = open_new_take(directory, name)
        update: dict[str, Any] = {"name": path.stem}
        if video_ext:
            update["video"] = path.stem + video_ext
        return cls(f, path, header.model_copy(update=update))

    @classmethod
    def create_at(cls, path: str | os.PathLike[str], header: TakeHeader, *, overwrite: bool = False) -> TakeWriter:
        """A take at exactly ``path`` (offline tools); refuses to overwrite unless asked."""
        p = Path(path)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            f = open(p, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise TakeError(f"{p} already exists (not overwriting a take)") from None
        except OSError as exc:
            raise TakeError(f"cannot create take {p}: {exc.strerror or exc}") from None
        return cls(f, p, header.model_copy(update={"name": header.name or p.stem}))

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self.bytes += len(data)

    def write_frame(self, data: bytes, t: float | None = None) -> None:
        """Append one encoded protocol frame (``t`` is read from it when not given)."""
        self._write(encode_record(KIND_FRAME, data))
        self.frames += 1
        if t is None:
            t = _frame_t(data)
        if t is not None:
            if self.first_t is None:
                self.first_t = t
            self.last_t = t
        self._unflushed.append((self.bytes, t))

    def write_state(self, data: bytes) -> None:
        """Append one encoded protocol ``state`` message (a state change)."""
        self._write(encode_record(KIND_STATE, data))
        self.states += 1

    @property
    def duration(self) -> float:
        if self.first_t is None or self.last_t is None:
            return 0.0
        return max(0.0, self.last_t - self.first_t)

    def flush(self, *, fsync: bool = False) -> None:
        """Hand buffered records to the OS (survives a killed process); ``fsync``: to the disk."""
        self._f.flush()
        self._flushed(self.frames, self.last_t)
        if fsync:
            os.fsync(self._f.fileno())

    def _flushed(self, frames: int, last_t: float | None) -> None:
        self._flushed_frames, self._flushed_last_t = frames, last_t
        self._unflushed.clear()

    def in_file(self) -> tuple[int, float]:
        """``(frames, duration)`` of the whole frame records in the file, for a take whose writing
        failed (disk full): the frames written to a buffer the OS then refused are not counted.

        Call it after ``abort`` (or ``close``): the file's size then says what the OS took.
        """
        frames, last_t = self._flushed_frames, self._flushed_last_t
        if self._unflushed:
            try:
                size = os.fstat(self._f.fileno()).st_size if not self._f.closed else self.path.stat().st_size
            except (OSError, ValueError):
                size = -1
            for end, t in self._unflushed:
                if end > size:
                    break
                frames += 1
                if t is not None:
                    last_t = t
        if self.first_t is None or last_t is None or frames == 0:
            return frames, 0.0
        return frames, max(0.0, last_t - self.first_t)

    def close(self, **extra: Any) -> dict[str, Any]:
        """Write the ``end`` summary record, flush, sync and close; returns the summary."""
        summary: dict[str, Any] = {"frames": self.frames, "states": self.states,
                                   "duration": self.duration, "end_us": now_us(), **extra}
        if self.closed:
            return summary
        self.closed = True
        try:
            self._write(encode_end(summary))
            self._f.flush()
            self._flushed(self.frames, self.last_t)
            os.fsync(self._f.fileno())
        finally:
            self._f.close()
        return summary

    def abort(self) -> None:
        """Close without the end record (the take then reads as incomplete)."""
        if not self.closed:
            self.closed = True
            try:
                self._f.close()
            except OSError:
                pass

    def __enter__(self) -> TakeWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            try:
                self.close(aborted=True)
            except OSError:
                self.abort()


class ResultTakeWriter:
    """Offline tracking -> take, one TrackResult at a time (what ``track --take`` calls per frame).

    The file is created at once (errors surface before tracking starts); the header is written
    with the first frame, so ``width``/``height`` may be left 0 and are then taken from it.
    Frames get seq 0, 1, ... and ``t_cap = t_send = start_us + t * 1e6`` (the media position on
    the recording's own clock).  TrackResult -> Frame is the hub's converter.
    """

    def __init__(self, path: str | os.PathLike[str], *, fps: float, source: str, width: int = 0,
                 height: int = 0, mode: str = "markerless", start_us: int | None = None,
                 overwrite: bool = False, stream: int = 0, name: str = "") -> None:
        from server import __version__

        self.start_us = now_us() if start_us is None else int(start_us)
        self.stream = stream
        self._header = TakeHeader(stream=stream, start_us=self.start_us, source=source[:512], mode=mode,
                                  width=max(0, min(65535, int(width))), height=max(0, min(65535, int(height))),
                                  fps=max(0.0, min(1000.0, float(fps))), server_version=__version__,
                                  origin="track", name=name[:64])
        p = Path(path)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            self._file: BinaryIO | None = open(p, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise TakeError(f"{p} already exists (not overwriting a take)") from None
        except OSError as exc:
            raise TakeError(f"cannot create take {p}: {exc.strerror or exc}") from None
        self.path = p
        self._w: TakeWriter | None = None
        self._seq = 0

    def _writer(self, result: Any | None) -> TakeWriter:
        if self._w is None:
            assert self._file is not None
            h = self._header
            if result is not None and not (h.width and h.height):
                h = h.model_copy(update={"width": max(0, min(65535, int(result.width))),
                                         "height": max(0, min(65535, int(result.height)))})
            self._w = TakeWriter(self._file, self.path, h.model_copy(update={"name": h.name or self.path.stem}))
            self._file = None
        return self._w

    def add(self, result: Any) -> Frame:
        """Convert and append one TrackResult; returns the frame written."""
        from server.hub.convert import result_to_frame

        t = float(result.t) if result.t is not None and result.t >= 0 else 0.0
        t_cap = self.start_us + int(round(t * 1e6))
        frame = result_to_frame(result, seq=self._seq, t_cap=t_cap, t_send=t_cap, t=t, stream=self.stream)
        self._writer(result).write_frame(encode(frame), frame.t)
        self._seq += 1
        return frame

    @property
    def frames(self) -> int:
        return self._w.frames if self._w is not None else 0

    def close(self) -> dict[str, Any]:
        summary = self._writer(None).close()
        summary["take"] = str(self.path)
        return summary

    def abort(self) -> None:
        """Close without the end record (the take reads as incomplete)."""
        if self._w is not None:
            self._w.abort()
        elif self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> ResultTakeWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self._writer(None).__exit__(exc_type)


def write_take_from_results(path: str | os.PathLike[str], results: Iterable[Any], *, fps: float, source: str,
                            width: int = 0, height: int = 0, mode: str = "markerless", overwrite: bool = False,
                            start_us: int | None = None) -> dict[str, Any]:
    """Write every TrackResult of ``results`` into a new take at ``path``; returns the summary."""
    with ResultTakeWriter(path, fps=fps, source=source, width=width, height=height, mode=mode,
                          overwrite=overwrite, start_us=start_us) as w:
        for r in results:
            w.add(r)
        summary = w.close()
    return summary
