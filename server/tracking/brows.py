"""Eyebrow detector (the paper's section 3.3.3): coarse anchor, then fine shape.

The brow ROI is cut above the detected pupil (inside the eye region, lower border above
the eye), sized in inter-pupil distances (IPD) so it follows the face scale:
x from 0.60 IPD outward to 0.42 IPD inward of the pupil, y from 0.60 to 0.13 IPD above it
(reference brow ends lie 0.23-0.33 IPD inward and 0.34-0.49 outward, 0.13-0.47 up, mid
points 0.21-0.57 up, over all frames of four faces; below 0.13 lie the upper-lid crease and
the lashes, whose bands out-score a squinting or furrowed brow).  A short pupil glitch (the
pupil pair's vector jumps by more than JUMP_IPD) does not move the ROI: that pupil is
replaced by the other plus the last vector, for up to JUMP_HOLD frames.

- coarse (at half the work scale): strong blur (removes wrinkles), vertical Sobel, adaptive
  threshold; the thickest blob of "dark below bright" response (the brow's upper edge, looked
  for from half a brow thickness above the ROI: a raised brow's upper edge lies in the pad)
  is the *anchor* (weighted by the temporal prior; the candidates' anchor term is a mixture
  over the SOFT_ANCHORS largest blobs, so one coarse pick does not decide the brow alone);
- fine: Gaussian blur, Sobel; band response = min(falling edge half a brow thickness above,
  rising edge half a thickness below) (hair has no bright skin above, a glasses rim no
  width; the crop reaches EDGE_PAD beyond the ROI so a low / raised brow's far edge counts); Otsu
  (in the rows where the anchor puts the brow the lower of that and those rows' own level:
  the eye's response can dominate the ROI's);
  the candidate with the most band response, weighted by its distance from the anchor (along
  the brow only beyond the blob's ends, across it from half a thickness below the upper
  edge, ANCHOR_V_SIGMA: the eyelid crease and forehead folds lie ~0.15 IPD off), by its
  length when it is shorter than MIN_SPAN and a longer one exists (NARROW_POWER: a squint's
  brow fragment is not dropped for a long forehead fold) and
  from the previous frame's brow height (temporal prior: one wrinkle / rim / hair frame
  does not win over a brow that was there); the two sides are chosen as a pair, the product
  of their scores times a symmetry prior on the difference of their heights above the eye
  centres (SYM_SIGMA: a one-sided wrinkle / eyelid crease / rim pick loses against the band
  that matches the other brow, a real one-sided raise of ~0.1 IPD is kept); the winner is
  grown by hysteresis and horizontal gap
  bridging to the brow's ends; its contour's extreme points (centroid of three each side)
  are the *measured* ends;
- placement along the eye line (the brow's x extent is anatomy, it barely changes with
  expression): from the eye centre (the head-fixed eye model's centre averaged with the
  pupil: the model is steady when the eye closes or looks aside, the pupil follows a fast
  head without lag), in IPD along the eye line, each end is half-way between its measured
  position and the population position (INNER_AT, OUTER_AT); the mid point lies MID_FRAC of
  the way between ends that are MID_END_WEIGHT measured, so it does not wander with gaze
  or with one end's pick; with head roll a point's column follows its height above the eye centre;
- each point's y is the sub-pixel peak (parabola) of the dark-band filter averaged over a
  column band there, searched within half a brow thickness of the blob's centre line
  (band-weighted mean row per column): brow raise is a few pixels, the height must not
  jump with single pixels of the blob (the mid point's at the source resolution, _refine_y,
  when the work scale is coarser); the outer point's y is the band's lower edge there
  (the rising edge alone: the tail thins and droops into its end); the mid point is then
  lifted MID_LIFT half brow thicknesses up the face (the reference's arch point lies above
  the band centre on every face; the temporal prior keeps the unlifted band centre).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from .config import BrowConfig
from .result import PointObs
from .rois import Rect
from .upright import turn_point

#: brow ROI around the pupil, in IPD: (outward, inward, top above pupil, bottom above pupil)
BROW_OUT, BROW_IN, BROW_TOP, BROW_BOTTOM = 0.60, 0.42, 0.60, 0.13
#: blur sigmas in IPD: coarse (wrinkles and lashes gone), fine (pixel noise)
COARSE_SIGMA, FINE_SIGMA = 0.05, 0.015
#: half the brow's thickness in IPD (brows are ~0.08-0.12 IPD thick at the head)
BROW_HALF = 0.045
#: a brow spans at least this many IPD
MIN_SPAN = 0.3
#: the brow's mid point (arch peak) lies ~2/3 of the way from the inner to the outer end
#: (reference: 0.63-0.65 on each of four faces)
MID_FRAC = 0.64
#: population brow ends along the eye line from the eye centre, in IPD (outward +): the
#: reference inner ends lie at -0.27..-0.29 on each of four faces (all frames), the outer
#: ends at 0.37..0.45 (frame-weighted mean 0.38); the brow's x extent is anatomy, not
#: expression, so a measured end is only half trusted (the head is low contrast, the tail
#: sparse: blob extremes wander by a brow head's width from frame to frame)
INNER_AT, OUTER_AT = -0.28, 0.38
#: weight of the measured end against the population position
END_WEIGHT = 0.5
#: the same for the ends that place the mid point: the brow's own span counts more there
#: (the mid lies between both ends, one end's pick error moves it by only a third; the
#: eye centre it would otherwise hang on lags or follows gaze on the first frames)
MID_END_WEIGHT = 0.75
#: the reference mid point lies above the dark band's centre by this fraction of the brow's
#: half thickness (its y bias without the lift: +0.01..+0.06 IPD on each side of each of four
#: faces, mean +0.034 = 0.75 half thicknesses): a landmark-definition offset, not a fit
MID_LIFT = 0.7
#: the mid point's height is measured in a column band of this half width (IPD)
MID_HALF_W = 0.06
#: candidate choice: fall-off (IPD, Gaussian sigma) of the weight with the distance from the
#: coarse anchor, and with the height difference from the previous frame's brow (a brow
#: moves < ~0.05 IPD between frames; its whole raise range is ~0.1 IPD)
ANCHOR_SIGMA, PRIOR_SIGMA = 0.15, 0.08
#: the same across the brow: the band centre's distance from half a brow thickness below the
#: anchor (the coarse upper edge lies 0.03-0.07 IPD above the reference centre line on the
#: frames where it is on the brow, median of each of four faces); the eyelid crease and a
#: forehead fold that out-score a fragmented brow lie ~0.15 IPD off
ANCHOR_V_SIGMA = 0.06
#: half height (in ANCHOR_V_SIGMA) of the rows around the anchor's brow centre that get their
#: own band threshold
ANCHOR_LOCAL = 1.5
#: the crop reaches this far (IPD) above and below the ROI so the edges of a low or a fully
#: raised brow are seen (two brow half thicknesses); band centres stay inside the ROI
EDGE_PAD = 0.09
#: hysteresis: low threshold as a fraction of the Otsu level of the band response
HYST_FRAC = 0.3
#: horizontal gaps up to this many IPD (sparse hairs of the tail, a lighter head) are bridged
GAP = 0.06
#: confidence: 1.5 x the blob's span (IPD), at least CONF_MIN: the band the anchor, the
#: priors and the pairing chose is a detection even when its blob is a fragment (a sparse
#: head or tail, a squint), whose height is measured as well as a whole brow's (a
#: span-only confidence below the post-processor's dropout floor had it drop such brows)
CONF_MIN = 0.3
#: symmetry prior: Gaussian sigma (IPD) of the left-right difference of the brows' heights
SYM_SIGMA = 0.08
#: the anchor is uncertain: the candidates' anchor term is a mixture over this many of the
#: largest coarse blobs, weighted by their (prior-weighted) size.  One hard pick let a single
#: blob decide the brow: a tilted face's or a fringe's upper edge took the anchor from a brow
#: six times as strong on one unseen face (2-5 blobs score alike)
SOFT_ANCHORS = 3
#: a candidate narrower than MIN_SPAN, when a wider one exists, is weighted by the share of
#: MIN_SPAN it covers, squared (it used to be dropped: a brow that a squint broke into a
#: fragment lost to any long forehead fold far from the anchor, and a one-pixel change of the
#: face box flipped which one)
NARROW_POWER = 2.0
#: population IPD as a fraction of the Haar face-box width (measured over all clip frames)
IPD_PER_FACE_W = 0.37
#: the vector between the pupils changes with head roll and scale only: a fast roll of
#: ~100 deg/s or a 5 % scale step moves it by ~0.06 IPD per frame at 25-30 fps; a change of
#: more than JUMP_IPD in one frame is one pupil's glitch (it picked a brow, lashes, a rim),
#: the brow ROI then hangs on the other pupil plus the last vector, for up to JUMP_HOLD
#: frames (~0.15 s at 25-30 fps: a short blink, whose lashes a pupil detector may take for
#: the pupil); a pair that stays changed longer is accepted
JUMP_IPD, JUMP_HOLD = 0.15, 4


def _clip_rect(x0: float, y0: float, x1: float, y1: float, w: int, h: int) -> Rect:
    ix0, iy0 = max(0, int(math.floor(x0))), max(0, int(math.floor(y0)))
    ix1, iy1 = min(w, int(math.ceil(x1))), min(h, int(math.ceil(y1)))
    return (ix0, iy0, max(0, ix1 - ix0), max(0, iy1 - iy0))


def _refine_y(crop: np.ndarray, x: float, y: float, ipd: float) -> float:
    """The dark band's centre row near (``x``, ``y``) (crop pixels) at the source resolution:
    the dark-band matched filter (rising edge half a thickness below minus falling edge half a
    thickness above) on the column band's mean profile, its peak within half a thickness of
    ``y``, sub-pixel by a parabola."""
    hw = max(1, int(round(MID_HALF_W * ipd)))
    t = max(1, int(round(BROW_HALF * ipd)))
    xi, yi = int(round(x)), int(round(y))
    c0, c1 = max(0, xi - hw), min(crop.shape[1], xi + hw + 1)
    r0, r1 = max(0, yi - 3 * t), min(crop.shape[0], yi + 3 * t + 1)
    if c1 - c0 < 1 or r1 - r0 < 2 * t + 5:
        return y
    # the column band's row sums (exact small integers in float32, in any order)
    prof = cv2.GaussianBlur(cv2.reduce(crop[r0:r1, c0:c1], 1, cv2.REDUCE_SUM, dtype=cv2.CV_32F), (1, 0),
                            max(0.7, FINE_SIGMA * ipd)).ravel()
    n = len(prof)
    lo, hi = max(t + 1, yi - r0 - t), min(n - t - 1, yi - r0 + t + 1)
    if hi - lo < 1:
        return y
    d = prof[2:] - prof[:-2]  # central difference of row k+1 (d[k]; the end rows repeat)
    if lo >= t + 2 and hi <= n - t - 2:
        dark = (d[lo + t - 2:hi + t] - d[lo - t - 2:hi - t]).tolist()  # rows lo-1 .. hi
    else:
        d = np.concatenate((d[:1], d, d[-1:]))
        dark = (d[lo - 1 + t:hi + 1 + t] - d[lo - 1 - t:hi + 1 - t]).tolist()
    inner = dark[1:-1]
    j = 1 + inner.index(max(inner))
    a_, b_, c_ = dark[j - 1], dark[j], dark[j + 1]
    den = a_ - 2 * b_ + c_
    off = max(-1.0, min(1.0, 0.5 * (a_ - c_) / den)) if den < 0 else 0.0
    return r0 + lo - 1 + j + off


# numpy's reductions and interpolation without their Python-level wrappers (the same
# functions: .sum / .max / .min / np.interp call exactly these)
_sum, _max, _min = np.add.reduce, np.maximum.reduce, np.minimum.reduce
try:
    from numpy._core.multiarray import interp as _interp
except ImportError:  # pragma: no cover - other numpy layouts
    def _interp(x, xp, fp, left, right):  # type: ignore[misc]
        return np.interp(x, xp, fp, left, right)

#: contour points of the three lowest and the three highest columns in argsort order
_ENDS = np.array([0, 1, 2, -3, -2, -1])


@functools.lru_cache(maxsize=16)
def _row_kernel(n: int) -> np.ndarray:
    """A 1 x ``n`` structuring element (horizontal gap bridging)."""
    return np.ones((1, n), np.uint8)


class BrowDetector:
    def __init__(self, config: BrowConfig | None = None) -> None:
        self.cfg = config or BrowConfig()
        self.last_rois: dict[str, Rect] = {}
        #: per side, the last frame's mid height above the pupil (IPD): the search prior
        self.prior: dict[str, float] = {}
        #: last accepted pupil pair (lx, ly, rx, ry) and frames a jumped pupil has been replaced
        self._pair: tuple[float, float, float, float] | None = None
        self._held = 0

    def reset(self) -> None:
        """Forget the temporal state (brow heights, the last pupil pair), e.g. on a new source."""
        self.prior.clear()
        self._pair, self._held = None, 0
        self.last_rois = {}

    def turn(self, angle: float, centre: tuple[float, float]) -> None:
        """The images from now on are turned by ``angle`` radians about ``centre`` (the pipeline's
        upright frame for a tilted head): the last pupil pair turns with them, or the jump check
        would take the turn for a jumped pupil.  (The height priors are IPD-relative and stay.)"""
        if self._pair is not None and angle:
            lx, ly, rx, ry = self._pair
            self._pair = (*turn_point(lx, ly, angle, centre), *turn_point(rx, ry, angle, centre))

    def brow_roi(self, side: str, pupil: tuple[float, float], ipd: float, w: int, h: int) -> Rect:
        """The brow ROI of the actor's ``side`` ("l" = image right) above ``pupil``."""
        px, py = pupil
        out_sign = 1.0 if side == "l" else -1.0  # outward = away from the nose
        xa = px + out_sign * BROW_OUT * ipd
        xb = px - out_sign * BROW_IN * ipd
        return _clip_rect(min(xa, xb), py - BROW_TOP * ipd, max(xa, xb), py - BROW_BOTTOM * ipd, w, h)

    def detect(self, gray: np.ndarray, rois: dict[str, Rect], points: dict[str, PointObs],
               face: tuple[float, float, float, float]) -> dict[str, PointObs]:
        h, w = gray.shape[:2]
        out: dict[str, PointObs] = {}
        self.last_rois = {}
        pl, pr = points.get("pupil_l"), points.get("pupil_r")
        if pl is not None and pr is not None:
            ipd = pdist = math.hypot(pl.x - pr.x, pl.y - pr.y)
            if not (0.25 * face[2] < ipd < 0.55 * face[2]):
                ipd = IPD_PER_FACE_W * face[2]
        else:
            ipd, pdist = IPD_PER_FACE_W * face[2], 0.0
        pupils = self._checked_pupils(pl, pr, ipd)
        # eye centres: the head-fixed eye model's (mid of its corners; stable when the eye
        # closes or looks aside) averaged with the pupil's (follows the head without lag)
        centre: dict[str, tuple[float, float]] = {}
        for side in ("l", "r"):
            a, b = points.get(f"eye_{side}_inner"), points.get(f"eye_{side}_outer")
            p = pupils.get(side)
            if a is not None and b is not None:
                c = (0.5 * (a.x + b.x), 0.5 * (a.y + b.y))
                centre[side] = c if p is None else (0.5 * (c[0] + p.x), 0.5 * (c[1] + p.y))
            elif p is not None:
                centre[side] = (p.x, p.y)
        if "l" in centre and "r" in centre:
            dx, dy = centre["l"][0] - centre["r"][0], centre["l"][1] - centre["r"][1]
        else:
            dx, dy = 1.0, 0.0
        norm = math.hypot(dx, dy) or 1.0
        axis = (dx / norm, dy / norm)  # image-rightward along the eye line
        cands = {}
        for side in ("l", "r"):
            p = pupils.get(side)
            if p is None:
                continue
            roi = self.brow_roi(side, (p.x, p.y), ipd, w, h)
            self.last_rois[f"brow_{side}"] = roi
            c = self._detect_one(gray, roi, side, ipd, p.y, self.prior.get(side),
                                 centre.get(side, (p.x, p.y)), axis)
            if c is not None:
                cands[side] = c
            else:
                self.prior.pop(side, None)
        pick = {side: c[0].index(max(c[0])) + 1 for side, c in cands.items()}
        if len(cands) == 2 and len(cands["l"][0]) * len(cands["r"][0]) > 1:
            # symmetry: both brows sit at similar heights above their eyes (reference
            # left-right difference 0.01-0.05 IPD, std 0.01-0.03; a one-sided raise rarely
            # exceeds 0.1): a soft prior on the pair, so one side's wrinkle / eyelid / rim
            # pick loses against the brow that matches the other side (one candidate each:
            # the pair is theirs)
            (sl, hl, _), (sr, hr, _) = cands["l"], cands["r"]
            nr = len(sr)
            ex = np.exp([-0.5 * (q * q) for q in ((a_ - b_) / SYM_SIGMA for a_ in hl for b_ in hr)]).tolist()
            pair = [sl[k // nr] * sr[k % nr] * v for k, v in enumerate(ex)]
            best = max(pair)
            if best > 0:
                k = pair.index(best)
                pick = {"l": k // nr + 1, "r": k % nr + 1}
        for side, (_, _, finish) in cands.items():
            p = pupils[side]
            found = finish(pick[side])
            if found is not None:
                inner, mid, outer, conf = found
                out[f"brow_{side}_inner"] = PointObs(inner[0], inner[1], conf)
                # landmark definition: the reference mid point lies MID_LIFT half thicknesses
                # above the dark band's centre (up the face); the prior keeps the band centre.
                # Scale: the pupil distance even when implausible, so the raise signal (mid
                # above the pupil / pupil distance) gets a constant offset on every frame
                lift = MID_LIFT * BROW_HALF * (pdist or ipd)
                out[f"brow_{side}_mid"] = PointObs(mid[0] + lift * axis[1], mid[1] - lift * axis[0], conf)
                out[f"brow_{side}_outer"] = PointObs(outer[0], outer[1], conf)
                self.prior[side] = (p.y - mid[1]) / ipd  # mid height above the pupil, IPD
            else:
                self.prior.pop(side, None)
        return out

    def _checked_pupils(self, pl: PointObs | None, pr: PointObs | None, ipd: float) -> dict[str, PointObs]:
        """The pupils the brow ROIs hang on.  The vector between the two pupils changes with
        head roll and scale only, slowly: a change of more than JUMP_IPD in one frame is one
        pupil's mis-detection (a brow, lashes, a rim picked for a pupil), and that pupil is
        replaced by the other one plus the last accepted pupil vector (for up to JUMP_HOLD
        frames; then the new vector is accepted)."""
        out = {k: v for k, v in (("l", pl), ("r", pr)) if v is not None}
        if pl is None or pr is None:
            self._pair, self._held = None, 0
            return out
        cur = (pl.x, pl.y, pr.x, pr.y)
        last = self._pair
        if last is not None and self._held < JUMP_HOLD:
            vx, vy = last[0] - last[2], last[1] - last[3]
            if math.hypot(pl.x - pr.x - vx, pl.y - pr.y - vy) > JUMP_IPD * ipd:
                # the pupil that moved more in the image is the one that jumped
                ml = math.hypot(pl.x - last[0], pl.y - last[1])
                mr = math.hypot(pr.x - last[2], pr.y - last[3])
                if ml > mr:
                    out["l"] = PointObs(pr.x + vx, pr.y + vy, pl.conf, pl.valid)
                else:
                    out["r"] = PointObs(pl.x - vx, pl.y - vy, pr.conf, pr.valid)
                self._held += 1
                self._pair = (out["l"].x, out["l"].y, out["r"].x, out["r"].y)
                return out
        self._pair, self._held = cur, 0
        return out

    def _detect_one(self, gray: np.ndarray, roi: Rect, side: str, ipd: float, pupil_y: float,
                    prior_up: float | None = None, centre: tuple[float, float] | None = None,
                    axis: tuple[float, float] = (1.0, 0.0)):
        x0, yr, rw, rh = roi
        if rw < 8 or rh < 6:
            return None
        # the band filter needs the brow's far edge: a low (raised) brow's lies below (above)
        # the ROI, so the crop reaches EDGE_PAD IPD beyond it; centres stay inside the ROI
        pad = int(math.ceil(EDGE_PAD * ipd))
        y0 = max(0, yr - pad)
        crop = gray[y0:min(gray.shape[0], yr + rh + pad), x0:x0 + rw]
        # work scale: ``work_px`` pixels per IPD (the ROI is ~1 IPD wide)
        s = min(1.0, self.cfg.work_px / max(ipd, 1.0))
        img = crop if s >= 1.0 else cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        h, w = img.shape
        u = ipd * s  # one IPD in work pixels
        prior = None if prior_up is None else (pupil_y - prior_up * ipd - y0 + 0.5) * s - 0.5
        if h < 6 or w < 8:
            return None
        tin = int(math.floor((yr - y0) * s))  # rows inside the ROI: tin..hin
        hin = min(h, int(math.ceil((yr - y0 + rh) * s)))
        # coarse: strong blur (wrinkles, lashes gone) + vertical Sobel + adaptive threshold:
        # the thickest "bright above, dark below" blob (the brow's upper edge) = anchor
        # (at half the work scale: a pyramid step is the first ~1 px of the blur, the rest is
        # a small Gaussian there; the anchor only needs to be good to a work pixel or two)
        half = cv2.pyrDown(img)
        sh = math.sqrt(max(0.0, (COARSE_SIGMA * u) ** 2 - 1.0)) / 2.0
        sh = max(0.5, sh)
        k = 2 * int(round(2.0 * sh)) + 1  # +-2 sigma (OpenCV's own 8-bit kernel is +-3: 4x slower here)
        strong = cv2.GaussianBlur(half, (k, k), sh)
        dy = cv2.Sobel(strong, cv2.CV_16S, 0, 1, ksize=3)  # 8-bit 3x3 sums: exact in 16 bits
        top_edge = cv2.threshold(dy, 0, 0, cv2.THRESH_TOZERO_INV)[1]  # -max(-dy, 0): the falling edges
        # upper edges of bands centred inside the ROI: half a brow thickness above its rows
        # (a fully raised brow's upper edge lies above the ROI, in the pad)
        t_up = BROW_HALF * u
        top_edge[:max(0, int(math.floor((tin - t_up) / 2)))] = 0
        top_edge[max(1, int(math.ceil((hin - t_up) / 2))):] = 0
        mx = -float(_min(top_edge, axis=None))
        if mx < 1.0:
            return None
        te = cv2.convertScaleAbs(top_edge, alpha=255.0 / mx)  # |x * alpha|: the same bytes as for -x
        _, coarse = cv2.threshold(te, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(coarse, connectivity=8, ltype=cv2.CV_16U)
        if n <= 1:
            return None
        # half-scale pixel i lies on work pixel 2i (the pyramid's sampling); per blob (plain
        # floats: a handful of blobs) its size, weighted by the temporal prior: the brow's
        # upper edge lies half a thickness above the last frame's brow centre
        st = stats.tolist()
        cl = cents.tolist()
        cys = [2.0 * c[1] for c in cl]
        size = [r[cv2.CC_STAT_AREA] * 1000.0 + r[cv2.CC_STAT_WIDTH] for r in st[1:]]
        if prior is not None and n > 2:  # (one blob is the anchor whatever its weight)
            ps, off = 1.0 / (PRIOR_SIGMA * u), BROW_HALF * u
            wts = np.exp([-0.5 * (q * q) for q in ((c - prior + off) * ps for c in cys[1:])]).tolist()
            size = [a_ * b_ for a_, b_ in zip(size, wts)]
        a = size.index(max(size)) + 1
        ax, ay = 2.0 * cl[a][0], cys[a]
        # the anchor is uncertain too: the candidates' anchor term below is a mixture over the
        # SOFT_ANCHORS largest blobs, weighted by their (prior-weighted) size; the largest one
        # alone sets the rows of the local band threshold
        top = sorted(range(len(size)), key=size.__getitem__, reverse=True)[:SOFT_ANCHORS]
        tot = sum(size[k] for k in top)
        anchors = [(2.0 * cl[k + 1][0], cys[k + 1], size[k] / tot) for k in top if size[k] > 0.0] if tot > 0 else []
        if not anchors:
            anchors = [(ax, ay, 1.0)]
        # fine: Gaussian blur + Sobel; the brow is a dark *band*: a falling edge half a brow
        # thickness above and a rising edge half a thickness below (hair has no bright skin
        # above it, a thin glasses rim no band width) -> band response, Otsu, blobs
        fine = cv2.GaussianBlur(img, (0, 0), max(0.7, FINE_SIGMA * u))
        # (16-bit: the 3x3 sums of 8-bit pixels are exact, as are all the sums of them below)
        fdy = cv2.Sobel(fine, cv2.CV_16S, 0, 1, ksize=3)
        t = max(1, int(round(BROW_HALF * u)))
        fpos = np.maximum(fdy, 0)   # rising edges
        fneg = fpos - fdy  # falling edges (bright above, dark below): max(-fdy, 0)
        band = np.zeros((h, w), np.int16)  # a falling edge t above and a rising edge t below,
        ba, bb = max(t, tin), min(h - t, hin)  # in the ROI's rows
        if ba < bb:
            band[ba:bb] = cv2.min(fneg[ba - t:bb - t], fpos[ba + t:bb + t])
        bmax = float(_max(band, axis=None))
        if bmax < 1.0:
            return None
        # 0..255 truncated as cv2.normalize + astype would (band >= 0 and has zero rows)
        bn = cv2.convertScaleAbs(band, alpha=255.0 / bmax, beta=-0.499)
        thr, bmask = cv2.threshold(bn, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        # the eye's lashes and lid crease can dominate the ROI's Otsu level and leave a fainter
        # brow below it (no candidate, or only fragments): in the rows where the anchor puts
        # the brow's centre (ANCHOR_LOCAL vertical sigmas either side) the level is the
        # lower of the global one and those rows' own Otsu level
        wr0 = max(tin, int(round(ay + (BROW_HALF - ANCHOR_LOCAL * ANCHOR_V_SIGMA) * u)))
        wr1 = min(hin, int(round(ay + (BROW_HALF + ANCHOR_LOCAL * ANCHOR_V_SIGMA) * u)) + 1)
        local, thr_l = False, 0.0
        if wr1 - wr0 >= 2:
            sub = bn[wr0:wr1]
            thr_l, sub_mask = cv2.threshold(sub, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            if 0 < thr_l < thr:
                local = True
                np.maximum(bmask[wr0:wr1], sub_mask, out=bmask[wr0:wr1])
        n2, lab2, st2, c2 = cv2.connectedComponentsWithStats(bmask, connectivity=8, ltype=cv2.CV_16U)
        if n2 <= 1:
            return None
        # candidate choice: band strength (a brow is the longest, darkest band), near the
        # anchor, and near the previous frame's brow (prior) when there is one
        # (the candidates lie in the ROI's rows)
        strength = np.bincount(lab2[tin:hin].ravel(), weights=band[tin:hin].ravel(), minlength=n2).tolist()
        # the anchor is the brow's upper edge: a candidate's centre lies half a brow thickness
        # below it (vertical fall-off ANCHOR_V_SIGMA: the eyelid crease, a forehead fold lie
        # ~0.15 IPD away), anywhere along it (horizontal fall-off only beyond the blob's ends)
        # (plain floats per candidate: a few to a few tens of them)
        st2l, c2l = st2.tolist(), c2.tolist()
        ia, iv = 1.0 / (ANCHOR_SIGMA * u), 1.0 / (ANCHOR_V_SIGMA * u)
        ip = 1.0 / (PRIOR_SIGMA * u)
        half_t = BROW_HALF * u  # a candidate centre lies half a brow thickness below its anchor
        mins = MIN_SPAN * u
        # the eye centre in work pixels and the face's axes (along the eye line, up the face)
        cx_ = ((centre[0] if centre else x0 + 0.5 * rw) - x0 + 0.5) * s - 0.5
        cy_ = ((centre[1] if centre else pupil_y) - y0 + 0.5) * s - 0.5
        ax_, ay_ = axis
        ux, uy = ay_, -ax_
        es, heights, widths = [], [], []
        for r, (ccx, ccy) in zip(st2l[1:], c2l[1:]):
            cw = float(r[cv2.CC_STAT_WIDTH])
            mix = 0.0
            for kx, ky, kw in anchors:
                dxo = max(abs(ccx - kx) - 0.5 * cw, 0.0) * ia
                dv = (ccy - ky - half_t) * iv
                mix += kw * math.exp(-0.5 * (dxo * dxo + dv * dv))
            e = -2.0 * math.log(mix) if mix > 1e-300 else 1e300
            if prior is not None:
                dp = (ccy - prior) * ip
                e += dp * dp
            es.append(-0.5 * e)
            widths.append(cw)
            # candidates' heights above the eye centre (IPD), for the two-brow choice
            heights.append(((ccx - cx_) * ux + (ccy - cy_) * uy) / u)
        score = [a_ * b_ for a_, b_ in zip(strength[1:], np.exp(es).tolist())]
        if max(widths, default=0.0) >= mins:  # a blob as wide as a brow exists: narrower ones weigh less
            score = [v * min(1.0, cw / mins) ** NARROW_POWER for v, cw in zip(score, widths)]

        rows_f = np.arange(h, dtype=np.float32)
        # the candidate's pixels all lie in the hysteresis mask unless the local level is
        # below its low threshold
        grown_one = not local or thr_l + 1 >= math.ceil(HYST_FRAC * thr)

        def finish(b: int):
            """The chosen candidate ``b`` (1-based label) -> inner, mid, outer, conf."""
            # hysteresis: the brow's thin tail is weaker than its head; grow the chosen blob
            # into the connected pixels above a fraction of the Otsu level
            # bn >= HYST_FRAC * thr, as a 0/1 mask
            low = (bn >= math.ceil(HYST_FRAC * thr)).view(np.uint8)
            gap = max(1, int(round(GAP * u)))
            low = cv2.morphologyEx(low, cv2.MORPH_CLOSE, _row_kernel(2 * gap + 1))
            n3, lab3 = cv2.connectedComponents(low, connectivity=8)
            if grown_one:
                # the candidate's pixels all lie in ``low`` (its level is above the low
                # threshold), so in one of its components: the one at any candidate pixel
                bx, by, bw_ = st2l[b][:3]  # left, top, width
                bx += int((lab2[by, bx:bx + bw_] == b).argmax())
                blob = (lab3 == lab3[by, bx]).view(np.uint8)
            else:
                lut = np.zeros(n3, np.uint8)  # label -> part of the grown blob (a table lookup)
                lut[lab3[lab2 == b]] = 1
                lut[0] = 0
                blob = lut[lab3]
            contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            if not contours:
                return None
            cnt = (max(contours, key=cv2.contourArea) if len(contours) > 1 else contours[0]).reshape(-1, 2)
            if len(cnt) < 6:
                return None
            order = cnt[:, 0].argsort()
            l0, l1, l2, r0_, r1_, r2_ = cnt[order[_ENDS]].tolist()
            left = ((l0[0] + l1[0] + l2[0]) / 3.0, (l0[1] + l1[1] + l2[1]) / 3.0)
            right = ((r0_[0] + r1_[0] + r2_[0]) / 3.0, (r0_[1] + r1_[1] + r2_[1]) / 3.0)
            # centre line: per column, band-weighted mean row of the blob
            # (in the blob's bounding box: the zero weights outside add nothing)
            bx, by, bw, bh = cv2.boundingRect(blob)
            wb = band[by:by + bh, bx:bx + bw] * blob[by:by + bh, bx:bx + bw]
            colw = _sum(wb, axis=0, dtype=np.float32)
            if _min(colw, axis=None) > 0:
                if bw < 3:
                    return None
                cols = np.arange(bx, bx + bw)
                cy = _sum(rows_f[by:by + bh, None] * wb, axis=0) / colw
            else:
                cols = (colw > 0).nonzero()[0]
                if cols.size < 3:
                    return None
                cy = _sum(rows_f[by:by + bh, None] * wb[:, cols], axis=0) / colw[cols]
                cols += bx
            cline = _interp(np.arange(w + 1, dtype=np.float64), cols, cy, None, None).tolist()  # per column
            wf, wl = float(w), w - 1.0

            def line(x: float) -> float:
                """Centre-line row at column ``x`` (linear between columns, flat beyond the blob)."""
                x = x if x > 0.0 else 0.0  # (the same as min(w, max(0, x)), without the calls)
                x = x if x < wf else wf
                i = int(x)
                return cline[i] + (x - i) * (cline[i + 1 if i < w else w] - cline[i])
            inner_pt, outer_pt = (left, right) if side == "l" else (right, left)
            hw = max(1, int(round(MID_HALF_W * u)))

            def band_y(x: float, edge: int = 0) -> float:
                """Sub-pixel centre of the dark band in a column band at ``x`` (dark-band matched
                filter = falling edge above + rising edge below, averaged over the columns),
                searched within half a brow thickness of the centre line; ``edge=1``: the
                band's lower edge there instead (the rising edge alone)."""
                yc = line(x)
                xr = int(round(x))
                c0, c1 = max(0, xr - hw), min(w, xr + hw + 1)
                r0, r1 = max(0, int(math.floor(yc - t))), min(h, int(math.ceil(yc + t)) + 1)
                if c1 <= c0 or r1 - r0 < 3:
                    return yc
                q0, q1 = max(0, r0 - 1), min(h, r1 + 1)  # the search rows and one either side
                # the rising edge t below each row (+ the falling edge t above: the dark-band
                # matched filter), zero beyond the image, in these rows and columns only
                if q1 + t <= h:
                    blk = fpos[q0 + t:q1 + t, c0:c1]
                else:
                    blk = np.zeros((q1 - q0, c1 - c0), fpos.dtype)
                    if h - t > q0:
                        blk[:h - t - q0] = fpos[q0 + t:, c0:c1]
                if not edge:
                    if q0 >= t:
                        blk = blk + fneg[q0 - t:q1 - t, c0:c1]
                    else:
                        blk = blk.copy()
                        if q1 > t:
                            blk[t - q0:] += fneg[:q1 - t, c0:c1]
                prof = _sum(blk, axis=1).tolist()
                pr = prof[r0 - q0:r1 - q0]
                k = r0 + pr.index(max(pr))
                if 0 < k < h - 1:
                    a_, b_, c_ = prof[k - 1 - q0], prof[k - q0], prof[k + 1 - q0]
                    den = a_ - 2 * b_ + c_
                    if den < 0:
                        return k + max(-1.0, min(1.0, 0.5 * (a_ - c_) / den)) + edge * t
                return float(k) + edge * t

            # the points' positions along the eye line (IPD from the eye centre, outward +):
            # measured ends half-way to the population ends, the mid point at MID_FRAC between
            osg = 1.0 if side == "l" else -1.0

            span = (right[0] - left[0]) / u

            def along(pt: tuple[float, float]) -> float:
                return osg * ((pt[0] - cx_) * ax_ + (line(pt[0]) - cy_) * ay_) / u

            if span >= MIN_SPAN:
                mi, mo = along(inner_pt), along(outer_pt)
                d_in = INNER_AT + END_WEIGHT * (mi - INNER_AT)
                d_out = OUTER_AT + END_WEIGHT * (mo - OUTER_AT)
                m_in = INNER_AT + MID_END_WEIGHT * (mi - INNER_AT)
                m_out = OUTER_AT + MID_END_WEIGHT * (mo - OUTER_AT)
            else:
                d_in, d_out = m_in, m_out = INNER_AT, OUTER_AT

            def place(d: float, edge: int = 0, measure: bool = True) -> tuple[float, float]:
                """The brow point ``d`` IPD along the eye line: its column depends on its height
                above the eye centre when the head rolls (two fixed-point steps); its row is the
                band's (``measure``) or the centre line's there."""
                px = cx_ + osg * d * ax_ * u
                for _ in range(2):
                    up = ((px - cx_) * ux + (line(px) - cy_) * uy) / u  # clipped to 0..0.7
                    up = up if up > 0.0 else 0.0
                    up = up if up < 0.7 else 0.7
                    px = cx_ + (osg * d * ax_ + up * ux) * u  # clipped to the work image
                    px = px if px > 0.0 else 0.0
                    px = px if px < wl else wl
                return px, (band_y(px, edge) if measure else line(px))

            # the outer point on the tail's lower edge: the tail thins and droops into its
            # end, the reference's outer point lies 0.03-0.08 IPD below the band centre there
            # on three of four faces (on the lower edge within 0.00-0.06)
            inner, outer = place(d_in), place(d_out, edge=1)
            # the mid point's height is measured at the source resolution (below) when the work
            # scale is coarser: the brow's raise is a few source pixels
            mid = place(m_in + MID_FRAC * (m_out - m_in), measure=s >= 1.0)
            conf = float(max(CONF_MIN, min(1.0, span * 1.5)))
            to_src = lambda p: (x0 + (p[0] + 0.5) / s - 0.5, y0 + (p[1] + 0.5) / s - 0.5)  # noqa: E731
            mid_s = to_src(mid)
            if s < 1.0:
                mid_s = (mid_s[0], _refine_y(crop, mid_s[0] - x0, mid_s[1] - y0, ipd) + y0)
            return to_src(inner), mid_s, to_src(outer), conf

        return score, heights, finish
