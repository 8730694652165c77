"""Live tracking with a fixed look-ahead: each result ``frames`` frames late, smoothed both ways.

The live post-processor (fixation, head-motion-compensated One-Euro smoothing, channels) is
causal, so its smoothing lags a moving point or channel.  Offline, ``track`` averages it with a
second post-processor run backwards in time (:class:`~server.tracking.offline.TwoWaySmoother`),
which cancels the lag.  Live, the same works with a few frames of delay: when frame t + N has
been detected, frame t is published as the mean of the forward post-processor's result for it and
a backward run from t + N down to t (a fresh post-processor, so N + 1 extra post-processings per
frame: about 1.5-2 ms a frame at N = 3, ``bench/bench_tracking.py --lookahead 3``).  Measured on the development clips (``docs/tracking.md``,
"Look-ahead"), N = 3 already gives what the offline two-way smoothing gives.

:class:`LookaheadTracker` wraps a :class:`~server.tracking.pipeline.Tracker`: the tracker
detects (``detect`` + ``finish_raw``) and its own post-processor is the forward run, so its
control operations (``set_option``, ``calibrate_neutral``, ``set_mode``, ...) keep working on the
tracker itself, and each backward run starts from the forward one's current options and neutral.
Frames are pushed with a tag (the server's captured frame) and come back with it, in order.
Frames in, results out: no sockets, no threads, no camera.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from .offline import TwoWaySmoother
from .pipeline import Tracker
from .result import TrackResult

#: the largest look-ahead accepted, frames (1 s at 30 fps: beyond it the delay is the problem)
MAX_LOOKAHEAD = 30


class LookaheadTracker:
    """``tracker`` with every result ``frames`` (1..MAX_LOOKAHEAD) frames late and smoothed both ways.

    :meth:`push` tracks one frame and returns the (tag, result) pairs that are ready (none for
    the first ``frames`` frames, then one each); :meth:`flush` returns the held-back ones (a
    source that ended or was lost: nothing is dropped); :meth:`run` does both over a whole
    input.  The tracker needs its post-processor (``postprocess=True``, the default)."""

    def __init__(self, tracker: Tracker, frames: int) -> None:
        if not 1 <= frames <= MAX_LOOKAHEAD:
            raise ValueError(f"look-ahead must be 1..{MAX_LOOKAHEAD} frames, got {frames!r}")
        if tracker.post is None:
            raise ValueError("the look-ahead needs the tracker's post-processor (postprocess=True)")
        self.tracker = tracker
        self.frames = frames
        self._smoother = TwoWaySmoother(tracker.config, chunk=1, margin=frames, forward=tracker.post)

    @property
    def pending(self) -> int:
        """Frames tracked whose results are still held back."""
        return len(self._smoother)

    def push(self, tag: Any, frame: np.ndarray, t: float) -> list[tuple[Any, TrackResult]]:
        """Track ``frame`` (time ``t`` s); the results now ready, oldest first."""
        return self._smoother.push(tag, self.tracker.finish_raw(self.tracker.detect(frame, t)))

    def flush(self) -> list[tuple[Any, TrackResult]]:
        """Every held-back result, oldest first (the backward run then starts at the newest frame)."""
        return self._smoother.flush()

    def run(self, frames: Iterable[tuple[Any, np.ndarray | None, float]]) -> Iterator[tuple[Any, TrackResult]]:
        """Every (tag, result) of ``frames`` ((tag, frame, t s) in order), then the flush: a whole input."""
        for tag, frame, t in frames:
            yield from self.push(tag, frame, t)
        yield from self.flush()
