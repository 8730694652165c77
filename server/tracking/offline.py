"""What offline tracking can do that a live stream cannot: read the start of the input first.

Marker mode's :class:`~server.tracking.markers.pupil_prior.PupilPrior` learns, per stream, how the
pupils relate to the brow markers (inter-pupil distance / brow span, the pupils' heights and places
beside their brows) as running medians over its last ``history`` (300) consistent frames.  Live,
those medians start empty and settle over the first seconds, so the early frames are constrained
with whatever the detector gave then.  Offline, a first pass over the input's first ``history``
frames fills them (:func:`prime_marker_prior`), and the tracking pass starts from the first frame
with that prior (rewound: learnt medians kept, per-frame state reset), going on learning as live.
Both passes run the same detectors on the same frames; what is learnt is the detector's own, from
that input.  The first pass costs at most ``history`` frames of tracking, whatever the input's length.

Frames in, a prior out: no files, no camera (the ``track`` command and the robustness bench feed it).
"""

from __future__ import annotations

from collections.abc import Iterable
from itertools import islice
from typing import Any

import numpy as np

from .config import TrackerConfig
from .markers.pupil_prior import HISTORY, PupilPrior
from .pipeline import Tracker

#: frames the priming pass reads: the prior's window
PRIME_FRAMES = HISTORY


def prime_marker_prior(frames: Iterable[tuple[float, np.ndarray | None]], config: TrackerConfig,
                       profile: Any | None = None) -> PupilPrior | None:
    """A marker pupil prior learnt over the first ``PRIME_FRAMES`` (300) of ``frames`` ((t seconds,
    BGR frame); the rest is not read), rewound for a tracking pass over the same input.

    ``config`` is the tracking pass's (its marker profile spec is used unless ``profile``, a ready
    ``MarkerProfile``, e.g. sampled from the first frame, is given).  The post-processor is left
    out: it does not feed the prior.  None when fewer than the prior's ``min_frames`` frames had
    both pupils and the brow markers (then track in one pass)."""
    cfg = config.model_copy(update={"mode": "markers", "postprocess": False})
    tracker = Tracker(cfg)
    if profile is not None:
        tracker.set_marker_profile(profile)
    prior = PupilPrior()
    tracker.set_marker_prior(prior)
    for t, frame in islice(frames, PRIME_FRAMES):
        tracker.process(frame, t)
    if prior.state() is None:
        return None
    prior.rewind()
    return prior
