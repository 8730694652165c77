"""Eye corners anchored to the head, not to the iris (issue 3: gaze needs them independent).

Gaze is the pupil's position between its two eye corners, so corners that move with the
pupil (as the old "dark blob through the pupil" did) give a gaze of ~0 whatever the eye
does.  The eye corners are head-fixed: they only move with the head.  This module keeps,
per eye, a *long-term eye centre* in the face frame and places the corners around it:

* face frame: origin = the face box centre, unit = the box width, rotated by the current
  roll (the pupil line's angle: conjugate horizontal gaze moves both pupils alike, so the
  line's direction does not depend on gaze);
* the eye centre is the low-passed pupil position in that frame (time constant
  ``tau_s`` 4 s, much slower than saccades, ~0.05-0.3 s, and than a look held aside for a
  few seconds; the eyes look around their centre on average).  The first frames use the
  running mean, so it settles quickly; a single update moves at most ``max_step_ipd`` (a
  lash or brow mis-detection does not drag the centre).  The time constant is a trade-off:
  a look aside decays from the gaze as exp(-t / tau_s) (after 3 s, 47 % of it is left at
  4 s, 22 % at the former 2 s), and a head turn held for a while (its parallax moves the
  eyes in the box frame) reads as gaze for about as long.  Measured 2 -> 4 s (twenty-seventh
  session, offline): r gaze 0.798 -> 0.809 on the dev clips (mean over the 5 box positions
  of ``bench/bench_box_offsets.py``; 6-12 s give 0.811, 1 s 0.767), over the 28 robustness
  rows 0.7785 -> 0.7892 marker-less and 0.7641 -> 0.7741 with markers (28 of 28 better in
  both), live (``--causal``) 0.782 -> 0.790; the brows, pupils and roll unchanged, NME mouth
  +0.0001 (the head-turn cue of ``yaw.py`` reads the brows against these centres);
* the corners lie at +-``EYE_WIDTH_IPD / 2`` along the pupil line from that centre
  (palpebral fissure ~30 mm, IPD ~63 mm: 0.44-0.48 IPD), the corner line ``CORNER_DROP_IPD``
  below the pupil line (the canthi sit slightly below the resting pupil), tilted by the
  average positive canthal tilt (outer corner higher than the inner one).

When a pupil is missing the last centre is kept (never recentred on a current pupil).
Everything is a handful of float operations per frame (no pixels touched).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .result import PointObs

#: palpebral fissure length / inter-pupil distance (~28-31 mm / ~63 mm)
EYE_WIDTH_IPD = 0.44
#: the corner line lies this far below the pupils (IPD), the canthi's mean level
CORNER_DROP_IPD = 0.025
#: positive canthal tilt (outer canthus higher), degrees; adult mean ~4-6 deg
CANTHAL_TILT_DEG = 5.0
#: corner confidence: a model estimate, not a measurement
CORNER_CONF = 0.5


@dataclass(slots=True)
class _EyeState:
    u: float = 0.0       # centre in the roll-compensated face frame (box widths)
    v: float = 0.0
    n: int = 0           # updates so far (running mean until n / dt reaches tau)


@dataclass(slots=True)
class EyeCornerModel:
    """Head-fixed eye corners from the long-term (low-passed) pupil position."""

    tau_s: float = 4.0
    max_step_ipd: float = 0.05
    _eyes: dict[str, _EyeState] = field(default_factory=dict)
    _roll: float = 0.0
    _ipd_w: float = 0.0   # long-term IPD in box widths
    _t: float | None = None

    def reset(self) -> None:
        self._eyes.clear()
        self._roll = 0.0
        self._ipd_w = 0.0
        self._t = None

    def update(self, box: tuple[float, float, float, float],
               pupils: dict[str, PointObs], t: float) -> dict[str, PointObs]:
        """Corners ``eye_{l,r}_{inner,outer}`` for this frame (empty until an eye was seen).

        ``box`` is the face box (x, y, w, h), ``pupils`` holds ``pupil_l`` / ``pupil_r``
        when detected, ``t`` is the frame time in seconds.
        """
        bx, by, bw, bh = box
        if bw <= 1:
            return {}
        cx, cy = bx + 0.5 * bw, by + 0.5 * bh
        dt = 1.0 / 30.0 if self._t is None else min(1.0, max(1e-3, t - self._t))
        self._t = t
        pl, pr = pupils.get("pupil_l"), pupils.get("pupil_r")
        if pl is not None and pr is not None:
            dx, dy = pl.x - pr.x, pl.y - pr.y
            d = math.hypot(dx, dy)
            if d > 0.1 * bw:
                self._roll = math.atan2(dy, dx)
                ipd_w = d / bw
                a_ipd = 1.0 - math.exp(-dt / self.tau_s)
                self._ipd_w = ipd_w if self._ipd_w <= 0 else self._ipd_w + a_ipd * (ipd_w - self._ipd_w)
        ca, sa = math.cos(self._roll), math.sin(self._roll)
        ipd_w = self._ipd_w if self._ipd_w > 0 else 0.29  # population IPD / Haar box width
        alpha = 1.0 - math.exp(-dt / self.tau_s)
        step = self.max_step_ipd * ipd_w
        for side, p in (("l", pl), ("r", pr)):
            if p is None:
                continue
            # pupil in the roll-compensated face frame (box widths)
            qx, qy = (p.x - cx) / bw, (p.y - cy) / bw
            u, v = ca * qx + sa * qy, -sa * qx + ca * qy
            st = self._eyes.get(side)
            if st is None:
                self._eyes[side] = _EyeState(u, v, 1)
                continue
            st.n += 1
            a = max(alpha, 1.0 / st.n)
            du, dv = a * (u - st.u), a * (v - st.v)
            m = math.hypot(du, dv)
            if st.n > 3 and m > step:  # robust: one update moves the centre at most `step`
                du, dv = du * step / m, dv * step / m
            st.u += du
            st.v += dv
        out: dict[str, PointObs] = {}
        half = 0.5 * EYE_WIDTH_IPD * ipd_w
        drop = CORNER_DROP_IPD * ipd_w
        tilt = math.tan(math.radians(CANTHAL_TILT_DEG)) * half
        for side, st in self._eyes.items():
            # actor's left eye (image right): outer corner at +u; right eye: outer at -u
            sgn = 1.0 if side == "l" else -1.0
            for name, du in (("outer", sgn * half), ("inner", -sgn * half)):
                dv = drop + (-tilt if name == "outer" else tilt)
                u, v = st.u + du, st.v + dv
                x = cx + bw * (ca * u - sa * v)
                y = cy + bw * (sa * u + ca * v)
                out[f"eye_{side}_{name}"] = PointObs(x, y, CORNER_CONF)
        return out
