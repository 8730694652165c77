"""ROI selector: eye and mouth regions from the face box (the paper's equations 1-7).

With A = the face box's top-left corner, B = its bottom-right corner and W = Bx - Ax (eq. 1),
the intended geometry (see docs/tracking.md for the derivation of the two typo fixes) is::

    C = (Ax + 0.15 W, Ay + 0.15 W)          top-left of the eye band            (2)
    F = (Ax + 0.85 W, Ay + 0.50 W)          bottom-right of the eye band        (3)
    D = (Cx + (Fx - Cx) / 2.2, Fy)          eye ROI on the image's left  = C..D (4)
    E = (Fx - (Fx - Cx) / 2.2, Cy)          eye ROI on the image's right = E..F (5, "-" not "+")
    G = (Cx, Dy)                            top-left of the mouth ROI           (6)
    H = (Fx, Ay + 1.15 W)                   mouth ROI = G..H                    (7, "Ay" not "By")

The eye ROIs contain the brow and the eye (the brow ROI is later cut from them above the
pupil).  Names follow the actor's own side: the eye on the image's right is ``eye_l``.
"""

from __future__ import annotations

import math

Rect = tuple[int, int, int, int]  # x, y, w, h in pixels

#: the paper's constants (fractions of the face width W)
EYE_TOP = 0.15
EYE_BOTTOM = 0.50
SIDE = 0.15
EYE_SPLIT = 2.2
MOUTH_BOTTOM = 1.15


def _rect(x0: float, y0: float, x1: float, y1: float, width: int, height: int) -> Rect:
    """Integer rectangle from corner points, clipped to the image (may be empty)."""
    ix0 = min(max(int(math.floor(x0)), 0), width)
    iy0 = min(max(int(math.floor(y0)), 0), height)
    ix1 = min(max(int(math.ceil(x1)), 0), width)
    iy1 = min(max(int(math.ceil(y1)), 0), height)
    return (ix0, iy0, max(0, ix1 - ix0), max(0, iy1 - iy0))


def paper_points(face: tuple[float, float, float, float]) -> dict[str, tuple[float, float]]:
    """Points A..H of equations 1-7 (corrected) for a face box (x, y, w, h)."""
    ax, ay, w, h = face
    bx, by = ax + w, ay + h
    width = bx - ax                                          # (1)
    c = (ax + width * SIDE, ay + width * EYE_TOP)            # (2)
    f = (ax + width * (1 - SIDE), ay + width * EYE_BOTTOM)   # (3)
    d = (c[0] + (f[0] - c[0]) / EYE_SPLIT, f[1])             # (4)
    e = (f[0] - (f[0] - c[0]) / EYE_SPLIT, c[1])             # (5) corrected sign
    g = (c[0], d[1])                                         # (6)
    hh = (f[0], ay + width * MOUTH_BOTTOM)                   # (7) corrected base
    return {"A": (ax, ay), "B": (bx, by), "C": c, "D": d, "E": e, "F": f, "G": g, "H": hh}


def select_rois(face: tuple[float, float, float, float], width: int, height: int) -> dict[str, Rect]:
    """``eye_l`` (image right), ``eye_r`` (image left) and ``mouth`` ROIs, clipped to the image."""
    p = paper_points(face)
    return {
        "eye_r": _rect(*p["C"], *p["D"], width, height),
        "eye_l": _rect(*p["E"], *p["F"], width, height),
        "mouth": _rect(*p["G"], *p["H"], width, height),
    }


def contains(rect: Rect, x: float, y: float) -> bool:
    rx, ry, rw, rh = rect
    return rx <= x < rx + rw and ry <= y < ry + rh
