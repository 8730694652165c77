"""Mouth detector (the paper's section 3.3.4): lip colour transform, threshold, hull, corners.

1. the search window (2. below, plus a small margin) is cut from the frame, scaled to the
   work size (``work_px`` across the mouth ROI) and transformed with equation 9,
   ``I = (2G - 2R - 0.5B) / 4``, negated (lips high) and divided by the brightness so that
   shading and the light level do not read as lip colour; colour and brightness are taken
   above the frame's black level (its darkest channel value: flare / low contrast lift it)
   and the divisor is regularised relative to the window's brightness (EPS_FRAC), so a
   washed-out, darker or brighter exposure keeps the lip contrast; the grey image of the
   dark line / cavity tests is the light above black too (their ratios are then contrasts);
2. a geometric window from face proportions (below) says where a mouth can be: it keeps
   the nostrils / nose shadow above and the chin shadow below out of the statistics;
3. the face's own skin statistics in that window (median and robust spread, MAD) turn the
   colour map into a z-score per pixel; the threshold is adaptive: Otsu on the window,
   bounded to ``[Z_LOW, Z_SEED]`` skin spreads, with hysteresis (a blob is kept only if it
   holds a clearly-lip seed pixel, ``z > Z_SEED``), so pale lips and noisy skin both work;
   with no seed pixel at all, teeth (bright, low-chroma pixels) with blobs right above and
   below them seed those blobs (pale lips around a teeth smile); with neither (a monochrome
   camera, lips as pale as the skin) the corners alone come from the dark mouth line
   (:meth:`MouthDetector._line_mouth`), and top / bottom are not reported;
4. contours; lip blobs = the blobs near the expected mouth centre, nostril-like blobs (narrower
   than the nose base, above the mouth centre) rejected, the pieces of a split lip merged;
5. the convex hull smooths the rugged contour; its boundary on the middle column brackets
   the lips, and the outer top / bottom are colour edges near it on the vertical profile
   through the middle (skin->lip rising above, lip->skin falling below), measured in Lab
   in skin spreads: the bottom on a* (eq. 9's division by the brightness makes the shadow
   under a pale lower lip read as lip, a* does not), the top on a* minus lightness (the
   upper lip is red and faces down, so it is shaded under the lit philtrum): the mouth interior
   (teeth, the dark gap, the line between closed lips: colour below the skin's) is excluded
   from both searches (besides the run at the middle line, every row clearly below the
   skin's colour within reach of the hull: teeth and the dark gap around a tongue that fills
   the middle; and teeth, middle-column rows much brighter than the lips with chroma below
   the skin's, median over 5 columns: the upper lip's outer edge lies above the band, the
   lower lip's below it, a red tongue between is interior), the outermost strong edge wins (lip->teeth is often the strongest; an edge
   weaker than ``EDGE_MIN`` skin spreads per row is noise and never a candidate)
   and the lip colour must hold between the edge and the interior (no philtrum / chin
   edges; with no interior run near the middle, e.g. a red tongue filling an open mouth,
   between the edge and the lip blob's hull); the corners are the extreme lip pixels (centroid of the three extreme ones each
   side, each moved to where the colour map crosses the blob threshold towards its outward
   neighbour: sub-pixel, not quantised) within a band around the middle line between top
   and bottom, their height the
   dark mouth line (darkest grey row on the corner's column, within that band around the
   line through both corners, so roll is followed);
6. no inner lip points: measured on the real clips, the gap between the lip runs (teeth,
   a red tongue, a moustache) put them off by 0.1-0.35 IPD and their opening correlated
   worse with the reference than the outer top/bottom distance, so the detector reports
   the outer points only;
7. the dark mouth line / cavity carries the corners out (the lips meet where it ends, often
   past the lip colour: pale lip ends, the dark corners of a teeth smile whose pale upper lip
   left the blob): pixels darker than both neighbours ``DARK_K`` rows away, with lip colour on
   or beside them (a skin crease continuing the line has skin on both sides), in components
   reaching between the colour corners (joined across one-pixel gaps: a tooth's edge or noise
   breaks the thin line, and the dark corners of a teeth smile continue the cavity past such
   a gap), move each corner out by at most ``DARK_REACH`` (and back in to the end of a long
   line from a colour corner more than ``DARK_REACH`` beyond it: a cheek patch joined to the
   lips);
   the dark cavity of an open mouth (middle-column rows darker than ``CAVITY_DARK`` of the
   lips) is mouth interior for the top / bottom search like the teeth, and so is the thin
   dark line between closed lips for the top (searched above its upper wall); teeth rows
   below the lip blob count only with lip colour below them (lit chin skin under a dark lip
   is pale and bright too); a dark lower lip (darker than the skin from the interior down:
   pursed or dark lips, whose a* barely falls at their edge) ends where the lightness rises
   to the skin's, unless a redder band follows (a tongue / shade over the lower lip);
8. the top / bottom are reported half way between the corners' midpoint and the lower lip's
   lowest point between the corners (with the head turned the one lags the midline, the
   other stays on it: a turn moves no point up or down);
9. state over frames (``reset()`` forgets it): the window follows the last mouth sideways
   when the face box lags a fast head turn (FOLLOW_*; widened to keep the box's centre too),
   and the top / bottom move at most
   MAX_STEP per frame relative to the corners' line (a lip blob joined to the chin or the
   philtrum for one frame).

Geometry (fractions of the face box width W, the Haar box's unit; the average face):
the mouth centre lies ~0.78 W below the box top (1.0-1.3 inter-pupil distances below the
pupil line with IPD ~0.27-0.37 W), at the box's middle; the window spans the mouth at
its widest (~1.1 IPD ~0.4 W) plus head-turn slack, from the upper lip (nostrils are
~0.62 W below the box top) to an open jaw.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .config import MouthConfig
from .frames import black_level
from .result import PointObs
from .rois import Rect
from .upright import turn_point

#: expected mouth centre below the box top / across from its left, in box widths W
EXPECT_DY, EXPECT_DX = 0.78, 0.50
#: search window around the expected centre, in W: half width, extent above and below
WIN_HALF_W, WIN_UP, WIN_DOWN = 0.25, 0.12, 0.22
#: the search follows the last frame's mouth centre when it is within this distance (W) of
#: the face proportions' one (a fast head turn outruns the smoothed face box; farther away it
#: is a different face or a wrong detection, and the proportions win)
FOLLOW_MAX = 0.15
#: the top / bottom move at most this far (W) per frame relative to the corners' line: ~0.19
#: IPD, ~1.2 cm in the 40 ms of a 25 fps frame (~30 cm/s, above a jaw's speed); a larger step
#: is a wrong edge for a frame (0.04-0.08 alike on the clips).  At lower frame rates a very
#: fast opening lags by a frame.
MAX_STEP = 0.06
#: lip threshold bounds in robust skin spreads (z = (c - median) / (1.4826 MAD)) over the window
Z_LOW, Z_SEED = 1.0, 3.5
#: a blob whose centre is this far (W) above the expected centre and narrower than
#: NOSTRIL_W is a nostril / nose shadow, not lips: the nose base (both nostrils and the shadow
#: between them) is about a fifth of the face's width (the rule of fifths; ~0.2-0.25 W), the
#: mouth about 1.5 times that (0.25 and 0.3 alike on the clips; 0.18 let the whole nose base
#: join the upper lip on lp_d3 / lp_d12)
NOSTRIL_UP, NOSTRIL_W = 0.05, 0.25
#: ... unless it sits on the last frame's mouth centre (within these W): the nose base lies
#: 0.1-0.15 W above the mouth of the same face, while a mouth that narrows into a pucker on a face
#: whose mouth sits high in the box (lp_d0's: 0.03-0.045 W above the expected centre) stays put
LAST_NEAR_Y, LAST_NEAR_X = 0.03, 0.05
#: outer top/bottom edge search: column band half width and reach beyond the hull, in W
EDGE_BAND, EDGE_REACH = 0.04, 0.05
#: the lower lip is at most this thick (W) below the mouth's interior or the line between closed
#: lips: the reference lower lip (outer minus inner bottom) is at most 0.24 IPD thick on the dev
#: clips and 0.27 on the 27 unseen faces (99th percentiles 0.21 / 0.23), 0.14 W is ~0.35 IPD; an
#: edge farther down is a flushed chin that joined the lip blob
LOWER_LIP_MAX = 0.14
#: the corners are taken from the lip pixels within this distance (W) of the mouth's middle
#: line (half way between the outer top and bottom): the corners lie on that line, while a
#: flushed cheek or a moustache joins the lip blob above or below it
CORNER_BAND = 0.05
#: an edge counts as a lip boundary candidate if it is at least this fraction of the strongest
#: one in its search range; the outermost candidate wins, since the inner edges (lip->teeth,
#: lip->dark gap) are often stronger than the outer skin->lip one
OUTER_FRAC = 0.5
#: the mouth interior on the middle column (teeth, the dark gap, the line between closed
#: lips: colour below the skin median, z < 0) is a run of rows within this distance (W,
#: about half a lip's height) of the middle line; the outer top is searched above it and the
#: outer bottom below it, never inside it
INTERIOR_REACH = 0.03
#: ... and that run must reach this far below the skin's colour (skin spreads, z < -INTERIOR_Z) on
#: at least one row.  The skin's own rows scatter about z = 0, so a run that stays within half a
#: spread of it is skin: the philtrum between the lips and the nose base's shade, when that shade
#: joined the lip blob and the hull's middle fell between them (a tilted or close-up face), which
#: put the top on the nose base and the bottom on the line between the lips
INTERIOR_Z = 0.5
#: an edge is a lip boundary candidate only if its colour changes by at least this many skin
#: spreads per work row: weaker steps are skin texture / noise, and with the outermost rule a
#: noise step at the end of the search (the chin shadow under a pale lower lip, whose a*
#: barely differs from the skin's) would win; flat over 0.3-0.8 on all clips
EDGE_MIN = 0.5
#: the dark mouth line / cavity: work pixels darker than both their neighbours DARK_K rows above
#: and below by DARK_C of their brightness; corners move out along it by at most DARK_REACH (W)
DARK_K, DARK_C, DARK_REACH = 2, 0.08, 0.06
#: a last mouth with a corner within this distance (W) of the face proportions' window border
#: centres the window on itself (the window would cut the mouth: the dark-line corners reach
#: DARK_REACH beyond the lip colour; 0.02-0.12 all helped lp_d12 and left the others alike)
FOLLOW_EDGE = DARK_REACH
#: a dark line spanning this fraction of the colour corners' distance is the mouth line (not a
#: spot): a colour corner more than DARK_REACH beyond its end is pulled back to it (0.3-0.5
#: alike on the clips, 0.7 too strict)
DARK_SPAN = 0.5
#: no lip colour in the window (a monochrome camera, lips as pale as the skin): the corners are
#: the ends of a dark mouth line at least LINE_MIN_W (W) wide, at most LINE_MAX_ASPECT as tall
#: as wide, centred within LINE_MAX_DX (W) of the expected centre across the face (a closed
#: mouth is 0.35-0.45 W wide; a smile's curved line that breaks into one half, or the chin's
#: fold beside it, lies off the face's middle: at 0.2 W and no centre test, 3 of the 6 colourless
#: unseen faces got a "mouth" 0.15-0.44 IPD off; at 0.2 W with it, one piece of a grey teeth smile
#: passed, lp_d0 grey r mouth_wide 0.70 -> -0.73, the unseen mouth NME 0.098 -> 0.108)
LINE_MIN_W, LINE_MAX_ASPECT, LINE_MAX_DX = 0.25, 0.5, 0.08
#: ... and with lip colour on the line or DARK_K rows beside it (z above the lip threshold's
#: lower bound): the lips meet at the corner, while a skin crease continuing the mouth line
#: has skin on both sides
DARK_Z = Z_LOW
#: a lower lip darker than the skin by more than this many lightness spreads (the lip
#: threshold's lower bound) from the mouth interior down is a dark lip: its outer edge is where
#: the lightness rises to the skin's (1-2 alike on the clips, 3 too strict for lp_d12's pursed
#: mouth)
LIP_DARK = Z_LOW
#: the open mouth's dark cavity: middle-column rows darker than this fraction of the lips' median
#: brightness (0.5-0.6 alike on the clips, 0.7 starts taking the lips' own dark line on lp_d3)
CAVITY_DARK = 0.5
#: teeth: middle-column rows (median over 2 TEETH_COLS + 1 columns) brighter than the lips'
#: median by TEETH_L lightness spreads and below the skin's chroma by TEETH_C chroma spreads
TEETH_COLS, TEETH_L, TEETH_C = 2, 1.5, 1.5
#: the lips' midline from the lower lip's lowest point: the columns within the middle LOW_FRAC
#: of the corners' span whose lowest lip pixel (below the corners' line, averaged over 3 columns)
#: lies within LOW_TOL (W; ~1.8 work pixels) of the lowest one, weighted by how far within
LOW_FRAC, LOW_TOL = 0.7, 0.02
#: eq. 9's divisor is regularised by this fraction of the window's median brightness (above the
#: black level): dark pixels' colour ratios are noise.  It was an absolute 30 (of 765), which a
#: darker exposure / gamma turns into a larger share of the skin's brightness, flattening the
#: lip colour (0.08 = 30 at the clips' median window brightness, ~385)
EPS_FRAC = 0.08


#: rows of cv2.transform over BGR: eq. 9's numerator (2R - 2G + 0.5B, i.e. negated) and B + G + R
_EQ9_AND_SUM = np.array([[0.5, -2.0, 2.0], [1.0, 1.0, 1.0]], np.float32)
_OPEN_2X2 = np.ones((2, 2), np.uint8)
_DIL_3X3 = np.ones((3, 3), np.uint8)


def _gradient(p: np.ndarray) -> np.ndarray:
    """np.gradient of a 1-D profile (central differences inside, one-sided at the ends), without its overhead."""
    g = np.empty_like(p)
    g[1:-1] = 0.5 * (p[2:] - p[:-2])
    g[0], g[-1] = p[1] - p[0], p[-1] - p[-2]
    return g


def _downscale(img: np.ndarray, s: float) -> np.ndarray:
    """``img`` scaled by ``s`` < 1, anti-aliased: k x k pixel averages for the integer part of
    the ratio (INTER_AREA's fast path: a whole factor, the image trimmed to a multiple of it by
    at most k - 1 pixels at its right / bottom), then linear for the remaining factor in (1/2, 1].
    About 3x cheaper than INTER_AREA at the non-integer ratio, with the same pixel centres."""
    k = int(1.0 / s)
    if k >= 2:
        h, w = img.shape[0] // k, img.shape[1] // k
        img = cv2.resize(img[:h * k, :w * k], (w, h), interpolation=cv2.INTER_AREA)
        s *= k
    if s > 0.999:
        return img
    return cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)


def _median(a: np.ndarray) -> float:
    """Median of all of ``a`` (the upper middle element for an even count: a partition, no sort)."""
    v = a.ravel()
    k = v.size // 2
    return float(np.partition(v, k)[k])


def _spread(a: np.ndarray) -> float:
    """Robust spread (1.4826 MAD) of ``a``, floored so that a flat patch does not divide by 0."""
    return _med_spread(a)[1]


def _med_spread(a: np.ndarray) -> tuple[float, float]:
    """Median and robust spread (1.4826 MAD, floored) of ``a``."""
    m = _median(a)
    return m, 1.4826 * _median(np.abs(a - m)) + 1e-3


def _nose_like(cy: float, width: float, ley: float, U: float) -> bool:
    """A blob centred at height ``cy`` (work px), ``width`` wide, is a nostril / the nose base's
    shadow rather than lips: above the expected mouth centre ``ley`` by NOSTRIL_UP and narrower
    than NOSTRIL_W (``U`` = the face box width in work px)."""
    return cy < ley - NOSTRIL_UP * U and width < NOSTRIL_W * U


def _darker_than_neighbours(g: np.ndarray, k: int) -> np.ndarray:
    """Rows ``k .. -k`` of ``g`` (a grey profile or image): darker than both their neighbours
    ``k`` rows above and below by DARK_C of the lighter neighbour's brightness (the dark mouth
    line or cavity; a boolean array ``2 k`` rows shorter than ``g``)."""
    nb = np.minimum(g[:-2 * k], g[2 * k:])
    return (nb - g[k:-k]) > DARK_C * (nb + 1.0)


def _to_source(x0: int, y0: int, s: float, x: float, y: float) -> tuple[float, float]:
    """Work-image pixel ``(x, y)`` -> source pixels (the work image is the source crop at
    ``(x0, y0)`` scaled by ``s``, pixel centres aligned)."""
    return (x0 + (x + 0.5) / s - 0.5, y0 + (y + 0.5) / s - 0.5)


def _width_conf(width: float) -> float:
    """A mouth's confidence from its width in W: 4 x the width, capped at 1."""
    return float(max(0.0, min(1.0, width * 4.0)))


def _vertex(g: np.ndarray, i: int) -> float:
    """Sub-pixel position of the extremum of ``g`` at index ``i`` (parabola through 3 samples)."""
    if i <= 0 or i >= g.size - 1:
        return float(i)
    den = g[i - 1] - 2.0 * g[i] + g[i + 1]
    if abs(den) < 1e-9:
        return float(i)
    return i + min(0.5, max(-0.5, 0.5 * float(g[i - 1] - g[i + 1]) / float(den)))


class MouthDetector:
    def __init__(self, config: MouthConfig | None = None) -> None:
        self.cfg = config or MouthConfig()
        self.debug: dict[str, np.ndarray] = {}
        #: the last frame's mouth centre (source px), while the detections keep coming
        self._last: tuple[float, float, float, float] | None = None
        #: the last frame's top / bottom heights above / below the corners' line (W)
        self._heights: tuple[float, float] | None = None
        # OpenCV builds its 8-bit Lab tables on the first conversion (~50 ms): here, not in
        # the first tracked frame
        cv2.cvtColor(np.zeros((1, 1, 3), np.uint8), cv2.COLOR_BGR2LAB)

    def reset(self) -> None:
        """Forget the last mouth position and shape (a new source / face)."""
        self._last = None
        self._heights = None

    def turn(self, angle: float, centre: tuple[float, float]) -> None:
        """The images from now on are turned by ``angle`` radians about ``centre`` (the pipeline's
        upright frame for a tilted head): the last mouth (the search window's prior) turns with
        them; its corners' columns move with its centre.  (The heights are relative to the
        corners' line and stay.)"""
        if self._last is not None and angle:
            cx, cy, lx, rx = self._last
            nx, ny = turn_point(cx, cy, angle, centre)
            self._last = (nx, ny, lx + nx - cx, rx + nx - cx)

    def detect(self, frame: np.ndarray, roi: Rect, face: tuple[float, float, float, float],
               black: int | None = None) -> dict[str, PointObs]:
        """Outer lip points in ``frame`` for the face box ``face``, searched in ``roi``; ``black``:
        the frame's black level (:func:`black_level`; default: measured on ``frame``, which must
        then be the whole image, not the pipeline's upright canvas).

        The search window is centred on the face proportions' mouth centre, or on the last
        frame's mouth when that lies within FOLLOW_MAX of it: a fast head turn moves the
        mouth before the (smoothed) face box follows, and the window then goes with the
        mouth (beyond the ROI if need be, within the frame).  The window always spans both
        the last mouth (within FOLLOW_MAX) and the proportions' centre: the box's horizontal
        estimate of the mouth is off by up to ~0.1 W on a turned / fast-moving head and the
        last mouth is the better guess then, while on a fast turn back the box is with the
        mouth and the last mouth lags it (a window on either alone cut a corner).
        """
        fx, fy, fw, _ = face
        ex, ey = fx + EXPECT_DX * fw, fy + EXPECT_DY * fw
        bounds = roi
        other: float | None = None
        if self._last is not None:
            lx, rx_ = self._last[2], self._last[3]
            margin = FOLLOW_EDGE * fw
            near_edge = rx_ < ex - WIN_HALF_W * fw + margin or lx > ex + WIN_HALF_W * fw - margin
            if abs(self._last[0] - ex) < FOLLOW_MAX * fw:
                if near_edge:
                    other = ex
                    ex = self._last[0]
                    bounds = (0, 0, frame.shape[1], frame.shape[0])
                else:
                    other = self._last[0]
        out = self._detect(frame, roi, bounds, face, ex, ey, other, black)
        if out:
            cxm, cym = 0.5 * (out["mouth_l"].x + out["mouth_r"].x), 0.5 * (out["mouth_l"].y + out["mouth_r"].y)
            if self._last is not None and math.hypot(cxm - self._last[0], cym - self._last[1]) > FOLLOW_MAX * fw:
                self._heights = None  # a different mouth (another face, a re-detection): no history
            if "mouth_top" in out:
                out = self._rate_limit(out, fw)
            else:  # corners only (the mouth line without lip colour): no heights to limit
                self._heights = None
            self._last = (0.5 * (out["mouth_l"].x + out["mouth_r"].x), 0.5 * (out["mouth_l"].y + out["mouth_r"].y),
                          out["mouth_l"].x, out["mouth_r"].x)
        else:
            self._last = None
            self._heights = None
        return out

    def _rate_limit(self, out: dict[str, PointObs], fw: float) -> dict[str, PointObs]:
        """Top / bottom at most MAX_STEP (W) farther from / nearer to the corners' line than in
        the last frame: faster than a jaw moves between video frames is a wrong edge (the lip
        blob joined to the chin or the philtrum for a frame), not the lips."""
        ml, mr, top, bot = out["mouth_l"], out["mouth_r"], out["mouth_top"], out["mouth_bottom"]
        dx = ml.x - mr.x
        slope = (ml.y - mr.y) / dx if abs(dx) > 1e-6 else 0.0
        y_line = mr.y + slope * (top.x - mr.x)  # the corners' line at the top / bottom column
        h_top, h_bot = (y_line - top.y) / fw, (bot.y - y_line) / fw
        if self._heights is not None:
            step = MAX_STEP
            h_top = min(max(h_top, self._heights[0] - step), self._heights[0] + step)
            h_bot = min(max(h_bot, self._heights[1] - step), self._heights[1] + step)
            out = dict(out)
            out["mouth_top"] = PointObs(top.x, y_line - h_top * fw, top.conf)
            out["mouth_bottom"] = PointObs(bot.x, y_line + h_bot * fw, bot.conf)
        self._heights = (h_top, h_bot)
        return out

    def _detect(self, frame: np.ndarray, roi: Rect, bounds: Rect, face: tuple[float, float, float, float],
                ex_src: float, ey_src: float, other_x: float | None = None, black: int | None = None
                ) -> dict[str, PointObs]:
        rx, ry, rw, rh = roi
        if rw < 12 or rh < 12:
            return {}
        s = min(1.0, self.cfg.work_px / rw)
        # only the search window (and a 2-work-pixel margin for the blurs) is scaled and
        # transformed: ~40% of the ROI; the work scale is still the ROI's (work_px across it)
        fx, fy, fw, _ = face
        bx0, by0, bw_, bh_ = bounds
        pad = 2.0 / s
        lo_src = ex_src if other_x is None else min(ex_src, other_x)
        hi_src = ex_src if other_x is None else max(ex_src, other_x)
        # (within the frame too: a caller's ROI may reach beyond it)
        fh, fw_img = frame.shape[:2]
        x0 = int(max(bx0, 0, math.floor(lo_src - WIN_HALF_W * fw - pad)))
        x1 = int(min(bx0 + bw_, fw_img, math.ceil(hi_src + WIN_HALF_W * fw + pad)))
        y0 = int(max(by0, 0, math.floor(ey_src - WIN_UP * fw - pad)))
        y1 = int(min(by0 + bh_, fh, math.ceil(ey_src + WIN_DOWN * fw + pad)))
        if x1 - x0 < 12 or y1 - y0 < 12:
            return {}
        crop = frame[y0:y1, x0:x1]
        img = crop if s >= 1.0 else _downscale(crop, s)
        h, w = img.shape[:2]
        # geometry in work pixels
        U = fw * s
        ex, ey = (ex_src - x0) * s, (ey_src - y0) * s
        wx0 = int(max(0, (lo_src - x0) * s - WIN_HALF_W * U))
        wx1 = int(min(w, (hi_src - x0) * s + WIN_HALF_W * U + 1))
        wy0, wy1 = int(max(0, ey - WIN_UP * U)), int(min(h, ey + WIN_DOWN * U + 1))
        if wx1 - wx0 < 6 or wy1 - wy0 < 6:
            return {}
        # eq. 9's numerator (negated: lips high) and the brightness (its divisor and the grey
        # image of the mouth line) in one pass over the pixels
        num, fsum = cv2.split(cv2.transform(img.astype(np.float32), _EQ9_AND_SUM))
        # brightness and colour above the black level (a lifted black, i.e. low contrast, is
        # no lip colour and no lighter shading): eq. 9's numerator loses 0.5 b (its weights
        # sum to 0.5), the sum 3 b; the grey image is then the light above black, so the
        # dark line's / cavity's ratios to it are contrasts, not offsets
        blk = float(black_level(frame) if black is None else black)
        if blk > 0.0:
            num -= 0.5 * blk
            fsum -= 3.0 * blk
            np.maximum(fsum, 0.0, out=fsum)
        lip = num / (4.0 * (fsum + (EPS_FRAC * _median(fsum[wy0:wy1, wx0:wx1]) + 1.0)))
        lip = cv2.GaussianBlur(lip, (3, 3), 0)
        win = lip[wy0:wy1, wx0:wx1]
        med = _median(win)
        sig = 1.4826 * _median(np.abs(win - med)) + 1e-6
        z = (win - med) / sig
        zc = np.clip(z, -4.0, 8.0)
        z8 = ((zc + 4.0) * (255.0 / 12.0)).astype(np.uint8)
        level, _ = cv2.threshold(z8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        zt = float(level) * 12.0 / 255.0 - 4.0
        zt = min(max(zt, Z_LOW), Z_SEED)
        mask = (z > zt).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _OPEN_2X2)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:  # no lip colour at all (a grey image): the mouth line alone
            return self._line_mouth(fsum, wx0, wy0, wx1, wy1, ex - wx0, ey - wy0, U, x0, y0, s)
        seeds = np.zeros(n, bool)
        seeds[labels[z > Z_SEED]] = True
        if not seeds[1:].any():
            # pale lips around teeth (a teeth smile): no clearly-lip pixel, but teeth with lip
            # blobs right above and below them are a mouth
            seeds = self._teeth_seeds(img[wy0:wy1, wx0:wx1], labels, n, U)
        self.debug = {"z": z, "mask": mask, "win": np.array([wx0, wy0, wx1, wy1]), "img": img,
                      "gray": fsum, "origin": (x0, y0), "s": s}
        wh = (wy1 - wy0) * (wx1 - wx0)
        lex, ley = ex - wx0, ey - wy0
        # the last frame's mouth centre (window px): a blob on it is that mouth narrowed (a pucker),
        # not a nostril, however high the mouth sits on this face
        last = None if self._last is None else ((self._last[0] - x0) * s - wx0, (self._last[1] - y0) * s - wy0)
        best, best_cost = -1, np.inf
        # (plain Python numbers: a handful of components, numpy's per-element cost dominates)
        st, ce, sd = stats.tolist(), cents.tolist(), seeds.tolist()
        for k in range(1, n):
            bx, by, bw, bh, area = st[k]
            if not sd[k] or area < 0.01 * wh or bw < 0.08 * U:
                continue
            cx, cy = ce[k]
            if _nose_like(cy, bw, ley, U) and not (
                    last is not None and abs(cy - last[1]) < LAST_NEAR_Y * U and abs(cx - last[0]) < LAST_NEAR_X * U):
                continue
            cost = float(math.hypot((cx - lex) / U, (cy - ley) / U)) - 1.0 * area / wh
            if cost < best_cost:
                best, best_cost = k, cost
        if best < 0:
            if not any(sd[1:]):  # no lip-coloured seed and no teeth: the mouth line alone
                return self._line_mouth(fsum, wx0, wy0, wx1, wy1, lex, ley, U, x0, y0, s)
            return {}
        bx, by, bw, bh, _ = st[best]
        keep = [best]
        for k in range(1, n):
            if k == best or not sd[k] or st[k][4] < 0.005 * wh:
                continue
            cx, cy, cw, ch, _ = st[k]
            overlap = min(bx + bw, cx + cw) - max(bx, cx)
            gap = max(by - (cy + ch), cy - (by + bh))
            above_nose = cy + ch < by and _nose_like(ce[k][1], cw, ley, U)
            if overlap > 0.4 * min(bw, cw) and gap < 0.08 * U and not above_nose:
                keep.append(k)
        lut = np.zeros(n, bool)  # label -> kept (a table lookup, not np.isin's sort)
        lut[keep] = True
        sel = lut[labels]
        ys, xs = np.nonzero(sel)
        allp = np.stack([xs + wx0, ys + wy0], axis=1).astype(np.float64)
        # the hull of the lip pixels is the hull of each row's two extreme pixels (far fewer)
        rows = np.nonzero(sel.any(axis=1))[0]
        sr = sel[rows]
        xl = np.argmax(sr, axis=1)
        xr = sr.shape[1] - 1 - np.argmax(sr[:, ::-1], axis=1)
        ext = np.concatenate([np.stack([xl, rows], 1), np.stack([xr, rows], 1)]) + (wx0, wy0)
        hull = cv2.convexHull(ext.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        if len(hull) < 3:
            return {}
        left, right = self._extremes(allp)
        midx = 0.5 * (left[0] + right[0])
        ytop, ybot = self._hull_column(hull, midx)
        if ytop is None or ybot is None:
            return {}

        # edge maps in skin spreads of the window: a* (red-green) for the lower lip's outer edge
        # (eq. 9 divides by the brightness, so the shadow under a pale lower lip reads as lip;
        # a* does not), a* minus lightness for the upper lip's (red and facing down, shaded)
        # (the window's rows only, with one row of context each side for the 3x3 blur)
        r0, r1 = max(0, wy0 - 1), min(h, wy1 + 1)
        lab = cv2.GaussianBlur(cv2.cvtColor(img[r0:r1], cv2.COLOR_BGR2LAB).astype(np.float32), (3, 3), 0)
        red, light = lab[wy0 - r0:wy1 - r0, :, 1], lab[wy0 - r0:wy1 - r0, :, 0]
        # in skin spreads (from every other row and column of the window: a quarter of the
        # work); only the edge search's column band is ever scaled (_edges)
        l_skin, s_light = _med_spread(light[::2, wx0:wx1:2])
        maps = (red, 1.0 / _spread(red[::2, wx0:wx1:2]), light, 1.0 / s_light)
        teeth = self._teeth_rows(lab[wy0 - r0:wy1 - r0], sel, midx, wx0, wx1)
        # the dark cavity of an open mouth is interior too, whatever its hue (a dark-red one
        # reads as lip colour): middle-column rows (median over the teeth columns) darker than
        # CAVITY_DARK of the lips' median brightness
        gw = fsum[wy0:wy1, wx0:wx1]
        g_lip = _median(gw[sel]) if sel.any() else _median(gw)
        c = int(round(midx)) - wx0
        gm = gw[:, max(0, c - TEETH_COLS):c + TEETH_COLS + 1]
        kk = gm.shape[1] // 2
        teeth = teeth | (np.partition(gm, kk, axis=1)[:, kk] < CAVITY_DARK * g_lip)
        ytop, ybot = self._edges(maps, z, midx, ytop, ybot, wx0, wy0, U, teeth, fsum[wy0:wy1], l_skin,
                                 0.5 * (left[1] + right[1]))
        near = np.abs(allp[:, 1] - 0.5 * (ytop + ybot)) < CORNER_BAND * U + 0.5 * max(0.0, ybot - ytop) * 0.5
        if near.sum() >= 6:
            band = allp[near]
            lo, hi = self._extreme_idx(band[:, 0])
            left = self._subpixel_x(z, zt, band[lo], -1, wx0, wy0)
            right = self._subpixel_x(z, zt, band[hi], 1, wx0, wy0)

        gray = cv2.GaussianBlur(fsum, (3, 3), 0)
        left, right = self._dark_extend(gray, z, left, right, ytop, ybot, wx0, wy0, wx1, U)
        left, right = self._corners_on_line(gray, left, right, CORNER_BAND * U)

        width = (right[0] - left[0]) / U
        # top / bottom x: the lip's midline, from the final corners (the profile's column midx
        # came from the blob's extremes, which a joined cheek patch can pull aside) and the lower
        # lip's lowest point between them (_lower_lip_midline).  With the head turned, the
        # corners' midpoint lags the midline (the lips bulge forward, the corners lie back); the
        # lowest point stays on it but is a noisier measurement (the mask's lower edge): half
        # way between the two.  The least-squares weights of the three estimates (the lip area's
        # centroid the third), fitted on the dev clips and on the 27 unseen faces separately, are
        # near (0.5, 0, 0.5) on both.  The error of the top / bottom along the lips, rms: dev
        # 0.047 -> 0.043 IPD, unseen 0.130 -> 0.119 against the rule before (half way between
        # the corners' midpoint and the centroid).  Without a lowest point: that rule.
        cx = 0.5 * (left[0] + right[0])
        low = self._lower_lip_midline(sel, wx0, wy0, left, right, U)
        if low is not None:
            cx = 0.5 * (cx + low)
        else:
            inside = (allp[:, 0] > left[0]) & (allp[:, 0] < right[0])
            n_in = int(np.count_nonzero(inside))
            if n_in > 5:
                cx = 0.5 * (cx + float(allp[inside, 0].sum()) / n_in)
        conf = _width_conf(width)
        out = {
            "mouth_r": PointObs(*_to_source(x0, y0, s, *left), conf),   # actor's right = image left
            "mouth_l": PointObs(*_to_source(x0, y0, s, *right), conf),
            "mouth_top": PointObs(*_to_source(x0, y0, s, cx, ytop), conf),
            "mouth_bottom": PointObs(*_to_source(x0, y0, s, cx, ybot), conf),
        }
        return out

    @staticmethod
    def _lower_lip_midline(sel: np.ndarray, wx0: int, wy0: int, left: np.ndarray, right: np.ndarray,
                           U: float) -> float | None:
        """The x (work pixels) of the lower lip's lowest point below the corners' line, or None.

        A head turn (yaw) moves no point up or down, so the lowest point of a lower lip, which
        is the face's midline on a symmetric lip, stays the midline point, while the corners'
        midpoint lags it (the corners lie back) and the lip area's centroid overshoots it (the
        near half shows more lip).  The columns within ``LOW_TOL`` (W) of the lowest are
        weighted by how far within, so a lip bottom flat to about two mask rows gives the middle
        of its flat part.  (A flat stretch, unlike a lowest point, is squeezed by the turn on
        one side, but the mask's rows step along a sloped or tilted lip edge: one pixel instead
        of two gained on the unseen faces and lost on the tilted robustness rows.)  Only the
        middle ``LOW_FRAC`` of the corners' span counts (a corner drooping into a crease is no
        midline).  ``sel``: the lip mask of the window whose origin is (wx0, wy0); ``left`` /
        ``right``: the corners, in work pixels; ``U``: the face width, in work pixels.
        """
        lx, ly, rx, ry = float(left[0]), float(left[1]), float(right[0]), float(right[1])
        wl = rx - lx
        # the window columns between the corners (a corner may lie a little beyond the window)
        a, b = max(0, math.ceil(lx) - wx0), min(sel.shape[1] - 1, math.floor(rx) - wx0)
        if b - a < 8:
            return None
        col = sel[::-1, a:b + 1]                              # flipped: argmax is the lowest lip row
        n = col.shape[1]
        cols = np.arange(n)
        low = col.argmax(axis=0)
        # the lowest lip pixel's depth below the corners' line
        depth = (sel.shape[0] - 1 + wy0 - ly) - low - (ry - ly) / wl * (cols + (a + wx0 - lx))
        depth[~col[low, cols]] = -np.inf                      # (argmax of an empty column: a row without lip)
        depth = (depth[:-2] + depth[1:-1] + depth[2:]) / 3.0  # columns a+1 .. b-1 (an empty one spoils its 3)
        x_first = a + wx0 + 1
        c, half = 0.5 * (lx + rx) - x_first, 0.5 * LOW_FRAC * wl
        i0, i1 = max(0, math.ceil(c - half)), min(n - 3, math.floor(c + half))
        if i1 < i0:
            return None
        d = depth[i0:i1 + 1]
        dm = float(d.max())
        if not math.isfinite(dm):
            return None
        w = d - (dm - LOW_TOL * U)
        np.maximum(w, 0.0, out=w)
        tot = float(w.sum())
        return float(w @ np.arange(i0, i1 + 1)) / tot + x_first if tot > 0 else None

    @staticmethod
    def _extreme_idx(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the 3 smallest and the 3 largest of ``x`` (>= 6 values; a partition, no sort)."""
        n = x.size
        part = np.argpartition(x, (2, n - 3))
        return part[:3], part[n - 3:]

    @classmethod
    def _extremes(cls, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean of the 3 leftmost and of the 3 rightmost points (the blob's crude corners)."""
        if len(pts) < 6:
            order = np.argsort(pts[:, 0])
            a, b = pts[order[:3]], pts[order[-3:]]
            return a.sum(axis=0) / len(a), b.sum(axis=0) / len(b)
        lo, hi = cls._extreme_idx(pts[:, 0])
        return pts[lo].sum(axis=0) / 3.0, pts[hi].sum(axis=0) / 3.0  # (sums: mean() costs more per call)

    @staticmethod
    def _edges(maps: tuple[np.ndarray, float, np.ndarray, float], z: np.ndarray, midx: float, ytop: float,
               ybot: float, wx0: int, wy0: int, U: float, teeth: np.ndarray | None = None,
               gray: np.ndarray | None = None, l_skin: float | None = None,
               corner_y: float | None = None) -> tuple[float, float]:
        """Outer lip edges on the vertical profile of the colour map through the mouth middle.

        ``maps`` = (a*, 1 / its skin spread, L, 1 / its skin spread) over the window's rows:
        the bottom edge is searched on a*, the top on a* minus L (both in skin spreads).

        The hull's top/bottom only bracket the lips (a pale philtrum or a flushed chin can join
        the lip blob); the lip boundary itself is a colour edge near each: skin->lip (rising)
        above the mouth, lip->skin (falling) below it.  Teeth and the dark gap of an open mouth
        are inside the mouth (their colour is below the skin's, ``z < 0``): the top is searched
        above that interior run, the bottom below it, and of the strong edges the outermost
        one wins (the lip->teeth edge is often the strongest) among those with lip colour
        all the way between them and the interior.
        """
        red, i_red, light, i_light = maps
        w = red.shape[1]
        half = max(1, int(round(EDGE_BAND * U)))
        c0, c1 = max(0, int(round(midx)) - half), min(w, int(round(midx)) + half + 1)
        if red.shape[0] < 5 or c1 <= c0:
            return ytop, ybot
        inv_n = 1.0 / (c1 - c0)  # (band means as sums: numpy's mean() costs more per call)
        p_red = red[:, c0:c1].sum(axis=1) * (inv_n * i_red)
        p_light = light[:, c0:c1].sum(axis=1) * inv_n
        prof = p_red - p_light * i_light
        grad = _gradient(prof)
        grad_b = _gradient(p_red)
        mid = 0.5 * (ytop + ybot) - wy0
        reach = EDGE_REACH * U
        ys = np.arange(prof.size, dtype=np.float64)
        top_end, bot_start = mid, mid
        found = False
        zc0, zc1 = max(0, c0 - wx0), min(z.shape[1], c1 - wx0)
        if zc1 > zc0:
            zp = z[:, zc0:zc1].sum(axis=1) * (1.0 / (zc1 - zc0))
            idx = np.nonzero((ys > ytop - wy0) & (ys < ybot - wy0) & (zp < 0.0))[0]
            if idx.size:
                brk = np.nonzero(np.diff(idx) > 1)[0]
                starts, ends = np.r_[idx[0], idx[brk + 1]], np.r_[idx[brk], idx[-1]]
                dist = np.maximum(0.0, np.maximum(starts - mid, mid - ends))
                k = int(np.argmin(dist))
                if dist[k] <= INTERIOR_REACH * U and zp[starts[k]:ends[k] + 1].min() < -INTERIOR_Z:
                    top_end, bot_start = float(starts[k]), float(ends[k])
                    found = True
            # teeth (bright, low chroma) and the dark gap of a wide-open mouth are far from the
            # middle line when a tongue fills the middle, and the upper teeth often split the
            # upper lip off the blob: every row clearly below the skin's colour (z < -Z_LOW,
            # the lip threshold's bound mirrored) within the lips' reach of the hull is interior
            # too, the interior spans them all and the lip edges are searched beyond them
            deep = np.nonzero((ys > ytop - wy0 - reach) & (ys < ybot - wy0 + reach) & (zp < -Z_LOW))[0]
            # ... with the lower lip below them: such rows at the bottom of the blob with no lip
            # colour within the lips' reach under them are the skin under a flushed chin that
            # joined the blob, and taking them for the interior put the bottom on the chin
            if deep.size:
                deep = MouthDetector._with_lip_below(deep, zp, int(math.ceil(reach)))
            if deep.size:
                top_end, bot_start = min(top_end, float(deep[0])), max(bot_start, float(deep[-1]))
                ytop, ybot = min(ytop, wy0 + float(deep[0])), max(ybot, wy0 + float(deep[-1]))
                found = True
        if teeth is not None:
            # teeth (bright, low chroma) are interior: the upper lip's outer edge lies above
            # the band, the lower lip's below it (a red tongue between is interior too)
            tt = np.nonzero(teeth & (ys > ytop - wy0 - reach) & (ys < ybot - wy0 + reach))[0]
            if tt.size and zc1 > zc0 and tt[-1] > ybot - wy0:
                # teeth below the lip blob have the lower lip below them: lit skin under a dark
                # (pursed) lower lip, brighter than the lips and paler than the skin, has skin
                e = int(tt[-1]) + 1
                if not (zp[e:e + int(reach) + 1] > Z_LOW).any():
                    tt = tt[tt <= ybot - wy0]
            if tt.size:
                top_end, bot_start = min(top_end, float(tt[0])), max(bot_start, float(tt[-1]))
                ytop, ybot = min(ytop, wy0 + float(tt[0])), max(ybot, wy0 + float(tt[-1]))
                found = True
        line = None
        if gray is not None:
            # the dark line between closed lips (a thin valley of the grey profile) is interior
            # too: its upper wall (DARK_K rows, the valley test's reach) is a strong rise of a*
            # minus lightness that outdoes a pale upper lip's outer edge, so the top is searched
            # above the wall
            gp = gray[:, c0:c1].sum(axis=1) * inv_n
            line = MouthDetector._line_start(gp, ytop - wy0, ybot - wy0, mid, INTERIOR_REACH * U)
            if line is None and not found and corner_y is not None:
                # the hull's middle is far from the line when a flushed chin joined the lip blob:
                # the blob's corners (where the lips meet) still lie by the line
                line = MouthDetector._line_start(gp, ytop - wy0, ybot - wy0, corner_y - wy0, INTERIOR_REACH * U)
            if line is not None:
                if not found:
                    # no other interior: the lower lip starts below the line (the hull's middle
                    # lies lower when a flushed chin joined the blob)
                    bot_start = min(bot_start, line + DARK_K)
                top_end = min(top_end, line - DARK_K)
                # ... and it is the mouth interior for the lip colour check too: with no other
                # interior (a closed mouth whose hull also took the nose base's shade, so the
                # hull's middle is far from any row below the skin's colour), an edge with
                # skin between it and the line is a philtrum / nose structure
                found = True
        peak = np.zeros(prof.size, bool)
        peak[1:-1] = (grad[1:-1] >= grad[:-2]) & (grad[1:-1] >= grad[2:])
        trough = np.zeros(prof.size, bool)
        trough[1:-1] = (grad_b[1:-1] <= grad_b[:-2]) & (grad_b[1:-1] <= grad_b[2:])
        if zc1 > zc0:
            # the outer boundary has lip (z >= 0) all the way from it to the interior: an edge
            # with skin between it and the mouth is a philtrum / chin structure, not the lip
            cs = np.cumsum(zp < 0.0)
            yi = ys.astype(np.intp)
            te, bs = int(top_end), min(int(bot_start), prof.size - 1)
            if not found:  # no interior: the lip blob itself (hull top / bottom) is the lip
                te, bs = max(0, int(ytop - wy0)), min(max(0, int(ybot - wy0)), prof.size - 1)
            peak &= cs[max(te - 1, 0)] - cs[np.minimum(yi + 1, prof.size - 1)] <= 0
            trough &= cs[np.maximum(yi - 2, 0)] - cs[bs] <= 0
        up = (ys >= ytop - wy0 - reach) & (ys <= top_end)
        dn = (ys >= bot_start) & (ys <= ybot - wy0 + reach)
        if found:
            # the lower lip is at most LOWER_LIP_MAX thick below the mouth's interior (or the
            # line between closed lips): an edge farther down is the chin's, whatever joined
            # the lip blob
            dn &= ys <= bot_start + LOWER_LIP_MAX * U
        if up.any():
            cand = up & peak & (grad >= EDGE_MIN) & (grad >= OUTER_FRAC * grad[up].max())
            ytop = wy0 + _vertex(grad, int(ys[cand][0] if cand.any() else ys[up][np.argmax(grad[up])]))
        if dn.any():
            cand = dn & trough & (grad_b <= -EDGE_MIN) & (grad_b <= OUTER_FRAC * grad_b[dn].min())
            ybot = wy0 + _vertex(grad_b, int(ys[cand][-1] if cand.any() else ys[dn][np.argmin(grad_b[dn])]))
            if l_skin is not None:
                # a dark lower lip (pursed, or dark lip colour) ends where the lightness rises to
                # the skin's: a* barely falls there and its outermost fall is the chin's flush
                s0 = int(math.ceil(bot_start if line is None else max(bot_start, line + 1))) + DARK_K
                yb = MouthDetector._dark_lip_bottom(grad, p_red, p_light, l_skin,
                                                    i_light, s0, int(ybot - wy0))
                if yb is not None:
                    ybot = wy0 + yb
        return ytop, ybot

    @staticmethod
    def _with_lip_below(rows: np.ndarray, zp: np.ndarray, reach: int) -> np.ndarray:
        """``rows`` (ascending) without its lowest ones that have no lip colour (``zp`` above
        Z_LOW, the lip threshold's lower bound) within ``reach`` rows below them."""
        lip = np.flatnonzero(zp > Z_LOW)
        n = rows.size
        while n and not ((lip > rows[n - 1]) & (lip <= rows[n - 1] + reach)).any():
            n -= 1
        return rows[:n]

    @staticmethod
    def _dark_lip_bottom(grad: np.ndarray, p_red: np.ndarray, pl: np.ndarray, l_skin: float, i_light: float,
                         s0: int, yb: int) -> float | None:
        """The outer edge of a dark lower lip, or None.

        ``grad`` is the gradient of a* minus lightness (in skin spreads) over the rows, ``p_red``
        a* in skin spreads, ``pl`` the lightness; ``s0`` the first row below the mouth interior
        (and its wall), ``yb`` the a* edge's row.  When the rows from ``s0`` on are darker than
        the skin (by more than LIP_DARK spreads), the lip ends at the strongest fall of a* minus
        lightness (lightness rising to the skin's) within that dark run or one row past it,
        above the a* edge; not when a redder band follows below it (that is the lower lip, and
        the dark run a tongue / the mouth's shade above it).
        """
        if s0 < 0 or s0 >= yb - 1:
            return None
        dark = (l_skin - pl[s0:yb]) * i_light > LIP_DARK
        if not dark[0]:
            return None
        nd = np.nonzero(~dark)[0]
        e = s0 + (int(nd[0]) if nd.size else yb - s0)
        stop = min(e + 1, yb - 1)
        if stop <= s0:
            return None
        j = s0 + int(np.argmin(grad[s0:stop]))
        if grad[j] > -EDGE_MIN or float(p_red[j + 1:yb + 1].max()) > float(p_red[s0:j + 1].max()):
            return None
        return _vertex(grad, j)

    @staticmethod
    def _teeth_seeds(win: np.ndarray, labels: np.ndarray, n: int, U: float) -> np.ndarray:
        """Lip blobs (``labels`` of the window ``win``) seeded by teeth between them.

        Teeth: pixels brighter than the window's median lightness by TEETH_L spreads with chroma
        below its median by TEETH_C spreads (the skin statistics of _teeth_rows); at least
        0.08 W of columns of them.  The blobs touching them from above (within DARK_K + 1 rows)
        and those touching them from below are seeded, when there are both.
        """
        seeds = np.zeros(n, bool)
        lab = cv2.cvtColor(win, cv2.COLOR_BGR2LAB).astype(np.float32)
        light = lab[:, :, 0]
        chroma = np.hypot(lab[:, :, 1] - 128.0, lab[:, :, 2] - 128.0)
        l_med, l_sp = _med_spread(light[::2, ::2])
        c_med, c_sp = _med_spread(chroma[::2, ::2])
        teeth = (light > l_med + TEETH_L * l_sp) & (chroma < c_med - TEETH_C * c_sp)
        if int(teeth.any(axis=0).sum()) < 0.08 * U:
            return seeds
        above, below = np.zeros(n, bool), np.zeros(n, bool)
        h = teeth.shape[0]
        for d in range(1, DARK_K + 2):
            above[labels[:h - d][teeth[d:]]] = True   # the pixel d rows above a teeth pixel
            below[labels[d:][teeth[:h - d]]] = True   # the pixel d rows below
        above[0] = below[0] = False
        if above.any() and below.any():
            seeds = above | below
        return seeds

    @staticmethod
    def _line_start(gp: np.ndarray, lo: float, hi: float, mid: float, reach: float) -> float | None:
        """First row of the dark mouth line on the grey profile ``gp`` (rows darker than both
        neighbours DARK_K rows away by DARK_C), the run of such rows between ``lo`` and ``hi``
        nearest ``mid`` and within ``reach`` of it; None without one."""
        k = DARK_K
        if gp.size <= 2 * k:
            return None
        runs: list[list[int]] = []  # (a handful of rows: plain Python beats numpy's per-call cost)
        for y in (np.flatnonzero(_darker_than_neighbours(gp, k)) + k).tolist():
            if lo < y < hi:
                if runs and y == runs[-1][1] + 1:
                    runs[-1][1] = y
                else:
                    runs.append([y, y])
        best, best_d = None, reach
        for y0, y1 in runs:
            d = max(0.0, y0 - mid, mid - y1)
            if d <= best_d and (best is None or d < best_d):
                best, best_d = float(y0), d
        return best

    @staticmethod
    def _teeth_rows(lab: np.ndarray, sel: np.ndarray, midx: float, wx0: int, wx1: int) -> np.ndarray:
        """Rows of the window whose middle columns show teeth: much brighter than the lips, chroma below the skin's.

        ``lab`` is the window's rows (all columns), ``sel`` the lip blob mask of the window.
        The median over the middle columns (TEETH_COLS each side) is robust to one dark gap.
        """
        win = lab[:, wx0:wx1]
        sub = win[::2, ::2]  # skin statistics from a quarter of the window
        s_l = _spread(sub[:, :, 0])
        chroma_sub = np.hypot(sub[:, :, 1] - 128.0, sub[:, :, 2] - 128.0)
        c_skin, s_c = _med_spread(chroma_sub)
        l_lip = _median(win[:, :, 0][sel]) if sel.any() else _median(sub[:, :, 0])
        c = int(round(midx)) - wx0
        mc = win[:, max(0, c - TEETH_COLS):min(win.shape[1], c + TEETH_COLS + 1)]
        k = mc.shape[1] // 2  # (middle column of the band: a partition per row, no full median)
        lp = np.partition(mc[:, :, 0], k, axis=1)[:, k]
        cp = np.partition(np.hypot(mc[:, :, 1] - 128.0, mc[:, :, 2] - 128.0), k, axis=1)[:, k]
        return (lp > l_lip + TEETH_L * s_l) & (cp < c_skin - TEETH_C * s_c)

    @staticmethod
    def _subpixel_x(z: np.ndarray, zt: float, ext: np.ndarray, step: int, wx0: int, wy0: int
                    ) -> np.ndarray:
        """Centroid of the extreme lip pixels ``ext`` with each x moved to the threshold crossing.

        The lip's edge lies where the colour map crosses the blob threshold between the
        outermost lip pixel and its outward neighbour (linear interpolation, at most one pixel
        out); integer extreme pixels would quantise the mouth width to a pixel (~0.03 IPD).
        """
        zw = z.shape[1]
        shift = 0.0
        for x, y in ext.tolist():  # three pixels: scalar arithmetic beats numpy here
            xi, yi = int(x) - wx0, int(y) - wy0
            xo = min(max(xi + step, 0), zw - 1)
            if xo != xi:
                a, b = float(z[yi, xi]), float(z[yi, xo])
                shift += min(1.0, max(0.0, (a - zt) / max(a - b, 1e-6)))
        out = ext.astype(np.float64).sum(axis=0) / len(ext)
        out[0] += step * shift / len(ext)
        return out

    @staticmethod
    def _dark_extend(gray: np.ndarray, z: np.ndarray, left: np.ndarray, right: np.ndarray, ytop: float,
                     ybot: float, wx0: int, wy0: int, wx1: int, U: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Corners moved to the ends of the dark mouth line / cavity (where the lips meet).

        Out by at most DARK_REACH; in (to the line's end) only when the line spans DARK_SPAN
        of the corners' distance and the colour corner lies more than DARK_REACH beyond it.
        The dark pixels' components are joined across one-pixel gaps (labels of the 3 x 3
        dilated map, kept on the dark pixels only).  Teeth or a dark cavity in the mouth do not
        stop the pull: the broken line they leave ended inside the corners (the pull then
        shrank teeth smiles), but joined across its gaps it reaches them.
        """
        h = gray.shape[0]
        k = DARK_K
        r0, r1 = max(k, int(math.floor(ytop)) - 1), min(h - k, int(math.ceil(ybot)) + 2)
        if r1 - r0 < 2:
            return left, right
        g = gray[r0 - k:r1 + k, wx0:wx1]
        dark = _darker_than_neighbours(g, k)
        # the lips meet at the corner: lip colour on the line or beside it (a skin crease that
        # continues the mouth line has skin on both sides)
        zr = z[max(0, r0 - k - wy0):r1 + k - wy0]
        if zr.shape[0] == r1 - r0 + 2 * k:
            zn = np.maximum(np.maximum(zr[:-2 * k], zr[2 * k:]), zr[k:-k])
            dark &= zn > DARK_Z
        dark = dark.astype(np.uint8)
        # components joined across one-pixel gaps (the line breaks at a tooth's edge or in
        # noise, and a teeth smile's dark corners continue the cavity past such a gap); the
        # corners are still taken from the dark pixels themselves
        n, lab, st, _ = cv2.connectedComponentsWithStats(cv2.dilate(dark, _DIL_3X3), connectivity=8)
        lab *= dark
        if n <= 1:
            return left, right
        lx, rx = float(left[0]) - wx0, float(right[0]) - wx0
        ok = np.zeros(n, bool)
        ok[1:] = (st[1:, 0] < rx) & (st[1:, 0] + st[1:, 2] > lx)
        if not ok[1:].any():
            return left, right
        ys, xs = np.nonzero(ok[lab])
        reach = DARK_REACH * U
        out = []
        # a mouth line spanning DARK_SPAN of the colour corners' distance also bounds them: a
        # colour corner more than the reach beyond its end is a joined cheek / skin patch, and
        # goes back to the line's end
        span_ok = xs.size >= 3 and (xs.max() - xs.min()) >= DARK_SPAN * (rx - lx)
        for p, sel, sgn in ((left, (xs < lx) & (xs >= lx - reach), -1), (right, (xs > rx) & (xs <= rx + reach), 1)):
            if sel.any():
                px, py = xs[sel], ys[sel]
                o = np.argsort(sgn * px)[-3:]
                out.append(np.array([float(px[o].sum()) / o.size + wx0, float(py[o].sum()) / o.size + r0]))
            elif span_ok:
                o = np.argsort(sgn * xs)[-3:]
                ex_ = float(xs[o].sum()) / o.size
                cx_ = lx if sgn < 0 else rx
                if sgn * (cx_ - ex_) > reach:
                    out.append(np.array([ex_ + wx0, float(ys[o].sum()) / o.size + r0]))
                else:
                    out.append(p)
            else:
                out.append(p)
        return out[0], out[1]

    @classmethod
    def _line_mouth(cls, fsum: np.ndarray, wx0: int, wy0: int, wx1: int, wy1: int, lex: float, ley: float,
                    U: float, x0: int, y0: int, s: float) -> dict[str, PointObs]:
        """The corners from the dark mouth line alone, when the window holds no lip colour (a
        monochrome camera, a grey image, lips as pale as the skin): the ends of the widest dark
        line (darker than both neighbours DARK_K rows above and below, as in :meth:`_dark_extend`)
        at least LINE_MIN_W wide, flat (at most LINE_MAX_ASPECT as tall as wide), centred within
        LINE_MAX_DX of the expected mouth centre across the face and not nostril-like, nearest
        the expected centre.  Top and bottom need the lip colour's edges and are not reported;
        the confidence is half the colour mouth's.  ``fsum``: the work image's brightness;
        ``lex``, ``ley``: the expected centre in window pixels."""
        g = cv2.GaussianBlur(fsum, (3, 3), 0)
        k = DARK_K
        r0, r1 = max(k, wy0), min(g.shape[0] - k, wy1)
        if r1 - r0 < 3:
            return {}
        dark = _darker_than_neighbours(g[r0 - k:r1 + k, wx0:wx1], k).astype(np.uint8)
        n, lab, stats, cents = cv2.connectedComponentsWithStats(cv2.dilate(dark, _DIL_3X3), connectivity=8)
        best, best_cost = -1, math.inf
        for i, ((bx, _by, bw, bh, _area), (cx, cy)) in enumerate(zip(stats.tolist(), cents.tolist())):
            if i == 0 or bw < LINE_MIN_W * U or bh > LINE_MAX_ASPECT * bw:
                continue
            cy += r0 - wy0  # window rows
            if abs(bx + 0.5 * bw - lex) > LINE_MAX_DX * U or _nose_like(cy, bw, ley, U):
                continue
            cost = math.hypot((cx - lex) / U, (cy - ley) / U) - bw / U
            if cost < best_cost:
                best, best_cost = i, cost
        if best < 0:
            return {}
        ys, xs = np.nonzero((lab == best) & (dark > 0))
        if xs.size < 6:
            return {}
        left, right = cls._extremes(np.stack([xs + wx0, ys + r0], axis=1).astype(np.float64))
        conf = 0.5 * _width_conf((right[0] - left[0]) / U)
        return {"mouth_r": PointObs(*_to_source(x0, y0, s, *left), conf),
                "mouth_l": PointObs(*_to_source(x0, y0, s, *right), conf)}

    @staticmethod
    def _corners_on_line(gray: np.ndarray, left: np.ndarray, right: np.ndarray, band: float
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Corner heights from the dark mouth line (the valley between the lips).

        The extreme lip pixels give the corners' x well, but their y follows whichever lip is
        redder there; the mouth line, the darkest row of the grey image on the corner's column
        within ``band`` of the line through the two corners (so head roll is followed), is
        where the lips meet, open or closed.  Only a minimum inside the band counts.
        """
        h, w = gray.shape
        b = int(band)
        out = []
        for p in (left, right):
            col = min(max(int(round(float(p[0]))), 0), w - 1)
            yc = int(round(float(p[1])))
            lo, hi = max(0, yc - b), min(h, yc + b + 1)
            vals = gray[lo:hi, col]
            k = int(np.argmin(vals)) if vals.size else 0
            # a minimum at the band's end (or the image's) is shading, not the mouth line: keep
            # the lip's y
            y = lo + _vertex(vals, k) if 0 < k < vals.size - 1 else float(p[1])
            out.append(np.array([p[0], y]))
        return out[0], out[1]

    @staticmethod
    def _hull_column(hull: np.ndarray, x: float) -> tuple[float | None, float | None]:
        """Top and bottom y where the vertical line at ``x`` crosses the hull polygon."""
        pts = hull.tolist()  # a few dozen vertices: plain floats beat numpy's per-call cost
        ys = []
        for (ax, ay), (bx, by) in zip(pts, pts[1:] + pts[:1]):
            if ax != bx and (ax - x) * (bx - x) <= 0:
                ys.append(ay + (x - ax) * (by - ay) / (bx - ax))
        if len(ys) < 2:
            return None, None
        return min(ys), max(ys)
