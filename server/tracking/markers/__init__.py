"""Colour-marker mode (the paper's section 3.3.5): coloured stickers on brows and mouth.

Public API::

    profile = load_profile("blue")                 # or a .toml/.json profile file
    profile = profile_from_sample(frame, x, y)     # thresholds from a clicked sticker pixel
    tracker = MarkerTracker(profile)
    det = tracker.detect(frame_bgr, face_box, rois, pupils)   # -> MarkerDetection
"""

from server.tracking.markers.layout import Layout, LayoutError, MARKER_POINTS, resolve_layout
from server.tracking.markers.profile import (
    PRESETS,
    MarkerColor,
    MarkerProfile,
    ProfileError,
    load_profile,
    profile_from_sample,
)
from server.tracking.markers.tracker import MarkerDetection, MarkerTracker

__all__ = [
    "Layout", "LayoutError", "MARKER_POINTS", "resolve_layout",
    "PRESETS", "MarkerColor", "MarkerProfile", "ProfileError", "load_profile", "profile_from_sample",
    "MarkerDetection", "MarkerTracker",
]
