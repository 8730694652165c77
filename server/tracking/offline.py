"""What offline tracking can do that a live stream cannot: look at the start of the input first.

Marker mode's :class:`~server.tracking.markers.pupil_prior.PupilPrior` learns, per stream, how the
pupils relate to the brow markers (inter-pupil distance / brow span, the pupils' heights and places
beside their brows) as running medians over its last ``history`` (300) consistent frames.  Live,
those medians start empty and settle over the first seconds, so the early frames are constrained
with whatever the detector gave then.  Offline, the prior is first primed on the input's first
``PRIME_FRAMES`` frames, rewound (learnt medians kept, per-frame state reset), and the whole input
is then tracked with it from its first frame, learning on as live.  What is learnt is the detector's
own, from that input.

Each frame is detected once (:class:`PrimedMarkerRun`): the first frames' detections
(:meth:`Tracker.detect`, which never depends on what :meth:`Tracker.finish` does) are kept, the
prior learns on them, then they are finished with the primed prior and the rest of the input is
tracked as usual.  So priming costs the prior and the post-processing of at most 300 frames twice
(well under a millisecond a frame), not a second detection pass.

Frames in, results out: no files, no camera (the ``track`` command and the robustness bench feed it).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from .config import TrackerConfig
from .markers.pupil_prior import HISTORY, PupilPrior
from .pipeline import FrameDetection, Tracker
from .result import TrackResult

log = logging.getLogger(__name__)

#: frames the prior is primed on: its window
PRIME_FRAMES = HISTORY


class PrimedMarkerRun:
    """Marker-mode tracking of one input with the pupil prior primed on its first frames.

    Construction reads and detects the first ``PRIME_FRAMES`` of ``frames`` ((t seconds, BGR frame
    or None)) and primes the prior on them (``on_frame(n)`` after each, for a progress bar);
    iterating yields ``(frame, readable, result)`` for every frame of the input, in order:
    ``frame`` is None for those first frames (they are not kept; ``readable`` says whether the
    input had one), the input's frame after them.  ``config`` is the tracking config (its marker
    profile spec is used unless ``profile``, a ready ``MarkerProfile``, is given).  ``primed`` is
    False when fewer than the prior's ``min_frames`` frames had both pupils and the brow markers:
    the run is then exactly a one-pass (live) one."""

    def __init__(self, frames: Iterable[tuple[float, np.ndarray | None]], config: TrackerConfig,
                 profile: Any | None = None, on_frame: Callable[[int], None] | None = None) -> None:
        self._frames = iter(frames)
        self.tracker = Tracker(config.model_copy(update={"mode": "markers"}))
        if profile is not None:
            self.tracker.set_marker_profile(profile)
        self.prior = PupilPrior()
        self._head: list[tuple[FrameDetection, bool]] = []
        for n, (t, frame) in enumerate(self._frames, start=1):
            d = self.tracker.detect(frame, t)
            if d.markers is not None and d.pupils:
                self.prior.update(d.pupils, d.markers.points)  # what finish() would have learnt
            self._head.append((d, frame is not None))
            if on_frame is not None:
                on_frame(n)
            if n >= PRIME_FRAMES:
                break
        #: frames read and detected by the constructor (finished when iterating)
        self.head_frames = len(self._head)
        self.primed = self.prior.state() is not None
        if self.primed:
            self.prior.rewind()
        else:
            self.prior = PupilPrior()  # too little to learn from: track as live
        self.tracker.set_marker_prior(self.prior)

    def __iter__(self) -> Iterator[tuple[np.ndarray | None, bool, TrackResult]]:
        head, self._head = self._head, []
        for d, readable in head:
            yield None, readable, self.tracker.finish(d)
        for t, frame in self._frames:
            yield frame, frame is not None, self.tracker.process(frame, t)


def prime_marker_prior(frames: Iterable[tuple[float, np.ndarray | None]], config: TrackerConfig,
                       profile: Any | None = None) -> PupilPrior | None:
    """A marker pupil prior primed on the first ``PRIME_FRAMES`` of ``frames`` (the rest is not
    read) and rewound, for a tracker of the same input (``Tracker.set_marker_prior``); None when
    too few frames had both pupils and the brow markers."""
    run = PrimedMarkerRun(frames, config.model_copy(update={"postprocess": False}), profile)
    return run.prior if run.primed else None
