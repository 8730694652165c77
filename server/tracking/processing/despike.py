"""A lip edge or a brow that is wrong for one frame, taken out of a raw track: the shape over three frames.

The marker-less mouth detector (``server/tracking/mouth.py``) picks one colour edge per lip and
the lip colour's extremes for the corners, frame by frame.  On some frames it takes a wrong edge
for that frame alone: the chin's flush joined to the lower lip, the philtrum above the upper one,
a cheek patch beside a corner.  Such a point is off by 0.1-0.4 inter-pupil distances and right
again in the next frame.  Measured on the development clips (raw detections against the
reference), 4-8 % of the frames of lp_d12 and lp_d18 have a top or bottom more than 0.08 IPD
off, and 10-50 % under a colour cast or another tone curve (``bench/bench_robustness.py``'s warm,
gamma0.6 and gamma1.6 rows).  The post-processing's low-pass cannot remove such a spike: it
spreads it over the neighbouring frames.

When the next frame is known (offline ``track`` and the live server's ``--lookahead``, in
:class:`~server.tracking.offline.TwoWaySmoother`; ``ProcessingConfig.mouth_despike``),
:func:`despike_mouth` puts each of the mouth's four points at its offset from the corners'
midpoint, taken as the median over the frame and its two neighbours (x and y apart, within
``TOLERANCE_W`` of the frame's own), from the frame's own midpoint:

* the midpoint itself is the frame's: head motion, which moves the whole mouth, is not delayed
  or mixed between frames (a median of the points themselves cost r gaze on 20 of the 20
  robustness rows, through the head-motion estimate);
* a shape that changes steadily over the three frames (the mouth opening) is the middle
  frame's, unchanged; only an offset outside its two neighbours' range by more than
  ``TOLERANCE_W`` (the detector's own frame-to-frame noise) moves, to that distance from the
  nearer of them.  So a real peak of the lips' motion loses at most what stands out of its two
  neighbours beyond that (at 25-30 fps a frame is 33-40 ms, and the mouth's 3-5 Hz low-pass,
  ``mouth_min_cutoff`` / ``mouth_open_min_cutoff``, smooths such a peak anyway).  Measured on
  the dev clips (offline ``track``): the range of mouth_open (2.5-97.5 %) and its regression
  slope on the reference's are unchanged on all four, the frame-to-frame motion of the ones that
  moved more than the reference's came down (lp_d3 1.15 -> 0.88, lp_d18 1.23 -> 1.05 of the
  reference's), the clean lp_d0's stayed (0.78).

Marker mode is left alone: a marker's ellipse centre does not jump between edges, and there the
median only clipped the peaks (markers r mouth_open 0.9961 -> 0.9951 on 20 of 20 rows).

:func:`despike_brows` does the same for the brows, their offsets taken from the pupils' midpoint
(the brow raise is the brow's height above its pupil), when both pupils are vouched for in all
three frames (``ProcessingConfig.brow_despike``).

Pure: results in, a result out; no state.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import replace

from ..result import PointObs, TrackResult

#: a point's offset may differ from the median of the three by this much (face box widths, ~0.02
#: IPD: the mouth detector's frame-to-frame noise on a still mouth, 0.018 / 0.026 IPD in x / y)
#: before it is clipped: a real peak of the lips' motion that stands out of its two neighbours by
#: less is left alone, a wrong edge (0.1-0.4 IPD) is brought back to within it.  On the 20
#: robustness rows 0.01 scored as the plain median (r mouth_open 0.9407 / 0.9404, 0.9400 at 0.02)
#: and kept the clean clip's (lp_d0's) frame-to-frame lip motion whole (0.78 of the reference's,
#: as without; the plain median 0.74)
TOLERANCE_W = 0.01
#: the mouth's points; the corners' midpoint is their reference
MOUTH_CORNERS = ("mouth_l", "mouth_r")
MOUTH_POINTS = ("mouth_l", "mouth_r", "mouth_top", "mouth_bottom")
#: the brows' points; the pupils' midpoint is their reference
PUPILS = ("pupil_l", "pupil_r")
BROW_POINTS = ("brow_l_inner", "brow_l_mid", "brow_l_outer", "brow_r_inner", "brow_r_mid", "brow_r_outer")


def _pair_mid(r: TrackResult, pair: tuple[str, str], vouched: bool = False) -> tuple[float, float] | None:
    """The midpoint of the two points ``pair`` of a marker-less face, None if either is missing (or,
    with ``vouched``, not ``valid``)."""
    if r.mode != "markerless" or r.face is None:
        return None
    a, b = r.points.get(pair[0]), r.points.get(pair[1])
    if a is None or b is None or (vouched and not (a.valid and b.valid)):
        return None
    return 0.5 * (a.x + b.x), 0.5 * (a.y + b.y)


def _corners_mid(r: TrackResult) -> tuple[float, float] | None:
    return _pair_mid(r, MOUTH_CORNERS)


def _pupils_mid(r: TrackResult) -> tuple[float, float] | None:
    """Both pupils vouched for: a blink's pupils on the lash line would drag the brows down."""
    return _pair_mid(r, PUPILS, vouched=True)


def _median3(a: float, b: float, c: float) -> float:
    return max(min(a, b), min(max(a, b), c))


def _despike(prev: TrackResult | None, cur: TrackResult, nxt: TrackResult | None,
             anchor: Callable[[TrackResult], tuple[float, float] | None], names: Iterable[str]) -> TrackResult:
    """``cur`` with the offsets of ``names`` from ``anchor`` (each frame's own) the median of the three
    frames' offsets, or within ``TOLERANCE_W`` face widths of it; ``cur`` itself without both
    neighbours or an anchor in each of the three, a point missing in any of them as it is."""
    if prev is None or nxt is None:
        return cur
    m0, m1, m2 = anchor(prev), anchor(cur), anchor(nxt)
    if m0 is None or m1 is None or m2 is None or not math.isfinite(sum(m0) + sum(m1) + sum(m2)):
        return cur
    tol = TOLERANCE_W * cur.face[2]  # (an anchor needs a face)
    if not math.isfinite(tol):
        return cur
    points = dict(cur.points)
    for name in names:
        p0, p1, p2 = prev.points.get(name), cur.points.get(name), nxt.points.get(name)
        if p0 is None or p1 is None or p2 is None or not math.isfinite(p0.x + p0.y + p1.x + p1.y + p2.x + p2.y):
            continue  # (a non-finite point is the post-processor's to drop and count, not to spread)
        ox, oy = p1.x - m1[0], p1.y - m1[1]
        dx = _median3(p0.x - m0[0], ox, p2.x - m2[0])
        dy = _median3(p0.y - m0[1], oy, p2.y - m2[1])
        dx += max(-tol, min(tol, ox - dx))
        dy += max(-tol, min(tol, oy - dy))
        points[name] = PointObs(m1[0] + dx, m1[1] + dy, p1.conf, p1.valid)
    return replace(cur, points=points)


def despike_mouth(prev: TrackResult | None, cur: TrackResult, nxt: TrackResult | None) -> TrackResult:
    """``cur`` with its mouth points' offsets from the corners' midpoint the median of ``prev``'s,
    its own and ``nxt``'s (the three consecutive raw results of one stream), or within
    ``TOLERANCE_W`` face widths of that median where its own is farther.

    ``cur`` itself is returned when there is no neighbour on either side, when any of the three
    is not a marker-less face with both mouth corners, and a point missing in any of them keeps
    its own position.  Confidence and validity stay ``cur``'s."""
    return _despike(prev, cur, nxt, _corners_mid, MOUTH_POINTS)


def despike_brows(prev: TrackResult | None, cur: TrackResult, nxt: TrackResult | None) -> TrackResult:
    """``cur`` with its brow points' offsets from the pupils' midpoint the median of the three
    frames' (within ``TOLERANCE_W`` of its own), as :func:`despike_mouth` does for the mouth.

    The brow raise is the brow's height above its pupil, so a brow that the detector put on a
    furrow or an eyelid crease for one frame, or pupils off for one frame, read as a brow move
    there.  Taken from the pupils, the brows' median shape over the three frames keeps the raise
    steady through either.  Only when both pupils are vouched for (``PointObs.valid``) in all
    three frames: a blink's pupils on the lash line would drag the brows down with them."""
    return _despike(prev, cur, nxt, _pupils_mid, BROW_POINTS)
