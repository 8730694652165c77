"""What offline tracking can do that a live stream cannot: look at the whole input first.

Marker mode's :class:`~server.tracking.markers.pupil_prior.PupilPrior` learns, per stream, how the
pupils relate to the brow markers (inter-pupil distance / brow span, the pupils' heights and places
beside their brows) as running medians.  Live, those medians start empty and settle over the first
seconds, so the early frames are constrained with whatever the detector gave then.  Offline, a first
pass over the whole input learns them from every frame (:func:`learn_marker_prior`), and the
tracking pass uses them, fixed, from its first frame (``PupilPrior.fix``).  Both passes run the
same detectors on the same frames; the learnt state is the detector's own, from that input.

Frames in, a state out: no files, no camera (the ``track`` command feeds it).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from .config import TrackerConfig
from .markers.pupil_prior import PriorState, PupilPrior
from .pipeline import Tracker


def learn_marker_prior(frames: Iterable[tuple[float, np.ndarray | None]], config: TrackerConfig,
                       profile: Any | None = None) -> PriorState | None:
    """The marker pupil prior's medians over every frame of ``frames`` ((t seconds, BGR frame)).

    ``config`` is the tracking pass's (its marker profile spec is used unless ``profile``, a ready
    ``MarkerProfile``, e.g. sampled from the first frame, is given).  The post-processor is left
    out: it does not feed the prior.  None when fewer than the prior's ``min_frames`` frames had
    both pupils and the brow markers (then track in one pass)."""
    cfg = config.model_copy(update={"mode": "markers", "postprocess": False})
    tracker = Tracker(cfg)
    if profile is not None:
        tracker.set_marker_profile(profile)
    tracker.set_marker_prior(PupilPrior(history=None))
    for t, frame in frames:
        tracker.process(frame, t)
    return tracker.marker_prior.state()
