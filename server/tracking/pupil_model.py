"""Inter-pupil distance (IPD) that follows the face's scale, not the pupil detector's noise.

The IPD is head-fixed: it changes with the face's distance to the camera (scale), a little
with yaw (foreshortening) and vergence, never frame to frame by a few per cent.  The pupil
detectors' errors, however, move the two pupils apart or together by 3-7 % of the IPD over
stretches of ~0.2 s, and every signal divided by the IPD (mouth width, mouth open, brow raise)
inherits them.  So the IPD is modelled as a complementary filter:

* **fast part, the face scale**: frame to frame the IPD is scaled by the relative change of
  the brows' spans along the pupil line (``brow_l_mid``-``brow_r_mid`` and ``brow_l_outer``-
  ``brow_r_outer``, their mean ratio).  A brow raise moves the brows up, not apart, so it does
  not leak into the scale; the inner brows are left out (a frown pulls them together), and
  the mouth is left out (its width is a signal itself);
* **slow part, the detector**: the modelled IPD relaxes to the detected one with time constant
  ``tau_s`` (1 s, several times the detector errors' correlation time), so yaw, vergence and
  any drift of the scale chain are followed.

The pupils' midpoint and direction (gaze, roll) stay the detector's: only the two pupils'
distance along their own line is replaced.  Per frame this is a handful of float operations.

Measured on the four reference clips (``score.py``): r mouth_wide 0.928 -> 0.958 in marker
mode and 0.674 -> 0.706 marker-less, r brow unchanged; r gaze -0.01 (the detectors' per-eye
IPD noise partly matches the reference's per-eye gaze) and r brow on lp_d3 0.556 -> 0.522, so
it is opt-in: ``ProcessingConfig.ipd_tau_s`` (0 = off, the default; 0.5 = this model).
A head-fixed *vertical* pupil model was tried and rejected: neither the face box nor the head
motion fitted to the brow and mouth points is a usable vertical head reference (the box's
vertical error relative to the true pupils is ~0.07 IPD, twice the detector's; the point fit
follows the brow raise and cancels it), so the pupils' vertical position stays the detector's.
Nor would a better head reference (e.g. a tracked nasion or canthus patch) help: with an ideal
one, the reference's own eye corners, "pupil height = corners + the detector's offset from them,
low-passed" gives marker-mode r brow 0.77-0.80 for time constants 0.5-4 s (constant offset:
0.80) against the detector's own 0.824.  The detector's vertical error is slow, so it survives
the low-pass, while the reference pupil does move against the corners on expression time scales
(the reference's own offset low-passed at 0.5 s: 0.855 instead of 0.956).  The vertical
precision has to come from the detector (:func:`server.tracking.pupils.refine_pupil`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

from .result import PointObs

#: brow pairs whose horizontal span tracks the face scale (the inner brows move with a frown)
SCALE_PAIRS: tuple[tuple[str, str], ...] = (("brow_l_mid", "brow_r_mid"), ("brow_l_outer", "brow_r_outer"))
#: a frame-to-frame span ratio outside [1 / MAX_STEP, MAX_STEP] is a detector glitch, not a head move
MAX_STEP = 1.25


def _xy(points: Mapping[str, PointObs], name: str) -> tuple[float, float] | None:
    p = points.get(name)
    if p is None:
        return None
    x, y = float(p.x), float(p.y)
    return (x, y) if math.isfinite(x) and math.isfinite(y) else None


@dataclass(slots=True)
class PupilModel:
    """Per-stream IPD model (see module docstring).  ``update`` returns the adjusted pupils."""

    tau_s: float = 0.5
    _ipd: float | None = None
    _t: float | None = None
    _spans: dict[tuple[str, str], float] = field(default_factory=dict)
    _axis: tuple[float, float] = (1.0, 0.0)  # unit vector along the last pupil line (image)
    frames_scaled: int = 0    # frames whose scale came from the brow spans
    frames_unscaled: int = 0  # frames without a usable span pair (scale 1: the detector alone)

    def reset(self) -> None:
        self._ipd = None
        self._t = None
        self._spans.clear()
        self._axis = (1.0, 0.0)

    def _scale(self, points: Mapping[str, PointObs]) -> float | None:
        """Mean span ratio of the brow pairs seen now and last frame (None if there is none).

        Spans are measured along the pupil line (the last one seen), so a one-sided brow raise,
        which moves one brow up the face, does not change them.
        """
        pl, pr = _xy(points, "pupil_l"), _xy(points, "pupil_r")
        if pl is not None and pr is not None:
            d = math.hypot(pl[0] - pr[0], pl[1] - pr[1])
            if d >= 1.0:
                self._axis = ((pl[0] - pr[0]) / d, (pl[1] - pr[1]) / d)
        ax, ay = self._axis
        ratios: list[float] = []
        spans: dict[tuple[str, str], float] = {}
        for pair in SCALE_PAIRS:
            a, b = _xy(points, pair[0]), _xy(points, pair[1])
            if a is None or b is None:
                continue
            span = abs((a[0] - b[0]) * ax + (a[1] - b[1]) * ay)
            if span < 1.0:
                continue
            spans[pair] = span
            prev = self._spans.get(pair)
            if prev is not None:
                r = span / prev
                if 1.0 / MAX_STEP <= r <= MAX_STEP:
                    ratios.append(r)
        self._spans = spans
        return sum(ratios) / len(ratios) if ratios else None

    def update(self, points: Mapping[str, PointObs], t: float) -> dict[str, PointObs]:
        """The pupils of ``points`` with the modelled IPD (a new dict of all points; input untouched).

        Without both pupils the points pass through (the model keeps its IPD and follows the
        scale while the brows are seen).
        """
        out = dict(points)
        scale = self._scale(points)
        dt = 1.0 / 30.0 if self._t is None else t - self._t
        if not math.isfinite(dt) or dt < 0.0 or dt > 1.0:  # clock jump or a long gap: start over
            self._ipd = None
            dt = 1.0 / 30.0
        self._t = t
        if self._ipd is not None:
            if scale is not None:
                self._ipd *= scale
                self.frames_scaled += 1
            else:
                self.frames_unscaled += 1
        pl, pr = _xy(points, "pupil_l"), _xy(points, "pupil_r")
        if pl is None or pr is None:
            return out
        dx, dy = pl[0] - pr[0], pl[1] - pr[1]
        ipd = math.hypot(dx, dy)
        if ipd < 1.0:
            return out
        if self._ipd is None:
            self._ipd = ipd
            return out
        self._ipd += (1.0 - math.exp(-max(dt, 1e-3) / self.tau_s)) * (ipd - self._ipd)
        k = 0.5 * self._ipd / ipd
        mx, my = 0.5 * (pl[0] + pr[0]), 0.5 * (pl[1] + pr[1])
        ol, orr = points["pupil_l"], points["pupil_r"]
        out["pupil_l"] = PointObs(mx + k * dx, my + k * dy, ol.conf, ol.valid)
        out["pupil_r"] = PointObs(mx - k * dx, my - k * dy, orr.conf, orr.valid)
        return out
