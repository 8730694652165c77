"""The head's turn (yaw) read from the brows, and the mouth's midline points it moves.

A turned head moves each point of the face in the image by its depth times the turn's sine
(parallax): points in front of the eyes move further than the eyes, towards the turn.  Two
consequences for the marker-less detectors:

* **the cue.**  The brows' inner ends stand in front of the eyes, so with a turn they shift,
  both the same way, against the eye centres.  Their common shift along the eye line,

      cue = mean over the two sides of (inner brow end - eye centre) . u / IPD

  (``u`` the unit vector from the right to the left pupil, the eye centres the head-fixed
  eye model's, ``eyes.py``: low-passed pupils, so a glance does not move them), is 0 on a
  frontal face by symmetry.  On the 27 unseen faces it correlates -0.81 with the
  reference's own turn measure (its eye-width asymmetry), and it reads the turn from the
  brow detector's ends alone, so it needs no new pixel work;
* **the mouth's midline.**  The reference's mouth top and bottom are on the face's midline,
  while the detector puts them half way between the corners' midpoint and the lower lip's
  lowest point (``mouth.py``, step 8).  The midline stands in front of the corners, so with a
  turn it lies off their midpoint, towards the turn: the top (the upper lip stands further
  forward) more than the bottom.  Each is moved along the corners' line by its gain times
  the cue (in IPD).

**The gains** are population depth ratios, a least-squares fit of the reference's along-lip
offset from our point on the cue over all 31 faces we have (the 4 dev clips and the 27
unseen ones, 2.2k frames): ``TOP_GAIN`` 1.27, ``BOTTOM_GAIN`` 0.73; left one face out, the
other 30 give 1.15-1.44 and 0.67-0.87.  Each face scored with the gains fitted without it
(a simulation on the tracks): the unseen faces' mouth NME 0.092 -> 0.081, the dev clips'
0.042 -> 0.039.  The top's gain is 1.7 times the bottom's, as the unseen references' own top
lies 1.65 times as far off the corners' midpoint as their bottom (``docs/unseen.md``).
Measured with this module (twenty-fourth session): dev mouth NME 0.042 -> 0.040 (r
mouth_open 0.971 -> 0.972, r mouth_wide 0.779 -> 0.778), unseen 0.092 -> 0.080; ``--causal``
0.044 -> 0.042 and 0.093 -> 0.081; over the 20 standard robustness rows 0.0439 -> 0.0426 (17
rows better, 2 worse).

**What it cannot tell apart.**  The cue is also each face's own asymmetry (brows against the
eyes, and the eye model's centres against the true ones), which is not a turn: lp_d0, a
frontal actress whose cue stays near -0.04, loses (mouth NME 0.024 -> 0.029; mirrored, 0.040 ->
0.062), lp_d18 is unchanged, while lp_d3 and lp_d12, who turn, gain (0.046 -> 0.044, 0.045 ->
0.039).  A dead band (0.01-0.03 IPD) gave back part of the gain everywhere and saved nothing.

**The filter.**  On video the brows' ends wander by a few hundredths of an IPD from frame to
frame, while the head turns slowly, so the cue is low-passed (``TAU_S``, 0.3 s, by the frames'
timestamps; unfiltered the dev clips' gain was lost, 0.042 -> 0.042).  Measured from the
pupils instead of the eye centres the cue follows every glance (r -0.99 with the gaze on
lp_d0) and the dev mouth got worse (0.042 -> 0.049; low-passed, 0.044).  A frame without the cue's points keeps
the last value for ``HOLD_S`` (the top and bottom do not jump back to the unmoved rule for one
missed brow), then the cue is forgotten.  The cue is bounded to ``MAX_CUE`` (a wrong brow pick
must not move the mouth far: the 31 faces' largest is 0.156, with heads turned past 40 deg).

Brows are not moved by it: the same fit for the brow ends (inner ends with the cue, outer ones
against it) took the unseen brows 0.103 -> 0.096 but cost the dev clips lp_d0 and lp_d18
(0.044 -> 0.050, 0.053 -> 0.056): the cue is made of the inner ends' own errors too.  With the
mouth's own turn cue added (the detector's top off the corners' midpoint, independent of the
brows; fitted on both, scored face by face with the gains of the other 30 faces) the brows
went 0.103 -> 0.099 on the unseen faces and 0.060 -> 0.059 on the dev clips (lp_d0 0.044 ->
0.048 again); the mouth cue alone, 0.101 and 0.059.  Not worth four more fitted gains.

Marker-less only (markers are where the stickers are).  A handful of float operations a frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass

from .result import PointObs

#: the mouth top / bottom move along the corners' line by these times the cue (IPD)
TOP_GAIN = 1.27
BOTTOM_GAIN = 0.73
#: the cue's low-pass time constant (s)
TAU_S = 0.3
#: a missing cue keeps its last value this long (s)
HOLD_S = 0.5
#: the cue's bound (IPD)
MAX_CUE = 0.15

_CUE_POINTS = ("pupil_l", "pupil_r", "brow_l_inner", "brow_r_inner",
               "eye_l_inner", "eye_l_outer", "eye_r_inner", "eye_r_outer")


def turn_cue(points: Mapping[str, PointObs]) -> float | None:
    """The frame's raw cue (IPD, see the module docstring), or None without its points."""
    p = [points.get(n) for n in _CUE_POINTS]
    if any(q is None for q in p):
        return None
    pl, pr, bl, br, eli, elo, eri, ero = p  # type: ignore[misc]
    ux, uy = pl.x - pr.x, pl.y - pr.y
    ipd = math.hypot(ux, uy)
    if not ipd > 1e-6:
        return None
    ux, uy = ux / ipd, uy / ipd
    cl = (0.5 * (eli.x + elo.x), 0.5 * (eli.y + elo.y))
    cr = (0.5 * (eri.x + ero.x), 0.5 * (eri.y + ero.y))
    s = ((bl.x - cl[0]) * ux + (bl.y - cl[1]) * uy) + ((br.x - cr[0]) * ux + (br.y - cr[1]) * uy)
    cue = 0.5 * s / ipd
    return cue if math.isfinite(cue) else None


@dataclass(slots=True)
class YawParallax:
    """Per-stream: the low-passed cue, and the mouth top / bottom moved by it (``apply``)."""

    tau_s: float = TAU_S
    top_gain: float = TOP_GAIN
    bottom_gain: float = BOTTOM_GAIN
    _cue: float | None = None
    _seen: float | None = None  # when the cue was last measured (s)

    def reset(self) -> None:
        self._cue = self._seen = None

    @property
    def cue(self) -> float | None:
        """The current low-passed cue (IPD), None when there is none."""
        return self._cue

    def update(self, points: Mapping[str, PointObs], t: float) -> float | None:
        """Feed one frame's points (at time ``t``, s); returns the low-passed cue or None."""
        raw = turn_cue(points)
        seen = self._seen
        if raw is None:
            if seen is not None and not (0.0 <= t - seen <= HOLD_S):
                self._cue = self._seen = None
            return self._cue
        raw = max(-MAX_CUE, min(MAX_CUE, raw))
        if self._cue is None or seen is None or t < seen:
            self._cue = raw  # the first cue, or time went back (a new source): start afresh
        elif t > seen:
            # the time since the last measured cue: after a held gap the filter catches up
            a = 1.0 - math.exp(-(t - seen) / self.tau_s) if self.tau_s > 0 else 1.0
            self._cue += a * (raw - self._cue)
        self._seen = t
        return self._cue

    def apply(self, points: MutableMapping[str, PointObs], t: float) -> float | None:
        """:meth:`update`, then move ``mouth_top`` / ``mouth_bottom`` (when there, with both
        corners) along the corners' line; returns the cue used (None: nothing moved)."""
        cue = self.update(points, t)
        ml, mr, pl, pr = (points.get(n) for n in ("mouth_l", "mouth_r", "pupil_l", "pupil_r"))
        if cue is None or ml is None or mr is None or pl is None or pr is None:
            return None
        dx, dy = ml.x - mr.x, ml.y - mr.y
        width = math.hypot(dx, dy)
        ipd = math.hypot(pl.x - pr.x, pl.y - pr.y)
        if not (width > 1e-6 and ipd > 1e-6):
            return None
        for name, gain in (("mouth_top", self.top_gain), ("mouth_bottom", self.bottom_gain)):
            p = points.get(name)
            if p is not None:
                d = gain * cue * ipd / width
                points[name] = PointObs(p.x + d * dx, p.y + d * dy, p.conf, p.valid)
        return cue
