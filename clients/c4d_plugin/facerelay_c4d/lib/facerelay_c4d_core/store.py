"""Thread-safe stores the receiver thread writes and the main/expression threads read.

- :class:`LatestFrame`: the newest frame plus a version counter, behind a lock (readers never wait
  on I/O: the lock is held only to swap a reference);
- :class:`RecordBuffer`: a bounded recording of frames (armed/stopped; stops adding when full and
  counts what it could not keep);
- :class:`RangeAccumulator`: per-channel min/max while a range calibration runs;
- :class:`RecentFrames`: the last few seconds of frames (for a local neutral).
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Deque, Dict, List, Optional, Tuple

from .frames import FaceFrame
from .seqnum import seq_diff


class LatestFrame:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frame: Optional[FaceFrame] = None
        self._version = 0

    def put(self, frame: FaceFrame) -> int:
        with self._lock:
            self._frame = frame
            self._version += 1
            return self._version

    def get(self) -> Tuple[Optional[FaceFrame], int]:
        """(frame, version); version increases by one per ``put``."""
        with self._lock:
            return self._frame, self._version

    def clear(self) -> None:
        with self._lock:
            self._frame = None


class RecordBuffer:
    def __init__(self, capacity: int = 20000) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self._lock = threading.Lock()
        self._frames: List[FaceFrame] = []
        self._armed = False
        self.overflow = 0

    @property
    def armed(self) -> bool:
        return self._armed

    def arm(self) -> None:
        """Start a new recording (the previous one is discarded)."""
        with self._lock:
            self._frames = []
            self.overflow = 0
            self._armed = True

    def stop(self) -> int:
        with self._lock:
            self._armed = False
            return len(self._frames)

    def add(self, frame: FaceFrame) -> bool:
        if not self._armed:
            return False
        with self._lock:
            if not self._armed:
                return False
            if len(self._frames) >= self.capacity:
                self.overflow += 1
                return False
            self._frames.append(frame)
            return True

    def frames(self) -> List[FaceFrame]:
        with self._lock:
            return list(self._frames)

    def missing(self) -> int:
        """Frames the server made during the recording that it does not hold (lost on the way, or
        skipped by the server): gaps in ``seq`` between consecutive recorded frames of one session
        (a jump back, e.g. a server restart, starts counting anew)."""
        with self._lock:
            frames = list(self._frames)
        gaps = 0
        for a, b in zip(frames, frames[1:]):
            d = seq_diff(b.seq, a.seq)
            if 1 < d < 1 << 20:
                gaps += d - 1
        return gaps

    def __len__(self) -> int:
        with self._lock:
            return len(self._frames)

    def clear(self) -> None:
        with self._lock:
            self._frames = []
            self.overflow = 0
            self._armed = False


class RangeAccumulator:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active = False
        self._lo: Dict[str, float] = {}
        self._hi: Dict[str, float] = {}
        self.frames = 0

    @property
    def active(self) -> bool:
        return self._active

    def start(self) -> None:
        with self._lock:
            self._lo, self._hi, self.frames = {}, {}, 0
            self._active = True

    def add(self, frame: FaceFrame) -> None:
        if not self._active or not frame.tracking:
            return
        with self._lock:
            if not self._active:
                return
            self.frames += 1
            for name, v in frame.channels.items():
                if v < self._lo.get(name, v + 1.0):
                    self._lo[name] = v
                if v > self._hi.get(name, v - 1.0):
                    self._hi[name] = v

    def stop(self) -> Dict[str, Tuple[float, float]]:
        """Stop and return {channel: (min, max)} over the tracked frames seen."""
        with self._lock:
            self._active = False
            return {k: (self._lo[k], self._hi[k]) for k in self._lo}


class RecentFrames:
    def __init__(self, maxlen: int = 240) -> None:
        self._lock = threading.Lock()
        self._frames: Deque[FaceFrame] = deque(maxlen=maxlen)

    def add(self, frame: FaceFrame) -> None:
        with self._lock:
            self._frames.append(frame)

    def last(self, seconds: float, now: float) -> List[FaceFrame]:
        """Frames that arrived within ``seconds`` before ``now`` (local monotonic clock)."""
        with self._lock:
            return [f for f in self._frames if now - f.received <= seconds]

    def clear(self) -> None:
        with self._lock:
            self._frames.clear()
