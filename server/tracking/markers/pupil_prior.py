"""Pupils constrained by the brow markers' head frame (marker mode only).

The brow markers are sub-pixel ellipse centres (noise ~0.003 IPD), ten times steadier than the
pupil detector.  Two relations between the pupils and the brow markers hold for a face, whatever
the expression, and are learnt per stream (running medians, so no population constant):

1. **Separation**: the inter-pupil distance is a fixed multiple ``k`` of the brow span (the mean
   left-right vector of the mid and outer brow pairs; a brow raise moves them up, not apart, and
   a frown moves only the inner pair, which is left out).  Reference clips: IPD / span varies by
   1-4 % over a clip (yaw), the detector's IPD by ~5 % with slow, episodic errors.  The measured
   separation is pulled to ``k`` x span (inverse-variance weight, ``separation_weight``), about
   the measured midpoint along the measured line.
2. **Two-eye consistency**: each pupil's height above its own brow (in the brow frame, so head
   roll cancels) changes with brow raise and vertical gaze, but the *difference* between the two
   eyes' heights barely does (both brows raise together; the eyes look together).  When that
   difference leaves its running median by more than ``gate`` IPD (the detector put one pupil on a
   lid or lash line), one eye is the outlier: it is put at the learnt distance and angle from the
   other eye.  Which one: each eye's height departs from its running median by the common brow
   motion c (both brows move together) plus its own error; one hypothesis ("the left eye is
   wrong") implies c = the right eye's departure, the other c = the left eye's.  The brows move
   smoothly while a detector error jumps, so the hypothesis whose c is nearer the last consistent
   frame's common departure wins.  (The departures alone, i.e. c = 0, are misled whenever the
   brows move: a squint lowers both brows, so the *correct* eye's height changes by the brow
   motion while the wrong eye's error, a pupil slid onto the lower lid, partly cancels it.)

3. **Place**: a pupil lies beside its own brow; across the face it moves only with gaze (about
   0.15 IPD).  A pupil more than ``gate_across`` from its running place is off the eye: it is
   rebuilt from the other eye, or, when both are off, both are dropped (reported missing).  Both
   are dropped too when the pair as a whole is off its place by more than ``gate_conj`` *and*
   its separation is off by more than ``gate_sep``: a gaze moves both eyes alike (it keeps the
   separation), a lagging face box in a fast head move puts both detections on whatever dark
   spot the ROIs hold, at unrelated places.

**Primed offline** (``python -m server track --mode markers``): the running medians start empty,
so a live stream's first seconds are constrained with whatever the detector gave then (on lp_d3
its first 70 frames' pupils are ~10 % too wide, and the median ratio drifts from 0.78 to 0.69
over three seconds, drifting r mouth_wide with it).  A file can be read twice: a first pass over
its first ``history`` frames fills the medians, :meth:`PupilPrior.rewind` then keeps them and
forgets the per-frame state, and the tracking pass starts from the first frame with a full window
(and goes on learning as live).  The medians are the detector's own, from the same input: nothing
from a reference.

Only the relative geometry is constrained: the midpoint (gaze, brow raise against the pupils)
stays the detector's.  No pupil is invented: a missing pupil stays missing, and without the brow
markers the pupils pass through unchanged.
"""

from __future__ import annotations

import math
from collections import deque
from bisect import bisect_left, insort
from dataclasses import dataclass

import numpy as np

from server.tracking.result import PointObs
from server.tracking.upright import wrap_angle

#: brow pairs (actor's left, actor's right) whose span is expression-stable (not the inner pair)
SPAN_PAIRS = (("brow_l_mid", "brow_r_mid"), ("brow_l_outer", "brow_r_outer"))
BROW_L_NAMES = ("brow_l_inner", "brow_l_mid", "brow_l_outer")
BROW_R_NAMES = ("brow_r_inner", "brow_r_mid", "brow_r_outer")
#: frames of the running medians (10 s at 30 fps): follows yaw, outlasts a detector's error episode
HISTORY = 300
#: the medians are learnt again when at least RELEARN_SHARE of the last RELEARN_FRAMES checked
#: frames (1 s at 30 fps) were outliers: the dev marker clips' worst second has 15-19 (lp_d3's
#: shadowed eye looking down, one run of 15), a prior learnt on a wrong eye all but the odd one
RELEARN_FRAMES = 30
RELEARN_SHARE = 0.8


@dataclass(frozen=True)
class PriorState:
    """What a :class:`PupilPrior` has learnt: the medians of its relations, and over how many frames.

    ``ratio``: IPD / brow span; ``angle``: pupil line minus brow line (rad); ``dh``: left minus right
    pupil height (spans); ``hl`` / ``hr``: each pupil's height above its brows; ``ul`` / ``ur``: each
    pupil's across-offset from its brows (spans)."""

    ratio: float
    angle: float
    dh: float
    hl: float
    hr: float
    ul: float
    ur: float
    frames: int


class PupilPrior:
    """Per-stream pupil constraint from the brow-marker frame (see module docstring).

    ``history``: frames of the running medians (300 = 10 s at 30 fps: follows yaw, outlasts a
    detector's error episode); ``min_frames``: medians needed before constraining; ``gate``:
    allowed change of the two eyes' height difference, in IPD: 4 sigma of its normal spread
    (reference clips: the true difference varies by 0.01-0.02 IPD; the detector adds ~0.014
    frame to frame), while a pupil on a lid or lash line is off by 0.1-0.2 IPD.  ``gate_across``:
    allowed across-the-face offset of a pupil from its running place beside its own brow, in IPD
    (twice the horizontal gaze range of ~0.15 IPD; an ROI beside the eye is off by 0.5-1 IPD).
    ``gate_conj``: allowed common across-offset of the two pupils from their running places, in
    IPD, when their separation is off by more than ``gate_sep`` IPD as well: the eye's largest
    rotation (~45 deg x 12 mm eyeball radius = 8.5 mm ~ 0.135 IPD) plus yaw parallax gives
    < 0.2 (largest on the reference clips: 0.175); vergence and yaw change the separation by a
    few per cent (reference clips: IPD / brow span varies by 1-4 %), so 0.1 is twice that.
    ``separation_weight``: weight of the brow-span separation against the measured one, by
    inverse variance: the detector's IPD scatters by ~5 %, the ratio's true change (yaw) by
    ~2.5 % (1-4 % on the reference clips), so 5^2 / (5^2 + 2.5^2) = 0.8.
    """

    def __init__(self, history: int = HISTORY, min_frames: int = 15, gate: float = 0.08,
                 gate_across: float = 0.3, separation_weight: float = 0.8, gate_conj: float = 0.2,
                 gate_sep: float = 0.1, relearn_frames: int = RELEARN_FRAMES) -> None:
        if (history < 1 or min_frames < 1 or gate <= 0 or gate_across <= 0 or gate_conj <= 0 or gate_sep <= 0
                or not 0 <= separation_weight <= 1 or relearn_frames < 1):
            raise ValueError("history, min_frames and relearn_frames must be >= 1, gates > 0, "
                             "separation_weight in [0, 1]")
        self.relearn_frames = relearn_frames
        self.history, self.min_frames, self.gate, self.gate_across = history, min_frames, gate, gate_across
        self.gate_conj, self.gate_sep = gate_conj, gate_sep
        self.separation_weight = separation_weight
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new stream)."""
        self._forget()
        self.relearned = 0    # times the medians were dropped and learnt again (_outlier)
        self.rewind()

    def _forget(self) -> None:
        """Drop the medians: the next ``min_frames`` consistent frames are learnt again."""
        n = self.history
        self._ratio = _RunningMedian(n)   # IPD / brow span
        self._angle = _RunningMedian(n)   # pupil line angle - brow line angle, rad
        self._dh = _RunningMedian(n)      # left minus right pupil height, spans
        self._hl = _RunningMedian(n)      # left pupil height above left brows, spans
        self._hr = _RunningMedian(n)
        self._ul = _RunningMedian(n)      # left pupil across-offset from left brows
        self._ur = _RunningMedian(n)

    def rewind(self) -> None:
        """Start the stream again from its first frame, keeping what was learnt (the medians): the
        last consistent frame's brow motion and the counters are reset.  Offline tracking primes a
        prior over an input's first ``history`` frames, rewinds it and tracks the input with it."""
        self.constrained = 0  # frames whose separation was set from the brows
        self.outliers = 0     # frames where an eye was off its place (rebuilt or dropped)
        self.rejected = 0     # frames where both pupils were off their place: dropped
        self._c_last = 0.0    # common height departure (brow motion) of the last consistent frame
        self._recent: deque[bool] = deque(maxlen=self.relearn_frames)  # checked frames: outlier?

    def state(self) -> PriorState | None:
        """The medians learnt so far (over the last ``history`` consistent frames); None before
        ``min_frames`` of them."""
        if len(self._ratio) < self.min_frames:
            return None
        return PriorState(self._ratio.median(), self._angle.median(), self._dh.median(), self._hl.median(),
                          self._hr.median(), self._ul.median(), self._ur.median(), len(self._ratio))

    def update(self, pupils: dict[str, PointObs], brows: dict[str, PointObs]) -> dict[str, PointObs]:
        """The pupils of this frame, constrained when possible (a new dict; inputs untouched)."""
        pl_o, pr_o = pupils.get("pupil_l"), pupils.get("pupil_r")
        if pl_o is None or pr_o is None:
            return dict(pupils)
        frame = _brow_frame(brows)
        if frame is None:
            return dict(pupils)
        span, ab, left_c, right_c = frame
        ax = np.array([math.cos(ab), math.sin(ab)])
        up = np.array([ax[1], -ax[0]])                  # image up, perpendicular to the brow line
        pl, pr = np.array([pl_o.x, pl_o.y]), np.array([pr_o.x, pr_o.y])
        d = pl - pr
        sep = float(np.hypot(d[0], d[1]))
        if sep < 1e-6:
            return dict(pupils)
        ratio = sep / span
        angle = wrap_angle(math.atan2(d[1], d[0]) - ab)
        hl = float((pl - left_c) @ up) / span
        hr = float((pr - right_c) @ up) / span
        ul = float((pl - left_c) @ ax) / span           # across: gaze moves it, < 0.15 IPD
        ur = float((pr - right_c) @ ax) / span
        if len(self._ratio) < self.min_frames:
            self._remember(ratio, angle, hl, hr, ul, ur)
            return dict(pupils)
        k = self._ratio.median()
        out = dict(pupils)
        da = self._angle.median()
        link = k * span * np.array([math.cos(ab + da), math.sin(ab + da)])
        # 1. an eye far from its place beside its own brow (a dark spot off the eye: a lagging
        #    face box put the eye ROI beside the eye): rebuilt from the other eye, or both dropped
        dul, dur = ul - self._ul.median(), ur - self._ur.median()
        off_l = abs(dul) > self.gate_across * k
        off_r = abs(dur) > self.gate_across * k
        # the pair off its place together, but not as a gaze would move it (separation changed)
        both_off = (off_l and off_r) or (abs(0.5 * (dul + dur)) > self.gate_conj * k
                                         and abs(dul - dur) > self.gate_sep * k
                                         and min(abs(dul), abs(dur)) > self.gate_sep * k)
        if off_l or off_r or both_off:
            if self._outlier():
                return dict(pupils)
            if both_off:
                self.rejected += 1
                return {n: v for n, v in pupils.items() if n not in ("pupil_l", "pupil_r")}
            if off_l:
                x, y = pr + link
                out["pupil_l"] = PointObs(float(x), float(y), pl_o.conf, pl_o.valid)
            else:
                x, y = pl - link
                out["pupil_r"] = PointObs(float(x), float(y), pr_o.conf, pr_o.valid)
            return out  # an outlier frame does not update the medians
        # 2. the two eyes' heights disagree (a pupil on a lid or lash line): rebuild the eye whose
        #    error hypothesis keeps the common brow motion continuous from the other one
        dev = (hl - hr) - self._dh.median()
        if abs(dev) > self.gate * k:                     # gate is in IPD = k spans
            if self._outlier():
                return dict(pupils)
            dep_l, dep_r = hl - self._hl.median(), hr - self._hr.median()
            if abs(dep_l - self._c_last) > abs(dep_r - self._c_last):
                x, y = pr + link
                out["pupil_l"] = PointObs(float(x), float(y), pl_o.conf, pl_o.valid)
            else:
                x, y = pl - link
                out["pupil_r"] = PointObs(float(x), float(y), pr_o.conf, pr_o.valid)
            return out
        # 3. consistent eyes: the separation from the brows, about the measured midpoint
        self._recent.append(False)
        self.constrained += 1
        self._c_last = 0.5 * ((hl - self._hl.median()) + (hr - self._hr.median()))
        wsep = self.separation_weight
        half = 0.5 * (wsep * k * span + (1.0 - wsep) * sep) * d / sep
        m = 0.5 * (pl + pr)
        out["pupil_l"] = PointObs(float(m[0] + half[0]), float(m[1] + half[1]), pl_o.conf, pl_o.valid)
        out["pupil_r"] = PointObs(float(m[0] - half[0]), float(m[1] - half[1]), pr_o.conf, pr_o.valid)
        self._remember(ratio, angle, hl, hr, ul, ur)
        return out

    def _outlier(self) -> bool:
        """Counts an outlier frame; when RELEARN_SHARE of the last ``relearn_frames`` checked
        frames were outliers, the medians are dropped and learnt again (True: this frame passes
        through).  Outlier frames do not update the medians, so a prior that learnt a wrong
        relation (the detector on a hair strand or a sticker in the stream's first frames) would
        otherwise rebuild every correct detection into the wrong place for as long as the brow
        markers are seen.  A real detector error is shorter (see RELEARN_FRAMES)."""
        self.outliers += 1
        self._recent.append(True)
        if len(self._recent) < self.relearn_frames or sum(self._recent) < RELEARN_SHARE * self.relearn_frames:
            return False
        self._forget()
        self._recent.clear()
        self.relearned += 1
        return True

    def _remember(self, ratio: float, angle: float, hl: float, hr: float, ul: float, ur: float) -> None:
        self._ul.append(ul)
        self._ur.append(ur)
        self._ratio.append(ratio)
        self._angle.append(angle)
        self._dh.append(hl - hr)
        self._hl.append(hl)
        self._hr.append(hr)


class _RunningMedian:
    """The last ``n`` values and their median: a sorted copy kept alongside (insert/remove by
    bisection), so no per-frame sort; the median is ``statistics.median``'s (the middle value,
    or the mean of the two middle ones)."""

    __slots__ = ("_vals", "_sorted")

    def __init__(self, n: int) -> None:
        self._vals: deque[float] = deque(maxlen=n)
        self._sorted: list[float] = []

    def __len__(self) -> int:
        return len(self._vals)

    def append(self, v: float) -> None:
        v = float(v)
        if len(self._vals) == self._vals.maxlen:
            del self._sorted[bisect_left(self._sorted, self._vals[0])]
        self._vals.append(v)
        insort(self._sorted, v)

    def median(self) -> float:
        s = self._sorted
        i = len(s) // 2
        return s[i] if len(s) % 2 else (s[i - 1] + s[i]) / 2


def _brow_frame(brows: dict[str, PointObs]) -> tuple[float, float, np.ndarray, np.ndarray] | None:
    """(span px, brow-line angle rad, left brow centroid, right brow centroid), or None."""
    vs = [(brows[a].x - brows[b].x, brows[a].y - brows[b].y)
          for a, b in SPAN_PAIRS if a in brows and b in brows]
    if not vs:
        return None
    v = _mean2(vs)
    span = float(np.hypot(v[0], v[1]))
    left = [(brows[n].x, brows[n].y) for n in BROW_L_NAMES if n in brows]
    right = [(brows[n].x, brows[n].y) for n in BROW_R_NAMES if n in brows]
    if span < 4.0 or v[0] <= 0 or not left or not right:  # actor's left is on the image right
        return None
    return span, math.atan2(v[1], v[0]), np.array(_mean2(left)), np.array(_mean2(right))


def _mean2(pts: list[tuple[float, float]]) -> tuple[float, float]:
    """Mean of a few 2-D points in plain floats (summed in order, as np.mean over axis 0 does)."""
    n = len(pts)
    return sum(float(p[0]) for p in pts) / n, sum(float(p[1]) for p in pts) / n

