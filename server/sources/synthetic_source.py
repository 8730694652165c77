"""``--source synthetic``: the scripted synthetic actor (server/sources/synthetic.py) as a live source.

It paces itself at ``fps`` on an absolute schedule (no drift), loops its script forever and
keeps ``t`` monotonic (frame index / fps).
"""

from __future__ import annotations

import threading
import time

from .base import SourceBase, SourceError, SourceFrame


class SyntheticSource(SourceBase):
    live = False
    self_paced = True

    def __init__(self, width: int = 640, height: int = 480, fps: float = 30.0, seed: int = 0,
                 markers: bool = False) -> None:
        self._args = (width, height, fps, seed, markers)
        self.description = f"synthetic:{width}x{height}@{fps:g}"
        self._fps = float(fps)
        self._size = (int(width), int(height))
        self._actor = None
        self._index = 0
        self._next = 0.0
        #: ground truth of the last rendered frame (server/sources/synthetic.py ActorTruth)
        self.last_truth: object | None = None
        self._wake = threading.Event()

    def open(self) -> None:
        try:
            from .synthetic import SyntheticActor
        except ImportError as exc:  # pragma: no cover - the actor ships with the server
            raise SourceError(f"the synthetic actor is not available: {exc}") from None
        width, height, fps, seed, markers = self._args
        try:
            self._actor = SyntheticActor(width, height, fps, seed, markers=markers)
        except ValueError as exc:
            raise SourceError(f"synthetic source: {exc}") from None
        self._index = 0
        self._next = time.monotonic()
        self._wake.clear()

    def read(self) -> SourceFrame | None:
        if self._actor is None:
            raise SourceError("synthetic source is not open")
        delay = self._next - time.monotonic()
        if delay > 0:
            if self._wake.wait(delay):  # told to stop (CaptureThread.stop -> wake())
                return None
        elif delay < -2.0 / self._fps:  # fell behind (machine busy): restart the schedule
            self._next = time.monotonic()
        self._next += 1.0 / self._fps
        image, truth = self._actor.render(self._index)
        self.last_truth = truth
        frame = SourceFrame(image, self._index / self._fps)
        self._index += 1
        return frame

    def close(self) -> None:
        self._actor = None

    def wake(self) -> None:
        """Interrupt a ``read`` waiting for its frame (thread-safe); later reads return None."""
        self._wake.set()

    def rewind(self) -> bool:
        return False
