"""Blink channels: the eyelid aperture (``server.tracking.lids``) against the eye's open level.

The aperture's open level depends on the actor's eyes, the light and the camera (0.15-0.33 patch
heights on the development clips), so it is learnt per eye while tracking, not calibrated once:
the *open level* ``a0`` follows the aperture up (time constant ``RISE_S``) faster than down
(``FALL_S``), which keeps it in the upper part of the open eye's range (about its 80-90th
percentile); eyes are open most of the time, and a wink of a second lowers it by only ~1 / ``FALL_S``
of the way (eyes kept shut for 10 s read ~0.6, not 1).

    eye_blink_X = clamp((OPEN_RATIO - a / a0) / (OPEN_RATIO - CLOSED_RATIO), 0, 1)

An eye at ``OPEN_RATIO`` of its open level or more reads 0 (the open eye's frame-to-frame spread,
~+-12 % of the level, does not make the lid flutter); at ``CLOSED_RATIO`` or less it reads 1 (a
closed eye keeps 0.25-0.45 of the open aperture: the lash line and skin shadows are less red than
skin too).  Measured on the development clips with MediaPipe FaceMesh's lid gap as the truth
(``docs/tracking.md``, "Eyelids").

No smoothing beyond that: a blink lasts 0.1-0.4 s, and a filter that calmed the open eye's noise
would halve a three-frame blink.  A frame without an aperture (face lost, no corners, no colour)
gives None, and the open level is kept.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

#: the open level's rise and fall time constants (s)
RISE_S = 3.0
FALL_S = 20.0
#: aperture / open level at which the channel starts to rise from 0, and reaches 1
OPEN_RATIO = 0.85
CLOSED_RATIO = 0.35
#: dt bounds (s): a repeated or backwards timestamp still counts as one short frame, a gap as 1 s
_DT_MIN, _DT_MAX = 1e-3, 1.0


def blink_value(aperture: float, open_level: float) -> float:
    """The channel value (0 = open, 1 = closed) of an aperture against an open level."""
    if open_level <= 0.0:
        return 0.0
    r = aperture / open_level
    return min(1.0, max(0.0, (OPEN_RATIO - r) / (OPEN_RATIO - CLOSED_RATIO)))


class BlinkEstimator:
    """Per-eye open levels and blink values (one instance per stream; see the module docstring)."""

    def __init__(self) -> None:
        self.open_level: dict[str, float] = {}
        self._t: dict[str, float] = {}

    def reset(self) -> None:
        self.open_level.clear()
        self._t.clear()

    def update(self, t: float, apertures: Mapping[str, float]) -> dict[str, float | None]:
        """``eye_blink_l`` / ``eye_blink_r`` for one frame taken at ``t`` (seconds)."""
        out: dict[str, float | None] = {"eye_blink_l": None, "eye_blink_r": None}
        for side in ("l", "r"):
            a = apertures.get(side)
            if a is None or not math.isfinite(a) or a < 0.0:
                continue
            level = self.open_level.get(side)
            if level is None:
                level = a
            else:
                last = self._t.get(side, t)
                dt = min(_DT_MAX, max(_DT_MIN, abs(t - last))) if math.isfinite(t) else _DT_MIN
                tau = RISE_S if a > level else FALL_S
                level += (1.0 - math.exp(-dt / tau)) * (a - level)
            self.open_level[side] = level
            if math.isfinite(t):
                self._t[side] = t
            out[f"eye_blink_{side}"] = blink_value(a, level)
        return out
