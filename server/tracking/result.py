"""The tracking core's output: plain data, no I/O.  Every tracker returns a TrackResult."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: the message of a result whose face nothing observed this frame: its last box is held and no points
#: were measured (``Tracker.detect``; the post-processor holds the last points, marked not valid)
HELD_MESSAGE = "face not seen this frame: last box held, nothing measured"
#: in a marker-mode result's message (``MarkerDetection.problem``): a profile colour that covers much of
#: the face (``markers.blobs.MAX_COVER``) is the face's own; ``track``'s summary looks for it there
WIDESPREAD_TEXT = "it matches the face itself (skin, lips, clothing), not stickers"


@dataclass(slots=True)
class PointObs:
    """One named point in source pixels.

    ``valid`` is True when the detector measured it in this frame; a point held by the
    fixation module (detector dropped out for a few frames) keeps its last position with
    ``valid=False`` and a decaying ``conf``.
    """

    x: float
    y: float
    conf: float = 1.0
    valid: bool = True


@dataclass(slots=True)
class Marker:
    """A raw colour-marker blob (marker mode), numbered; ``name`` is the point it was assigned to."""

    id: int
    x: float
    y: float
    name: str | None = None


@dataclass(slots=True)
class TrackResult:
    """Everything one frame of tracking produced.

    - ``face``: (x, y, w, h) of the tracked face box in source pixels, or None (no face);
    - ``points``: protocol point name -> PointObs (absent = never seen / unknown);
    - ``channels``: protocol channel name -> value (None = not computable this frame);
    - ``state``: one of protocol.names.STATES ("tracking" or "face_lost" from a tracker);
    - ``timings``: stage name -> milliseconds, for benchmarks and the status line;
    - ``eyelids``: the eyelid aperture per eye (``"l"`` / ``"r"``, :mod:`server.tracking.lids`), the
      blink channels' input; absent = not measured this frame;
    - ``turn``: the roll (radians, the pupil line's angle) the detectors' upright frame was turned
      by for a tilted head (0: they ran on the image); ``face`` and ``rois`` are then that frame's
      upright rectangles, placed around their turned-back centres (:mod:`server.tracking.upright`);
    - ``mask`` / ``mask_roi``: marker mode only, the colour-marker tracker's cleaned binary mask
      of the face ROI and that ROI (x, y, w, h) in source pixels (for the preview), else None.
    """

    t: float
    width: int
    height: int
    face: tuple[float, float, float, float] | None = None
    points: dict[str, PointObs] = field(default_factory=dict)
    channels: dict[str, float | None] = field(default_factory=dict)
    markers: list[Marker] = field(default_factory=list)
    state: str = "face_lost"
    mode: str = "markerless"
    timings: dict[str, float] = field(default_factory=dict)
    rois: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)
    message: str = ""
    eyelids: dict[str, float] = field(default_factory=dict)
    turn: float = 0.0
    mask: np.ndarray | None = None
    mask_roi: tuple[int, int, int, int] | None = None

    @property
    def has_face(self) -> bool:
        return self.face is not None
