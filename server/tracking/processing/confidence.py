"""Per-point and overall confidence.

Per point (``PointObs.conf``, 0..1): a measured point carries its detector confidence
(clamped to 0..1); a held point carries ``held_conf * last detector conf``, decaying linearly
with its age to 0 at the hold limit (computed in ``fixation.py``).

Overall (:func:`overall_confidence`): 0 without a face; otherwise the mean confidence of the
CORE points (pupils, brow mids, the four outer mouth points), an absent core point counting 0.
Eye corners (modelled, not measured) and the inner lip points (not produced by the
marker-less mouth detector) are optional outputs and do not lower it.
"""

from __future__ import annotations

from server.tracking.result import TrackResult

CORE_POINTS: tuple[str, ...] = ("pupil_l", "pupil_r", "brow_l_mid", "brow_r_mid",
                                "mouth_l", "mouth_r", "mouth_top", "mouth_bottom")


def clamp01(value: float) -> float:
    if value != value:  # NaN
        return 0.0
    return min(1.0, max(0.0, float(value)))


def overall_confidence(result: TrackResult) -> float:
    """One number in 0..1 for the whole frame (see the module docstring)."""
    if result.face is None and not result.points:
        return 0.0
    total = 0.0
    for name in CORE_POINTS:
        p = result.points.get(name)
        if p is not None:
            total += clamp01(p.conf)
    return total / len(CORE_POINTS)
