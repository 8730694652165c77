"""What a frame source is: open, read the next frame, close.  No threads, no pacing here.

The capture thread (server/capture.py) drives a source: it opens it, reads frames, paces file
sources, re-opens live sources that fail, and hands the newest frame to the tracker.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class SourceError(RuntimeError):
    """The source cannot be opened or failed while reading (a live source is retried)."""


@dataclass(slots=True)
class SourceFrame:
    """One captured image.  ``t`` is source time in seconds (media time for files)."""

    image: np.ndarray
    t: float


@runtime_checkable
class Source(Protocol):
    """A frame source.  ``read`` returns None at the end of a finite source."""

    #: human-readable description for hello/state/logs, e.g. "camera:0", "video:clip.mp4"
    description: str
    #: True for cameras (time = seconds since the stream started, re-opened when lost);
    #: False for files, folders, synthetic and replay (time = media position)
    live: bool
    #: the source paces itself (blocks in ``read`` until the frame is due), e.g. a camera
    self_paced: bool

    def open(self) -> None:
        """Open the device/file; raises SourceError.  May be called again after close()."""

    def read(self) -> SourceFrame | None:
        """The next frame, None at the end; raises SourceError when the source failed."""

    def close(self) -> None:
        """Release the device/file (idempotent)."""

    @property
    def fps(self) -> float:
        """Nominal frame rate (0 when unknown)."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frames (0, 0 before open when unknown)."""

    def rewind(self) -> bool:
        """Go back to the start (for --loop); False when the source cannot.

        Optional: ``wake()``, called from another thread when the capture thread is told to
        stop, makes a ``read`` that waits for its frame's due time return None at once (a
        self-paced source at a slow rate would otherwise hold shutdown for up to a frame period).
        """


class SourceBase:
    """The ``fps`` and ``size`` properties of a :class:`Source`, read from ``_fps`` and ``_size``.

    The built-in sources inherit it and keep those two attributes up to date themselves.
    """

    _fps: float
    _size: tuple[int, int]

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def size(self) -> tuple[int, int]:
        return self._size
