"""Marker colour measurement: HSV of the face ROI above the frame's lifted black level.

Shared by the detection (:mod:`server.tracking.markers.blobs`) and the calibration from a
sample (:func:`server.tracking.markers.profile.profile_from_sample`), so a profile's thresholds
are set and applied on the same HSV.
"""

from __future__ import annotations

import cv2
import numpy as np


#: a black level up to this is a normal camera's (full-range black ~0-10, limited-range video 16;
#: the presets were read off clips whose black sits at 0-18): only a lift beyond it (flare, low
#: contrast) is taken off before the HSV thresholds
NOMINAL_BLACK = 16


def lifted_black(black: int) -> int:
    """The part of a frame's black level (:func:`server.tracking.frames.black_level`) above
    ``NOMINAL_BLACK``: what :func:`roi_hsv` takes off."""
    return max(0, int(black) - NOMINAL_BLACK)


def roi_hsv(roi_bgr: np.ndarray, black: int = 0) -> np.ndarray:
    """HSV of ``roi_bgr`` measured above the frame's lifted black level (:func:`lifted_black` of
    ``black``).  A lifted black (low contrast, flare) adds the same offset to every channel,
    which lowers every colour's saturation, (max - min) / max, but not the saturation of the
    colour minus the offset: halving the contrast about mid-grey halves a sticker's saturation
    and loses it to the preset's bounds, but leaves it alone above the black.  Thresholds
    (presets and samples) are set and applied on this HSV; on a normal frame it is plain
    ``cv2.cvtColor``."""
    lift = lifted_black(black)
    if lift > 0:
        roi_bgr = cv2.subtract(roi_bgr, (lift, lift, lift, 0))
    return cv2.cvtColor(roi_bgr, cv2.COLOR_BGR2HSV)
