"""Hand-built raw TrackResults for tests and demos: a face with known geometry and expression.

:func:`make_face` places every protocol point of a face whose neutral matches ``neutral`` (the
population neutral by default), applies the expression in protocol channel units, and maps
the face to the image with a similarity transform (centre, inter-pupil distance, roll).
So at zero expression the processing must read every channel 0 (head_scale 1 at the neutral
size), and each expression parameter must read back as its own channel.
"""

from __future__ import annotations

import math

from server.tracking.processing.blink import CLOSED_RATIO
from server.tracking.processing.channels import BROW_FULL, MOUTH_OPEN_FULL, MOUTH_WIDE_FULL, SMILE_FULL
from server.tracking.processing.neutral import EYE_WIDTH_IPD, FACE_W_PER_IPD, Neutral, population_neutral
from server.tracking.result import PointObs, TrackResult

MOUTH_V = 1.17  # mouth centre below the pupil line, IPD (reference data: 1.18)
FACE_H_PER_IPD = 2.75
OPEN_APERTURE = 0.3  # an open eye's eyelid aperture (server/tracking/lids.py units; dev clips 0.15-0.33)


def face_points_local(neutral: Neutral, *, mouth_open: float = 0.0, mouth_wide: float = 0.0,
                      brow_l: float = 0.0, brow_r: float = 0.0, gaze: float = 0.0,
                      smile_l: float = 0.0, smile_r: float = 0.0) -> dict[str, tuple[float, float]]:
    """Points in face units (u = actor's left / image right, v = down, IPD = 1, origin between pupils)."""
    ew = EYE_WIDTH_IPD
    pts: dict[str, tuple[float, float]] = {}
    for side, tag, g0 in ((1.0, "l", neutral.gaze_l), (-1.0, "r", neutral.gaze_r)):
        # eye centre such that a straight look (gaze 0) reads the neutral raw gaze g0
        ec = side * 0.5 - g0 * ew / 2.0
        pts[f"pupil_{tag}"] = (ec + (g0 + gaze) * ew / 2.0, 0.0)
        pts[f"eye_{tag}_inner"] = (ec - side * ew / 2.0, 0.0)
        pts[f"eye_{tag}_outer"] = (ec + side * ew / 2.0, 0.0)
    for side, tag, h0, r in ((1.0, "l", neutral.brow_l, brow_l), (-1.0, "r", neutral.brow_r, brow_r)):
        h = h0 + r * BROW_FULL
        pts[f"brow_{tag}_inner"] = (side * 0.25, -h + 0.04)
        pts[f"brow_{tag}_mid"] = (side * 0.55, -h)
        pts[f"brow_{tag}_outer"] = (side * 0.82, -h + 0.06)
    width = neutral.mouth_width * (1.0 + MOUTH_WIDE_FULL * mouth_wide)
    gap = neutral.mouth_gap + MOUTH_OPEN_FULL * max(0.0, mouth_open)
    # corners above the mouth's centre by the neutral's height plus the smile (channel units)
    pts["mouth_l"] = (width / 2.0, MOUTH_V - neutral.smile_l - SMILE_FULL * smile_l)
    pts["mouth_r"] = (-width / 2.0, MOUTH_V - neutral.smile_r - SMILE_FULL * smile_r)
    pts["mouth_top"] = (0.0, MOUTH_V - gap / 2.0)
    pts["mouth_bottom"] = (0.0, MOUTH_V + gap / 2.0)
    inner = max(0.0, gap - neutral.mouth_gap)
    pts["mouth_inner_top"] = (0.0, MOUTH_V - inner / 2.0)
    pts["mouth_inner_bottom"] = (0.0, MOUTH_V + inner / 2.0)
    return pts


def make_face(*, t: float = 0.0, width: int = 640, height: int = 480, cx: float | None = None,
              cy: float | None = None, ipd: float = 80.0, roll_deg: float = 0.0,
              neutral: Neutral | None = None, drop: tuple[str, ...] = (), conf: float = 1.0,
              **expression: float) -> TrackResult:
    """A raw (detector-like) TrackResult of a face centred at (cx, cy) (default: image centre).

    ``expression`` keys: mouth_open, mouth_wide, brow_l, brow_r, gaze, smile_l, smile_r (channel
    units), and blink_l / blink_r (0 = open, 1 = closed: the eyelid aperture, an open eye's
    ``OPEN_APERTURE`` scaled down to ``CLOSED_RATIO`` of it; the blink channels read them once the
    open level is learnt).  ``drop`` names points to leave out (and ``"eyelids"`` the apertures).
    The face box is axis-aligned, ``FACE_W_PER_IPD`` IPD wide and centred on (cx, cy).
    """
    n = neutral or population_neutral()
    blinks = {side: float(expression.pop(f"blink_{side}", 0.0)) for side in ("l", "r")}
    cx = width / 2.0 if cx is None else cx
    cy = height / 2.0 if cy is None else cy
    th = math.radians(roll_deg)
    c, s = math.cos(th), math.sin(th)
    # origin (between pupils) sits above the face centre
    ov = -0.45
    ox, oy = cx - ipd * ov * -s, cy + ipd * ov * c
    points: dict[str, PointObs] = {}
    for name, (u, v) in face_points_local(n, **expression).items():
        if name in drop:
            continue
        points[name] = PointObs(ox + ipd * (u * c - v * s), oy + ipd * (u * s + v * c), conf, True)
    fw, fh = FACE_W_PER_IPD * ipd, FACE_H_PER_IPD * ipd
    lids = {} if "eyelids" in drop else \
        {side: OPEN_APERTURE * (1.0 - b * (1.0 - CLOSED_RATIO)) for side, b in blinks.items()}
    return TrackResult(t=t, width=width, height=height, face=(cx - fw / 2.0, cy - fh / 2.0, fw, fh),
                       points=points, state="tracking", eyelids=lids)
