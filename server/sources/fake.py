"""A scriptable source for tests and benchmarks: plain frames, failures on demand.

- ``FakeSource(n_frames=None)`` delivers frames forever (or ``n_frames`` then ends);
- ``vanish()`` makes reads and opens fail (a camera unplugged) until ``restore()``;
- ``raise_on`` = frame indices whose read raises a non-SourceError exception (a buggy source).

Frames are small uniform grey images whose level encodes the frame index (mod 256).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from .base import SourceBase, SourceError, SourceFrame


class FakeSource(SourceBase):
    def __init__(self, width: int = 160, height: int = 120, fps: float = 30.0, *, n_frames: int | None = None,
                 live: bool = True, raise_on: set[int] | frozenset[int] = frozenset(),
                 description: str = "fake") -> None:
        self.description = description
        self.live = live
        self.self_paced = live
        self._fps = float(fps)
        self._size = (int(width), int(height))
        self.n_frames = n_frames
        self.raise_on = set(raise_on)
        self._gone = threading.Event()
        self._index = 0
        self._next = 0.0
        self.opened = 0
        self.open_failures = 0

    # ---- test controls -------------------------------------------------------------------------
    def vanish(self) -> None:
        self._gone.set()

    def restore(self) -> None:
        self._gone.clear()

    # ---- Source --------------------------------------------------------------------------------
    def open(self) -> None:
        if self._gone.is_set():
            self.open_failures += 1
            raise SourceError(f"{self.description} is not connected")
        self.opened += 1
        self._next = time.monotonic()

    def read(self) -> SourceFrame | None:
        if self._gone.is_set():
            raise SourceError(f"{self.description} disappeared")
        if self.n_frames is not None and self._index >= self.n_frames:
            return None
        i = self._index
        self._index += 1
        if i in self.raise_on:
            raise RuntimeError(f"fake failure at frame {i}")
        if self.self_paced:
            delay = self._next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._next = max(self._next + 1.0 / self._fps, time.monotonic() - 1.0 / self._fps)
        w, h = self._size
        image = np.full((h, w, 3), i % 256, dtype=np.uint8)
        return SourceFrame(image, i / self._fps)

    def close(self) -> None:
        pass

    def rewind(self) -> bool:
        self._index = 0
        return True
