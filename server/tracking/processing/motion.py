"""Head motion between two frames: a robust similarity transform fitted to the points themselves.

Smoothing and jump rejection both need to know where a point *would* be now if only the head
had moved.  The face box is a poor guide: it is stabilised (it lags a fast head by design, and
holds still inside its dead band) and it is a Haar box, not the face.  The points of the frame
are a better one: every point observed in both frames moves with the head plus its own
expression motion, and the expression part is small for most of them at any instant.  So the
head's frame-to-frame motion is the least-squares similarity (scale, rotation, translation)
between the two sets, started from a least-median-of-squares fit (see :func:`.motion_kernels.lmeds_params`) and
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
    the LMedS start (:func:`.motion_kernels.lmeds_params`), then least squares on its inliers (residual at most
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
