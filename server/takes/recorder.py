"""The server's take recorder: non-blocking ``write`` on the event loop, file I/O on a thread.

Each ``start`` opens a new take and a writer thread that drains a bounded queue; ``write``
only does ``put_nowait`` (a frame that finds the queue full - the disk stalled - is dropped and
counted).  The writer flushes to the OS at least every ``flush_interval`` seconds (default 0.25)
and fsyncs every ``fsync_interval`` (1.0), so a killed server loses well under a second.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.codec import now_us
from protocol.messages import Frame

from .format import KIND_FRAME, KIND_STATE, TakeError, TakeHeader
from .writer import TakeWriter

log = logging.getLogger(__name__)

#: put into the queue by ``stop``: wakes the writer at once (it would sit out its flush interval)
_STOP = object()


@dataclass
class SourceInfo:
    """What the header says about the source (the hub updates it when the source opens)."""

    source: str = ""
    width: int = 0
    height: int = 0
    fps: float = 0.0
    mode: str = "markerless"


@dataclass
class _Counters:
    # counters written only by the event loop (queue full) ...
    queued: int = 0
    dropped: int = 0
    video_queued: int = 0
    video_dropped: int = 0
    # ... and only by the writer threads (write failed, wrong frame size)
    written: int = 0
    failed: int = 0
    video_written: int = 0
    video_failed: int = 0
    error: str = ""
    video_error: str = ""
    #: the file may hold part of a record (a write or flush failed): no end record after it
    broken: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class _VideoSink:
    """Source video beside the take: cv2.VideoWriter plus a ``index,t`` timestamps file."""

    def __init__(self, path: Path, fps: float, fourcc: str) -> None:
        self.path = path
        self.fps = fps if fps > 0 else 30.0
        self.fourcc = fourcc
        self._vw: Any = None
        self._size: tuple[int, int] | None = None
        self._times = open(path.with_suffix(path.suffix + ".times.csv"), "w", encoding="utf-8")  # noqa: SIM115
        self._times.write("index,t\n")
        self.frames = 0

    def write(self, img: np.ndarray, t: float) -> bool:
        import cv2

        h, w = img.shape[:2]
        if self._vw is None:
            self._vw = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*self.fourcc), self.fps, (w, h))
            if not self._vw.isOpened():
                raise TakeError(f"cannot open video writer for {self.path} (codec {self.fourcc!r})")
            self._size = (w, h)
        elif (w, h) != self._size:
            return False  # a video has one frame size; frames of another size are dropped
        self._vw.write(img)
        self._times.write(f"{self.frames},{t!r}\n")
        self.frames += 1
        return True

    def flush(self) -> None:
        self._times.flush()

    def close(self) -> None:
        if self._vw is not None:
            self._vw.release()
        self._times.close()


class _Session:
    """One take being recorded: its file, queue(s) and writer thread(s)."""

    #: the queues' type (tests put one in that never times out, to see that ``stop`` wakes the writer)
    queue_class: type[queue.Queue[Any]] = queue.Queue

    def __init__(self, writer: TakeWriter, *, queue_size: int, flush_interval: float, fsync_interval: float,
                 video: _VideoSink | None, video_queue_size: int) -> None:
        self.writer = writer
        self.path = writer.path
        self.q: queue.Queue[Any] = self.queue_class(maxsize=queue_size)
        self.flush_interval = flush_interval
        self.fsync_interval = fsync_interval
        self.stopping = threading.Event()
        self.c = _Counters()
        self.summary: dict[str, Any] = {}
        self.video = video
        self.vq: queue.Queue[Any] | None = self.queue_class(maxsize=video_queue_size) if video else None
        self.thread = threading.Thread(target=self._run, name=f"take-writer:{self.path.name}", daemon=True)
        self.vthread = (threading.Thread(target=self._run_video, name=f"take-video:{self.path.name}", daemon=True)
                        if video else None)
        self.thread.start()
        if self.vthread:
            self.vthread.start()

    # ---- writer thread --------------------------------------------------------------------------
    def _run(self) -> None:
        w = self.writer
        last_flush = last_sync = time.monotonic()
        dirty = False
        while True:
            stopping = self.stopping.is_set()
            try:
                item = self.q.get(timeout=0.02 if stopping else self.flush_interval)
            except queue.Empty:
                item = None
                if stopping:
                    break
            if item is _STOP:  # stopping is set: drain what is left, then end
                item = None
            if item is not None:
                kind, payload, t = item
                if self.c.error:
                    if kind == KIND_FRAME:
                        self.c.failed += 1
                else:
                    try:
                        if kind == KIND_FRAME:
                            w.write_frame(payload, t)
                            self.c.written += 1
                        else:
                            w.write_state(payload)
                        dirty = True
                    except (OSError, TakeError) as exc:
                        self.c.broken = self.c.broken or isinstance(exc, OSError)
                        self.c.error = f"writing {self.path} failed: {exc}"
                        log.error("%s; further frames of this take are dropped", self.c.error)
                        if kind == KIND_FRAME:
                            self.c.failed += 1
            now = time.monotonic()
            if dirty and not self.c.error and now - last_flush >= self.flush_interval:
                try:
                    sync = self.fsync_interval >= 0 and now - last_sync >= self.fsync_interval
                    w.flush(fsync=sync)
                    if sync:
                        last_sync = now
                except OSError as exc:
                    self.c.broken = True
                    self.c.error = f"flushing {self.path} failed: {exc}"
                    log.error("%s; further frames of this take are dropped", self.c.error)
                last_flush = now
                dirty = False
        self._finish()

    def _finish(self) -> None:
        extra: dict[str, Any] = {"dropped": self.c.dropped + self.c.failed}
        if self.video is not None:
            if self.vthread is not None:
                self.vthread.join()
            extra.update(video=self.video.path.name, video_frames=self.c.video_written,
                         video_dropped=self.c.video_dropped + self.c.video_failed)
        if self.c.error:
            extra["error"] = self.c.error[:500]
        if not self.c.broken:
            try:
                self.summary = self.writer.close(**extra)
                return
            except OSError as exc:  # the first failure of this take (else it would be broken)
                self.c.error = f"closing {self.path} failed: {exc}"
                log.error("%s", self.c.error)
                extra["error"] = self.c.error[:500]
        # the file may end inside a record: an end record after it would read as corrupt, so the
        # take is left without one (it reads as truncated).  Count what the file really holds:
        # frames the OS refused (still in the buffer) are dropped ones
        self.writer.abort()
        frames, duration = self.writer.in_file()
        lost = max(0, self.c.written - frames)
        extra["dropped"] += lost
        self.summary = {"frames": frames, "duration": duration, **extra}

    def _run_video(self) -> None:
        assert self.vq is not None and self.video is not None
        last_flush = time.monotonic()
        while True:
            try:
                item = self.vq.get(timeout=0.02 if self.stopping.is_set() else self.flush_interval)
            except queue.Empty:
                if self.stopping.is_set():
                    break
                continue
            if item is _STOP:  # stopping is set: drain what is left, then end
                continue
            img, t = item
            if self.c.video_error:
                self.c.video_failed += 1
                continue
            try:
                if self.video.write(img, t):
                    self.c.video_written += 1
                else:
                    self.c.video_failed += 1
            except Exception as exc:  # cv2 errors, full disk: the take itself goes on
                self.c.video_error = str(exc)
                log.error("source video %s: %s; video frames are dropped", self.video.path, exc)
                self.c.video_failed += 1
            now = time.monotonic()
            if now - last_flush >= self.flush_interval:
                self.video.flush()
                last_flush = now
        try:
            self.video.close()
        except Exception as exc:
            log.error("closing source video %s failed: %s", self.video.path, exc)


class TakeRecorder:
    """Records the broadcast frames into takes under ``directory`` (see module docstring).

    ``write``, ``write_state`` and ``write_video`` never block (call them on the event loop);
    ``start`` creates a file (a few hundred bytes, synchronous); ``stop`` waits up to
    ``timeout`` seconds for the writer to drain (call it via ``asyncio.to_thread`` if the disk
    may be slow).
    """

    def __init__(self, directory: str | os.PathLike[str], *, stream: int = 0, source: str = "",
                 width: int = 0, height: int = 0, fps: float = 0.0, mode: str = "markerless",
                 record_video: bool = False, video_fourcc: str = "mp4v", video_ext: str = ".mp4",
                 queue_size: int = 4096, video_queue_size: int = 16,
                 flush_interval: float = 0.25, fsync_interval: float = 1.0, server_version: str | None = None) -> None:
        if queue_size < 1 or video_queue_size < 1:
            raise ValueError("queue sizes must be >= 1")
        if not (0 < flush_interval <= 0.5):
            raise ValueError("flush_interval must be within (0, 0.5] seconds (a kill loses at most a second)")
        if server_version is None:
            from server import __version__ as server_version
        self.directory = Path(directory)
        self.stream = stream
        self.info = SourceInfo(source, width, height, fps, mode)
        self.record_video = record_video
        self.video_fourcc = video_fourcc
        self.video_ext = video_ext
        self.queue_size = queue_size
        self.video_queue_size = video_queue_size
        self.flush_interval = flush_interval
        self.fsync_interval = fsync_interval
        self.server_version = server_version
        self._session: _Session | None = None
        self._old: list[_Session] = []
        self._lock = threading.Lock()

    def update_source(self, *, source: str | None = None, width: int | None = None, height: int | None = None,
                      fps: float | None = None, mode: str | None = None) -> None:
        """New source facts for the header of the NEXT take."""
        for key, value in (("source", source), ("width", width), ("height", height), ("fps", fps), ("mode", mode)):
            if value is not None:
                setattr(self.info, key, value)

    @property
    def recording(self) -> bool:
        return self._session is not None

    @property
    def path(self) -> Path | None:
        s = self._session
        return s.path if s else None

    def start(self, name: str | None = None) -> str:
        """Begin a NEW take (unique file name under the directory); returns its path.

        Raises TakeError when already recording or when the file cannot be created.
        """
        with self._lock:
            if self._session is not None:
                raise TakeError(f"already recording {self._session.path}")
            i = self.info
            header = TakeHeader(stream=self.stream, start_us=now_us(), source=i.source[:512], mode=i.mode,
                                width=max(0, min(65535, int(i.width))), height=max(0, min(65535, int(i.height))),
                                fps=max(0.0, min(1000.0, float(i.fps))), server_version=self.server_version,
                                origin="record")
            writer = TakeWriter.create(self.directory, name, header,
                                       video_ext=self.video_ext if self.record_video else None)
            video = None
            if self.record_video:
                vpath = writer.path.with_suffix(self.video_ext)
                try:
                    video = _VideoSink(vpath, i.fps, self.video_fourcc)
                except OSError as exc:
                    writer.abort()
                    raise TakeError(f"cannot create source video {vpath}: {exc.strerror or exc}") from None
            self._session = _Session(writer, queue_size=self.queue_size, flush_interval=self.flush_interval,
                                     fsync_interval=self.fsync_interval, video=video,
                                     video_queue_size=self.video_queue_size)
            self._old = [s for s in self._old if s.thread.is_alive()]
            log.info("recording take %s", writer.path)
            return str(writer.path)

    def write(self, frame_bytes: bytes, frame: Frame | None = None) -> None:
        """Queue one encoded broadcast frame (never blocks; dropped and counted when the queue is full).

        ``frame`` (the model of the same bytes, optional) saves the writer thread decoding ``t``.
        """
        s = self._session
        if s is None:
            return
        try:
            s.q.put_nowait((KIND_FRAME, frame_bytes, None if frame is None else frame.t))
            s.c.queued += 1
        except queue.Full:
            s.c.dropped += 1

    def write_state(self, state_bytes: bytes) -> None:
        """Queue one encoded ``state`` message (call it at state changes)."""
        s = self._session
        if s is None:
            return
        try:
            s.q.put_nowait((KIND_STATE, state_bytes, None))
        except queue.Full:
            s.c.dropped += 1

    def write_video(self, frame_bgr: np.ndarray, t: float) -> None:
        """Queue one source image for the video beside the take (no-op without ``record_video``).

        The array is not copied: the caller must not modify it afterwards (sources hand out a
        fresh array per frame).
        """
        s = self._session
        if s is None or s.vq is None:
            return
        try:
            s.vq.put_nowait((frame_bgr, float(t)))
            s.c.video_queued += 1
        except queue.Full:
            s.c.video_dropped += 1

    def stats(self) -> dict[str, Any]:
        """Live counters of the take being recorded (empty when not recording)."""
        s = self._session
        if s is None:
            return {}
        return {"take": str(s.path), "frames": s.c.queued, "written": s.c.written,
                "dropped": s.c.dropped + s.c.failed, "backlog": s.q.qsize(), "video_frames": s.c.video_written,
                "video_dropped": s.c.video_dropped + s.c.video_failed, "error": s.c.error,
                "video_error": s.c.video_error}

    def stop(self, timeout: float = 5.0) -> dict[str, Any]:
        """End the take; waits up to ``timeout`` s for the queue to drain.

        Returns ``{"take", "frames", "duration", "dropped", "complete", ...}``; ``complete`` is False
        when the writer was still draining at the timeout (it finishes in the background, and
        ``frames`` is then the number queued).
        """
        with self._lock:
            s = self._session
            if s is None:
                raise TakeError("not recording")
            self._session = None
            s.stopping.set()
        for q in (s.q, s.vq):
            if q is not None:
                try:
                    q.put_nowait(_STOP)  # wake the writer now (a full queue keeps it busy anyway)
                except queue.Full:
                    pass
        s.thread.join(timeout)
        if s.thread.is_alive():
            self._old.append(s)
            log.warning("take %s: writer still draining %d records", s.path, s.q.qsize())
            return {"take": str(s.path), "frames": s.c.queued, "duration": s.writer.duration,
                    "dropped": s.c.dropped + s.c.failed, "complete": False}
        out = {"take": str(s.path), "frames": s.summary.get("frames", s.c.written),
               "duration": float(s.summary.get("duration", 0.0)),
               "dropped": s.summary.get("dropped", s.c.dropped + s.c.failed), "complete": True}
        for key in ("video", "video_frames", "video_dropped", "error"):
            if key in s.summary:
                out[key] = s.summary[key]
        if "video" in out:
            out["video"] = str(s.path.with_name(out["video"]))
        if "error" in out:  # the failure itself was logged (ERROR) when it happened
            log.warning("take %s: %d frames, %.1f s, %d dropped, after a failure%s", s.path, out["frames"],
                        out["duration"], out["dropped"],
                        " (no end record: it reads as truncated)" if s.c.broken else "")
        else:
            log.info("take %s: %d frames, %.1f s, %d dropped", s.path, out["frames"], out["duration"],
                     out["dropped"])
        return out

    def close(self, timeout: float = 10.0) -> None:
        """Stop recording (if so) and wait for every writer thread."""
        if self._session is not None:
            self.stop(timeout)
        for s in self._old:
            s.thread.join(timeout)
        self._old = [s for s in self._old if s.thread.is_alive()]
