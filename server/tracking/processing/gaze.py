"""Horizontal eye gaze, per eye, in [-1, 1]; +1 = towards the actor's left (image right, unmirrored).

With both eye corners known the pupil's position between them is used: -1 at the image-left
corner, +1 at the image-right corner (the evaluation's definition); the projection onto the
corner axis is independent of roll.  Without corners the pupil is measured from the centre
of its eye ROI (``rois["eye_l"]`` / ``rois["eye_r"]``) along the face's u axis, in units of a
population half eye width (``EYE_WIDTH_IPD / 2`` IPD), which makes both estimates share a scale.
"""

from __future__ import annotations

from typing import Mapping

from server.tracking.processing.face_frame import FaceFrame
from server.tracking.processing.neutral import EYE_WIDTH_IPD

# corners of each eye ordered image-left -> image-right (unmirrored camera)
_CORNERS = {"l": ("eye_l_inner", "eye_l_outer"), "r": ("eye_r_outer", "eye_r_inner")}
EYE_ROI_NAMES = {"l": "eye_l", "r": "eye_r"}


def gaze_from_corners(pupil: tuple[float, float], c0: tuple[float, float],
                      c1: tuple[float, float]) -> float | None:
    """2 * (projection of pupil - c0 on c0->c1) / |c1 - c0|^2 - 1; None for degenerate corners."""
    ax, ay = c1[0] - c0[0], c1[1] - c0[1]
    n2 = ax * ax + ay * ay
    if n2 < 1e-6:
        return None
    return 2.0 * ((pupil[0] - c0[0]) * ax + (pupil[1] - c0[1]) * ay) / n2 - 1.0


def raw_gaze(side: str, points: Mapping[str, tuple[float, float]],
             rois: Mapping[str, tuple[int, int, int, int]], frame: FaceFrame | None) -> float | None:
    """Un-neutralised gaze of eye ``side`` ("l"/"r") from image-pixel ``points``; None if not computable."""
    pupil = points.get(f"pupil_{side}")
    if pupil is None:
        return None
    c0, c1 = (points.get(n) for n in _CORNERS[side])
    if c0 is not None and c1 is not None:
        g = gaze_from_corners(pupil, c0, c1)
        if g is not None:
            return g
    roi = rois.get(EYE_ROI_NAMES[side])
    if roi is None or frame is None or roi[2] <= 0 or roi[3] <= 0:
        return None
    cx, cy = roi[0] + roi[2] / 2.0, roi[1] + roi[3] / 2.0
    du = ((pupil[0] - cx) * frame.ax + (pupil[1] - cy) * frame.ay) / frame.ipd
    return du / (EYE_WIDTH_IPD / 2.0)
