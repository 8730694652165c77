"""Closed eyes in the channels: where a closing eye's pupil is, and where a winking eye looks.

A closing lid hides the pupil, and the pupil detector then finds the lash line.  On lp_d18 a blink
moved the detected pupil down by about 0.05 IPD, and on the synthetic actor (whose lash line lies
above the pupil) up by 0.06.  The channels read that as:

- a brow raise of about +0.4 (lp_d18) or a drop of about 0.75 (the synthetic actor), since the
  brow height is measured above the pupil;
- a winking eye that looks anywhere (the "lazy eye when winking" users report on peer trackers).

The *points* stay what the detectors measured: the evaluation's reference, a landmark model,
moves its pupils with the lids the same way.  The brow heights and gaze of a closing eye are
measured from an *effective pupil* instead (the face frame, so roll, scale and the mouth
channels, stays the detected pupils'):

    p_eff = p + w * (anchor - p),   w = min(1, eye_blink_X / FULL_AT) * fade

- ``anchor``: the pupil's average over the frames where that eye reads fully open (``eye_blink_X``
  = 0; time constant ``OFFSET_TAU_S``), as it was ``DELAY_S`` earlier, carried by the head's
  motion since (the post-processor's point-fitted similarity, ``motion.py``);
- ``fade``: 1 for ``HOLD_S`` of closure, then down to 0 over ``FADE_S``: a longer closure is more
  likely a squint or a false closure than a shut eye;
- once the head's motion has carried the anchor more than ``CARRY_MAX`` face widths since the eye
  last read open, the detected pupil is kept (a fast head's motion estimate is rough, and it comes
  with false closures in warm light: lp_d12).

A winking eye's gaze follows the open eye, since eyes move together:

    gaze_X += w_X * (1 - w_other) * (gaze_other - gaze_X)

With both eyes shut, each keeps the gaze of its effective pupil, the one from before the blink.
Before an eye was seen open nothing changes.  Pure and I/O-free: one instance per stream.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Mapping

import numpy as np

#: time constant (s) of the open eye's pupil average: a few frames, which calms the
#: pupil's frame-to-frame noise but keeps up with a look up or down before the blink
OFFSET_TAU_S = 0.2
#: the anchor is that average as it was this long (s) before the frame: the lid starts to pull
#: the detected pupil down a frame or two before the eyelid aperture reads a closure, and after
#: a blink the smoothed pupil is still coming back up when the lid already reads open
DELAY_S = 0.1
#: a closure longer than a blink (0.1-0.4 s) is more likely a squint or a false closure (warm
#: light on a dark iris) than a shut eye: after HOLD_S the effective pupil fades back to the
#: detected one over FADE_S (s)
HOLD_S, FADE_S = 0.4, 0.4
#: the head moving more than this (face widths) during a closure makes its anchor a guess (a
#: fast head's motion estimate is rough): the detected pupil is kept.  A blink on a moving head
#: (0.5 face widths a second over 0.3 s) stays within it; the false closures of fast head moves
#: in warm light (lp_d12: 0.1-0.4 face widths a frame) do not
CARRY_MAX = 0.15
#: the blink value from which the anchor replaces the detected pupil whole (below it, in
#: proportion): a lid half way down already pulls the detected pupil onto the lash line
FULL_AT = 0.5
#: dt bounds (s) for that average (a repeated timestamp counts as a short frame, a gap as a reset)
_DT_MIN, _DT_MAX = 1e-3, 1.0

Pixel = tuple[float, float]


class ClosedEyes:
    """Effective pupils for the channels of closing eyes (see the module docstring)."""

    def __init__(self, tau_s: float = OFFSET_TAU_S) -> None:
        self.tau_s = float(tau_s)
        #: per eye: the open pupil's running average (image pixels, carried by the head's motion)
        #: with its time, newest last; the oldest is the newest one at least DELAY_S old (the anchor)
        self._open: dict[str, deque[tuple[float, float, float]]] = {"l": deque(), "r": deque()}
        #: per eye: the time its current closure began (None: open)
        self._since: dict[str, float | None] = {"l": None, "r": None}
        #: per eye: how far (face widths) the head's motion has carried the anchor since the eye
        #: last read open
        self._carried: dict[str, float] = {"l": 0.0, "r": 0.0}

    def reset(self) -> None:
        for q in self._open.values():
            q.clear()
        self._since = {"l": None, "r": None}
        self._carried = {"l": 0.0, "r": 0.0}

    def anchor(self, side: str) -> Pixel | None:
        """Where eye ``side``'s pupil is taken to be while it is shut (None: not learnt yet)."""
        q = self._open[side]
        return (q[0][1], q[0][2]) if q else None

    def pupils(self, pix: Mapping[str, Pixel], closure: Mapping[str, float | None], t: float,
               motion: np.ndarray | None = None, face_w: float = 0.0) -> dict[str, Pixel] | None:
        """The effective pupils of the eyes that are closing, or None when no pupil changes.

        ``pix`` holds the frame's points (image pixels), ``closure`` ``{"l": eye_blink_l, "r":
        eye_blink_r}`` (None: not measured, taken as open for this frame but not learnt from),
        ``t`` the frame time (s), ``motion`` the head's 2x3 similarity since the last call
        (``server/tracking/processing/motion.py``; None: still), ``face_w`` the face width in
        pixels (the unit of CARRY_MAX; 0: unknown, no limit).
        """
        if not math.isfinite(t):
            return None
        out: dict[str, Pixel] | None = None
        for side in ("l", "r"):
            q = self._open[side]
            if q and (abs(t - q[-1][0]) > _DT_MAX or t < q[-1][0]):
                q.clear()  # a gap or a restart: the head may be anywhere
            if q and motion is not None:
                m = motion
                for k, (tk, x, y) in enumerate(q):
                    q[k] = (tk, m[0, 0] * x + m[0, 1] * y + m[0, 2], m[1, 0] * x + m[1, 1] * y + m[1, 2])
                    if k == 0 and face_w > 0.0:
                        self._carried[side] += math.hypot(q[0][1] - x, q[0][2] - y) / face_w
            p = pix.get("pupil_" + side)
            w = closure.get(side)
            if p is None or w is None or not math.isfinite(w):
                continue
            if w <= 0.0:
                self._since[side] = None
                self._carried[side] = 0.0
                self._learn(q, p, t)
                continue
            since = self._since[side]
            if since is None:
                self._since[side] = since = t
            fade = 1.0 - (t - since - HOLD_S) / FADE_S
            if not q or fade <= 0.0 or self._carried[side] > CARRY_MAX:
                continue
            w = min(1.0, w / FULL_AT) * min(1.0, fade)
            _, ax, ay = q[0]
            if out is None:
                out = {}
            out["pupil_" + side] = (p[0] + w * (ax - p[0]), p[1] + w * (ay - p[1]))
        return out

    def _learn(self, q: deque[tuple[float, float, float]], p: Pixel, t: float) -> None:
        if q:
            t1, x, y = q[-1]
            a = 1.0 - math.exp(-max(_DT_MIN, t - t1) / self.tau_s)
            q.append((t, x + a * (p[0] - x), y + a * (p[1] - y)))
        else:
            q.append((t, float(p[0]), float(p[1])))
        # keep the newest entry at least DELAY_S old as the oldest one: that is the anchor
        while len(q) > 1 and q[1][0] <= t - DELAY_S:
            q.popleft()


def conjugate_gaze(channels: dict[str, float | None], closure: Mapping[str, float | None]) -> None:
    """A winking eye's gaze follows the open one (in place on ``channels``; see the module docstring)."""
    gl, gr = channels.get("gaze_x_l"), channels.get("gaze_x_r")
    if gl is None or gr is None:
        return
    wl, wr = closure.get("l"), closure.get("r")
    wl = 0.0 if wl is None or not math.isfinite(wl) else min(1.0, max(0.0, wl))
    wr = 0.0 if wr is None or not math.isfinite(wr) else min(1.0, max(0.0, wr))
    if wl == 0.0 and wr == 0.0:
        return
    nl = gl + wl * (1.0 - wr) * (gr - gl)
    nr = gr + wr * (1.0 - wl) * (gl - gr)
    channels["gaze_x_l"], channels["gaze_x_r"] = nl, nr
    channels["gaze_x"] = 0.5 * (nl + nr)
