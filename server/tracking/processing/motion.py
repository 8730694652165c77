"""Head motion between two frames: a robust similarity transform fitted to the points themselves.

Smoothing and jump rejection both need to know where a point *would* be now if only the head
had moved.  The face box is a poor guide: it is stabilised (it lags a fast head by design, and
holds still inside its dead band) and it is a Haar box, not the face.  The points of the frame
are a better one: every point observed in both frames moves with the head plus its own
expression motion, and the expression part is small for most of them at any instant.  So the
head's frame-to-frame motion is the least-squares similarity (scale, rotation, translation)
between the two sets, started from a least-median-of-squares fit (see :func:`_lmeds`) and
refitted without the rows whose residual is far above the typical one (a detector glitch or a
single moving feature does not drag the estimate).

The estimate carries the detectors' noise divided by about sqrt(n).  To keep a still head's
points still, the motion is shrunk by its own standard error (soft threshold at
``noise_sigmas`` standard errors of the rms displacement the motion induces): a real head move of a few pixels a
frame passes almost whole, a still head gives the identity.

Transforms are 2x3 float arrays ``M`` acting on row vectors: ``p' = p @ M[:, :2].T + M[:, 2]``.
"""

from __future__ import annotations

import math

import numpy as np

from .motion_kernels import head_motion as _head_motion
from .motion_kernels import lmeds_params

IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

#: fewer common points than this: no similarity from points (the caller falls back to the box)
MIN_POINTS = 3
#: a row is an outlier when its residual exceeds this many times the median residual
OUTLIER_FACTOR = 3.0
#: implausible per-frame changes (a fit to mismatched points): scale outside 1 +- this,
#: rotation above MAX_ROT_RAD
MAX_SCALE_STEP = 0.25
MAX_ROT_RAD = math.radians(20.0)


def apply(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Transform (n, 2) points by the 2x3 similarity ``m``."""
    return xy @ m[:, :2].T + m[:, 2]


def _fit(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares similarity taking rows ``a`` to rows ``b`` (Umeyama without reflection)."""
    re, im, tx, ty = _fit_lists(*a.T.tolist(), *b.T.tolist())
    return np.array([[re, -im, tx], [im, re, ty]])


def _fit_lists(ax: list[float], ay: list[float], bx: list[float],
               by: list[float]) -> tuple[float, float, float, float]:
    """:func:`_fit` on coordinate lists (plain floats: n is a face's points, numpy's call overhead
    would dominate): the similarity as ``(re, im, tx, ty)``, ``p' = (re p_x - im p_y + tx, im p_x + re p_y + ty)``."""
    n = len(ax)
    cax, cay, cbx, cby = sum(ax) / n, sum(ay) / n, sum(bx) / n, sum(by) / n
    var = dot = crs = 0.0
    for x, y, u, v in zip(ax, ay, bx, by):
        x -= cax
        y -= cay
        u -= cbx
        v -= cby
        var += x * x + y * y
        dot += x * u + y * v
        crs += x * v - y * u
    if var < 1e-12:
        return 1.0, 0.0, cbx - cax, cby - cay
    # complex-number form: b ~ z * a with z = s * e^{i theta}
    re, im = dot / var, crs / var
    return re, im, cbx - (cax * re - cay * im), cby - (cax * im + cay * re)


def _lmeds(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-median-of-squares similarity: of the exact fits to every pair of rows (and the plain
    least-squares fit), the one whose median residual is smallest.

    A least-squares start is dragged by a gross glitch (a brow detector 400 px off, two brows
    flipped during a fast head move), and its residual median then marks good rows as outliers;
    a pair of good rows gives the right motion whatever the others do, as long as fewer than
    half are bad.  n is a face's points (<= ~20), so all pairs cost one small vectorised step.
    """
    re, im, tx, ty = _lmeds_params(a, b, _fit_lists(*a.T.tolist(), *b.T.tolist()))
    return np.array([[re, -im, tx], [im, re, ty]])


def _lmeds_params(a: np.ndarray, b: np.ndarray,
                  start: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """:func:`_lmeds` as ``(re, im, tx, ty)``; ``start`` is the least-squares fit of all rows.

    Points as complex numbers ``x + iy``: the pair fit is ``z = db conj(da) / |da|^2`` (the
    real formula of :func:`_fit` term by term), a candidate maps ``p`` to ``z p + t``; exact-fit
    ties (n = 3, duplicated points: several candidates fit all but one row, their medians differ
    only by rounding) go to the first candidate, not to the rounding noise (compiled:
    :func:`server.tracking.processing.motion_kernels.lmeds_params`).
    """
    return lmeds_params(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                        float(start[0]), float(start[1]), float(start[2]), float(start[3]))


def box_motion(prev: tuple[float, float, float, float] | None,
               cur: tuple[float, float, float, float] | None) -> np.ndarray:
    """The motion of a face box (translation of the centre + scale about it); identity if either is None."""
    if prev is None or cur is None:
        return IDENTITY.copy()
    s = cur[2] / max(prev[2], 1e-9)
    pcx, pcy = prev[0] + prev[2] / 2.0, prev[1] + prev[3] / 2.0
    ccx, ccy = cur[0] + cur[2] / 2.0, cur[1] + cur[3] / 2.0
    return np.array([[s, 0.0, ccx - s * pcx], [0.0, s, ccy - s * pcy]])


def head_motion(prev: np.ndarray, cur: np.ndarray, noise_sigmas: float = 2.0) -> np.ndarray | None:
    """Robust similarity taking ``prev`` (n, 2) to ``cur`` (n, 2) (rows = the same points).

    None when fewer than :data:`MIN_POINTS` rows or the fit is implausible.  The result is
    shrunk towards the identity by ``noise_sigmas`` standard errors (see module docstring):
    the LMedS start (:func:`_lmeds`), then least squares on its inliers (residual at most
    OUTLIER_FACTOR x the median residual) and once more on the refit's inliers; the noise per
    coordinate comes from the kept rows' residuals (2k equations, 4 parameters), the standard
    error of a 2-D displacement from k points (compiled:
    :func:`server.tracking.processing.motion_kernels.head_motion`).
    """
    if len(prev) < MIN_POINTS:
        return None
    ok, re, im, tx, ty = _head_motion(np.ascontiguousarray(prev, dtype=np.float64),
                                      np.ascontiguousarray(cur, dtype=np.float64), OUTLIER_FACTOR, MIN_POINTS,
                                      MAX_SCALE_STEP, MAX_ROT_RAD, float(noise_sigmas))
    if not ok:
        return None
    return np.array([[re, -im, tx], [im, re, ty]])
