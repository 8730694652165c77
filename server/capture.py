"""The capture thread: reads a Source and always hands over the NEWEST frame.

A slow tracker never builds a queue of stale frames: the thread writes into a one-item
:class:`LatestSlot`; a frame that is replaced before the tracker took it is counted in
``dropped``.  The thread also owns the source's life cycle:

- a source that fails to open or throws while reading is reported (``source_lost``) and
  re-opened with exponential back-off (``searching`` before each attempt), whatever its kind;
- a finite source (file, folder) that ends is rewound when looping, else reported
  (``source_ended``) and the thread idles until stopped; a pass that lost frames (a damaged
  video: the source's ``end_problem``) is logged as a warning and ends as ``source_ended`` with
  the text "... ended incomplete: ..." (``end`` = "incomplete"; ``lost`` counts the frames);
- non-self-paced sources are paced at their own frame rate when ``realtime`` is set, across
  loop wraps too (the timeline goes on: a one-image folder at 5 fps gives 5 fps);
- a state is reported before the first frame after it is put, and after the last frame before
  it (``captured`` at the time of the callback tells which frames came before it).

Callbacks run ON THIS THREAD; the server wraps them with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from protocol.codec import now_us

from .sources.base import Source

log = logging.getLogger(__name__)

#: source states reported through ``on_state`` ("ok" = frames are flowing again)
SOURCE_STATES = ("searching", "source_lost", "source_ended", "ok")
#: a source that stays unavailable is reported again (a warning) this often, its retries at DEBUG
OPEN_REMINDER_S = 60.0


@dataclass(slots=True)
class Captured:
    """A frame as handed to the tracker."""

    image: np.ndarray
    #: source time (s), monotonic within the stream (looping: a pass's first frame is one period
    #: after the previous pass's last one, whatever t the source starts at)
    t: float
    #: capture wall-clock time, µs since the epoch
    t_cap: int
    #: capture counter (0, 1, ...)
    index: int
    #: a pretracked source's recorded protocol Frame (replay): broadcast it instead of tracking
    pretracked: Any = None


class LatestSlot:
    """A thread-safe one-item slot: ``put`` replaces, ``take`` empties."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: Captured | None = None
        #: items replaced before anyone took them
        self.dropped = 0

    def put(self, item: Captured) -> bool:
        """Store ``item``; True when it replaced an item nobody took (counted as dropped)."""
        with self._lock:
            replaced = self._item is not None
            if replaced:
                self.dropped += 1
            self._item = item
            return replaced

    def take(self) -> Captured | None:
        with self._lock:
            item, self._item = self._item, None
            return item


class RateMeter:
    """Exponentially smoothed event rate (events per second)."""

    def __init__(self, alpha: float = 0.1) -> None:
        self.alpha = alpha
        self._last: float | None = None
        self._interval = 0.0

    def tick(self, now: float) -> None:
        if self._last is not None:
            dt = now - self._last
            self._interval = dt if self._interval == 0.0 else self._interval + self.alpha * (dt - self._interval)
        self._last = now

    def rate(self, now: float | None = None) -> float:
        if self._interval <= 0.0 or self._last is None:
            return 0.0
        now = time.monotonic() if now is None else now
        if now - self._last > max(2.0, 5 * self._interval):  # nothing for a while
            return 0.0
        return 1.0 / self._interval


class CaptureThread(threading.Thread):
    """Runs ``source`` until :meth:`stop`; see the module docstring."""

    def __init__(
        self,
        source: Source,
        *,
        on_frame: Callable[[], None],
        on_state: Callable[[str, str], None],
        loop: bool = False,
        realtime: bool = True,
        retry_min: float = 0.25,
        retry_max: float = 5.0,
        opened: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(name=f"capture[{source.description}]", daemon=True)
        self.source = source
        self.slot = LatestSlot()
        self._on_frame = on_frame
        self._on_state = on_state
        self._loop = loop
        self._realtime = realtime
        self._retry_min = retry_min
        self._retry_max = retry_max
        self._opened = opened
        #: the pacing clock (seconds; tests inject a fake one)
        self._clock = clock
        self._stop_event = threading.Event()
        self.meter = RateMeter()
        self.captured = 0
        self.failures = 0
        #: failed opens in a row, and when the last one was logged as a warning (monotonic s)
        self._open_failures = 0
        self._open_told = 0.0
        self.state = "searching"
        #: how the source's last pass ended: None (not ended, or looping), "complete", "incomplete"
        self.end: str | None = None
        #: times a looping source was rewound
        self.loops = 0
        self._problem_logged = False

    # ---- control -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop_event.set()
        wake = getattr(self.source, "wake", None)
        if callable(wake):  # a self-paced source waiting for its next frame returns at once
            try:
                wake()
            except Exception:
                log.debug("source wake() failed", exc_info=True)

    @property
    def stopping(self) -> bool:
        return self._stop_event.is_set()

    @property
    def dropped(self) -> int:
        return self.slot.dropped

    @property
    def lost(self) -> int:
        """Frames the source lost (a damaged video's undecodable frames, unreadable images)."""
        try:
            return int(getattr(self.source, "frames_lost", 0) or 0)
        except (TypeError, ValueError):
            return 0

    def fps(self) -> float:
        return self.meter.rate()

    # ---- thread ------------------------------------------------------------------------------
    def _set_state(self, state: str, text: str = "") -> None:
        if state != self.state or state != "ok":
            self.state = state
            try:
                self._on_state(state, text)
            except Exception:  # the loop may be gone at shutdown
                log.debug("state callback failed", exc_info=True)

    def run(self) -> None:
        backoff = self._retry_min
        while not self.stopping:
            if not self._opened:
                self._set_state("searching", f"opening {self.source.description}")
                try:
                    self.source.open()
                except Exception as exc:
                    self.failures += 1
                    self._open_failures += 1
                    text = f"{self.source.description}: {exc}"
                    # the first failure is a warning; the retries of a source that stays away (an
                    # unplugged camera, every few seconds for as long as the server runs) are DEBUG,
                    # with a reminder about once a minute
                    n = self._open_failures
                    now = time.monotonic()
                    if n == 1 or now - self._open_told >= OPEN_REMINDER_S:
                        self._open_told = now
                        again = "" if n == 1 else f" (still, after {n} attempts)"
                        log.warning("source unavailable (%s)%s; retrying in %.2f s", text, again, backoff)
                    else:
                        log.debug("source unavailable (%s); retrying in %.2f s (attempt %d)", text, backoff, n)
                    self._set_state("source_lost", f"{text}; retrying in {backoff:.1f} s")
                    self._stop_event.wait(backoff)
                    backoff = min(backoff * 2.0, self._retry_max)
                    continue
                self._opened = True
                if self._open_failures:
                    log.info("source %s opened after %d failed attempts", self.source.description,
                             self._open_failures)
                    self._open_failures = 0
            outcome = self._pump()
            if outcome == "failed":
                self._opened = False
                self._stop_event.wait(backoff)
                backoff = min(backoff * 2.0, self._retry_max)
            elif outcome == "ended":
                self._stop_event.wait()
            else:
                backoff = self._retry_min
        try:
            self.source.close()
        except Exception:
            log.debug("closing the source failed", exc_info=True)

    def _pump(self) -> str:
        """Read frames until the source fails ('failed'), ends ('ended') or we stop ('stopped')."""
        source = self.source
        pretracked = bool(getattr(source, "pretracked", False))
        offset = 0.0
        last_t = 0.0
        #: after a wrap: the t the next pass's first frame gets (one period after the last frame)
        wrap_t: float | None = None
        pace_wall: float | None = None
        pace_t = 0.0
        first = True
        pass_frames = 0
        self.end = None
        while not self.stopping:
            try:
                frame = source.read()
            except Exception as exc:
                self.failures += 1
                log.warning("source %s failed: %s", source.description, exc)
                self._set_state("source_lost", f"{source.description}: {exc}")
                try:
                    source.close()
                except Exception:
                    log.debug("close after failure failed", exc_info=True)
                return "failed"
            if frame is None and self._stop_event.is_set():
                return "stopped"  # woken to stop (wake()): not the source's end
            if frame is None:
                problem = str(getattr(source, "end_problem", "") or "")
                if self._loop and pass_frames > 0 and source.rewind():
                    if problem:
                        self._log_problem(f"source {source.description}: pass {self.loops + 1} incomplete: "
                                          f"{problem} ({self.lost} frames lost so far); looping")
                    period = 1.0 / source.fps if source.fps > 0 else 0.0
                    # the timeline goes on: the next frame is due one period after the last one,
                    # on the same pacing reference (a new reference would serve it unpaced).  The
                    # offset is set from that pass's first t: a source's t need not start at 0
                    # (a take recorded mid-run starts where its recording did)
                    wrap_t = last_t + period
                    pass_frames = 0
                    self.loops += 1
                    if self.loops == 1:
                        log.info("source %s: looping (further wraps are logged at DEBUG)", source.description)
                    else:
                        log.debug("source %s: looping (wrap %d)", source.description, self.loops)
                    continue
                if self._loop and pass_frames == 0:
                    log.warning("source %s: no frame since %s: not looping", source.description,
                                "the last rewind" if self.loops else "it opened")
                if problem:
                    self.end = "incomplete"
                    log.warning("source %s ended incomplete: %s", source.description, problem)
                    self._set_state("source_ended", f"{source.description} ended incomplete: {problem}")
                else:
                    self.end = "complete"
                    log.info("source %s ended", source.description)
                    self._set_state("source_ended", f"{source.description} ended")
                return "ended"
            if wrap_t is not None:
                offset, wrap_t = wrap_t - frame.t, None
            t = offset + frame.t
            if not source.self_paced and self._realtime:
                now = self._clock()
                if pace_wall is None or t < pace_t:
                    pace_wall, pace_t = now, t
                else:
                    delay = pace_wall + (t - pace_t) - now
                    if delay > 0:
                        if self._stop_event.wait(delay):
                            return "stopped"
                    elif delay < -1.0:  # far behind: re-anchor instead of racing
                        pace_wall, pace_t = now, t
            last_t = t
            pass_frames += 1
            if first:  # before the frame is put: the frame comes after "ok" (see the module doc)
                self._set_state("ok", "")
                first = False
            item = Captured(frame.image, t, now_us(), self.captured,
                            getattr(frame, "frame", None) if pretracked else None)
            self.captured += 1
            self.meter.tick(time.monotonic())
            self.slot.put(item)
            try:
                self._on_frame()
            except Exception:
                log.debug("frame callback failed", exc_info=True)
        return "stopped"

    def _log_problem(self, text: str) -> None:
        """A looping source's incomplete pass: a warning the first time, then DEBUG (status counts)."""
        if self._problem_logged:
            log.debug("%s", text)
        else:
            self._problem_logged = True
            log.warning("%s (later passes are logged at DEBUG; status 'dropped.source' counts the frames)", text)
