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

IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

#: fewer common points than this: no similarity from points (the caller falls back to the box)
MIN_POINTS = 3
#: a row is an outlier when its residual exceeds this many times the median residual
OUTLIER_FACTOR = 3.0
#: implausible per-frame changes (a fit to mismatched points): scale outside 1 +- this,
#: rotation above MAX_ROT_RAD
MAX_SCALE_STEP = 0.25
MAX_ROT_RAD = math.radians(20.0)


_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(n, 1)``, cached per n (n is a face's point count: a handful of sizes)."""
    p = _PAIRS.get(n)
    if p is None:
        p = _PAIRS[n] = np.triu_indices(n, 1)
    return p


def apply(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Transform (n, 2) points by the 2x3 similarity ``m``."""
    return xy @ m[:, :2].T + m[:, 2]


def _fit(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares similarity taking rows ``a`` to rows ``b`` (Umeyama without reflection)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    da, db = a - ca, b - cb
    var = float((da * da).sum())
    if var < 1e-12:
        m = IDENTITY.copy()
        m[:, 2] = cb - ca
        return m
    # complex-number form: b ~ z * a with z = s * e^{i theta}
    re = float((da[:, 0] * db[:, 0] + da[:, 1] * db[:, 1]).sum()) / var
    im = float((da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0]).sum()) / var
    r = np.array([[re, -im], [im, re]])
    return np.hstack([r, (cb - ca @ r.T)[:, None]])


def _lmeds(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-median-of-squares similarity: of the exact fits to every pair of rows (and the plain
    least-squares fit), the one whose median residual is smallest.

    A least-squares start is dragged by a gross glitch (a brow detector 400 px off, two brows
    flipped during a fast head move), and its residual median then marks good rows as outliers;
    a pair of good rows gives the right motion whatever the others do, as long as fewer than
    half are bad.  n is a face's points (<= ~20), so all pairs cost one small vectorised step.
    """
    cand = [_fit(a, b)]
    i, j = _pairs(len(a))
    da, db = a[j] - a[i], b[j] - b[i]
    den = (da * da).sum(axis=1)
    ok = den > 1e-6
    if ok.any():
        i, j, da, db, den = i[ok], j[ok], da[ok], db[ok], den[ok]
        re = (da[:, 0] * db[:, 0] + da[:, 1] * db[:, 1]) / den
        im = (da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0]) / den
        r = np.stack([np.stack([re, -im], axis=1), np.stack([im, re], axis=1)], axis=1)  # (k, 2, 2)
        t = b[i] - np.einsum("kab,kb->ka", r, a[i])
        cand.append(np.concatenate([r, t[:, :, None]], axis=2))
    ms = np.concatenate([c.reshape(-1, 2, 3) for c in cand])
    pred = np.einsum("kab,nb->kna", ms[:, :, :2], a) + ms[:, None, :, 2]
    med = np.median(((pred - b[None]) ** 2).sum(axis=2), axis=1)
    return ms[int(np.argmin(med))]


def box_motion(prev: tuple[float, float, float, float] | None,
               cur: tuple[float, float, float, float] | None) -> np.ndarray:
    """The motion of a face box (translation of the centre + scale about it); identity if either is None."""
    if prev is None or cur is None:
        return IDENTITY.copy()
    s = cur[2] / max(prev[2], 1e-9)
    pc = np.array([prev[0] + prev[2] / 2.0, prev[1] + prev[3] / 2.0])
    cc = np.array([cur[0] + cur[2] / 2.0, cur[1] + cur[3] / 2.0])
    m = np.array([[s, 0.0, 0.0], [0.0, s, 0.0]])
    m[:, 2] = cc - s * pc
    return m


def head_motion(prev: np.ndarray, cur: np.ndarray, noise_sigmas: float = 2.0) -> np.ndarray | None:
    """Robust similarity taking ``prev`` (n, 2) to ``cur`` (n, 2) (rows = the same points).

    None when fewer than :data:`MIN_POINTS` rows or the fit is implausible.  The result is
    shrunk towards the identity by ``noise_sigmas`` standard errors (see module docstring).
    """
    n = len(prev)
    if n < MIN_POINTS:
        return None
    m = _lmeds(prev, cur)
    for _ in range(2):  # inliers of the robust start, then of their least-squares fit
        res = np.hypot(*(apply(m, prev) - cur).T)
        keep = res <= OUTLIER_FACTOR * float(np.median(res)) + 1e-9
        if keep.sum() < MIN_POINTS:
            break
        m = _fit(prev[keep], cur[keep])
    res = np.hypot(*(apply(m, prev[keep]) - cur[keep]).T) if keep.sum() >= MIN_POINTS else res
    k = int(keep.sum()) if keep.sum() >= MIN_POINTS else n
    s = math.hypot(m[0, 0], m[1, 0])
    if abs(s - 1.0) > MAX_SCALE_STEP or abs(math.atan2(m[1, 0], m[0, 0])) > MAX_ROT_RAD:
        return None
    if noise_sigmas <= 0:
        return m
    # noise per coordinate from the residuals (2k equations, 4 parameters), then the standard
    # error of a 2-D displacement estimated from k points
    var = float((res * res).sum()) / max(2 * k - 4, 1)
    se = math.sqrt(2.0 * var / k)
    pts = prev[keep] if keep.sum() >= MIN_POINTS else prev
    shift = math.sqrt(float(((apply(m, pts) - pts) ** 2).sum(axis=1).mean()))  # rms induced move
    if shift <= 1e-12:
        return m
    keep_frac = max(0.0, 1.0 - noise_sigmas * se / shift)
    return IDENTITY + keep_frac * (m - IDENTITY)
