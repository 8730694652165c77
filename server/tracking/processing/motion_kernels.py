"""The head-motion fit's least-median-of-squares search as a compiled loop (:mod:`server.tracking.jit`)."""

from __future__ import annotations

import math

import numpy as np

from ..jit import njit


@njit
def lmeds_params(a: np.ndarray, b: np.ndarray, re0: float, im0: float, tx0: float, ty0: float
                 ) -> tuple[float, float, float, float]:
    """Least-median-of-squares similarity: of the least-squares similarity
    ``(re0, im0, tx0, ty0)`` and the exact fits to every pair of rows (``p' = z p + t`` in complex
    numbers, ``z = db conj(da) / |da|^2``; pairs with ``|da|^2 <= 1e-6`` skipped), the one whose
    median squared residual over the rows is smallest (the first within 1e-9 px^2 of it: exact-fit
    ties, n = 3 or duplicated points, go to the first candidate, not to the rounding noise).  A
    least-squares start is dragged by a gross glitch (a brow detector 400 px off, two brows
    flipped in a fast head move); a pair of good rows gives the right motion whatever the others
    do, as long as fewer than half are bad."""
    n = a.shape[0]
    m = 1 + n * (n - 1) // 2
    zr = np.empty(m)
    zi = np.empty(m)
    tr = np.empty(m)
    ti = np.empty(m)
    zr[0], zi[0], tr[0], ti[0] = re0, im0, tx0, ty0
    k = 1
    for i in range(n):
        for j in range(i + 1, n):
            dar = a[j, 0] - a[i, 0]
            dai = a[j, 1] - a[i, 1]
            den = dar * dar + dai * dai
            if den <= 1e-6:
                continue
            dbr = b[j, 0] - b[i, 0]
            dbi = b[j, 1] - b[i, 1]
            r = (dbr * dar + dbi * dai) / den
            s = (dbi * dar - dbr * dai) / den
            zr[k], zi[k] = r, s
            tr[k] = b[i, 0] - (r * a[i, 0] - s * a[i, 1])
            ti[k] = b[i, 1] - (r * a[i, 1] + s * a[i, 0])
            k += 1
    h = n // 2
    odd = n % 2 == 1
    sq = np.empty(n)
    med = np.empty(k)
    for c in range(k):
        for q in range(n):
            er = zr[c] * a[q, 0] - zi[c] * a[q, 1] + tr[c] - b[q, 0]
            ei = zr[c] * a[q, 1] + zi[c] * a[q, 0] + ti[c] - b[q, 1]
            sq[q] = er * er + ei * ei
        sq.sort()
        med[c] = sq[h] if odd else sq[h - 1] + sq[h]  # (twice) the median: only its argmin counts
    lo = med[0]
    for c in range(1, k):
        if med[c] < lo:
            lo = med[c]
    tol = 1e-9 if odd else 2e-9
    best = 0
    for c in range(k):
        if med[c] <= lo + tol:
            best = c
            break
    return zr[best], zi[best], tr[best], ti[best]


@njit
def fit(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, keep: np.ndarray
        ) -> tuple[float, float, float, float]:
    """Least-squares similarity (Umeyama without reflection) taking the kept rows of ``a`` to
    ``b``'s: ``(re, im, tx, ty)``, ``p' = (re x - im y + tx, im x + re y + ty)``."""
    n = 0
    cax = cay = cbx = cby = 0.0
    for q in range(ax.shape[0]):
        if keep[q]:
            n += 1
            cax += ax[q]
            cay += ay[q]
            cbx += bx[q]
            cby += by[q]
    cax /= n
    cay /= n
    cbx /= n
    cby /= n
    var = dot = crs = 0.0
    for q in range(ax.shape[0]):
        if keep[q]:
            x = ax[q] - cax
            y = ay[q] - cay
            u = bx[q] - cbx
            v = by[q] - cby
            var += x * x + y * y
            dot += x * u + y * v
            crs += x * v - y * u
    if var < 1e-12:
        return 1.0, 0.0, cbx - cax, cby - cay
    re, im = dot / var, crs / var
    return re, im, cbx - (cax * re - cay * im), cby - (cax * im + cay * re)


@njit
def _median_of(r: np.ndarray, keep: np.ndarray) -> float:
    n = 0
    for q in range(r.shape[0]):
        if keep[q]:
            n += 1
    s = np.empty(n)
    j = 0
    for q in range(r.shape[0]):
        if keep[q]:
            s[j] = r[q]
            j += 1
    s.sort()
    h = n // 2
    return s[h] if n % 2 else (s[h - 1] + s[h]) / 2.0


@njit
def head_motion(a: np.ndarray, b: np.ndarray, outlier_factor: float, min_points: int, max_scale_step: float,
                max_rot: float, noise_sigmas: float) -> tuple[bool, float, float, float, float]:
    """:func:`server.tracking.processing.motion.head_motion`'s fit: the LMedS start, two rounds
    of least squares on its inliers (residual <= ``outlier_factor`` x their median), the
    plausibility test and the shrinkage by ``noise_sigmas`` standard errors.  Returns (ok, re,
    im, tx, ty) of ``p' = (re x - im y + tx, im x + re y + ty)``."""
    n = a.shape[0]
    ax = a[:, 0].copy()
    ay = a[:, 1].copy()
    bx = b[:, 0].copy()
    by = b[:, 1].copy()
    every = np.ones(n, np.bool_)
    start = fit(ax, ay, bx, by, every)
    re, im, tx, ty = lmeds_params(a, b, start[0], start[1], start[2], start[3])
    kept = every.copy()
    res = np.empty(n)
    last = np.zeros(n, np.bool_)
    have_last = False
    done = False
    for it in range(2):
        for q in range(n):
            res[q] = math.hypot(re * ax[q] - im * ay[q] + tx - bx[q], im * ax[q] + re * ay[q] + ty - by[q])
        lim = outlier_factor * _median_of(res, every) + 1e-9
        keep = np.empty(n, np.bool_)
        nk = 0
        for q in range(n):
            keep[q] = res[q] <= lim
            if keep[q]:
                nk += 1
        if nk < min_points:
            kept = every.copy()
            done = True
            break
        same = have_last
        if have_last:
            for q in range(n):
                if keep[q] != last[q]:
                    same = False
                    break
        if same:  # the same rows: their fit is the current one, its residuals are `res`
            kept = keep
            done = True
            break
        last = keep
        have_last = True
        kept = keep
        if nk == n:
            re, im, tx, ty = start
            continue
        re, im, tx, ty = fit(ax, ay, bx, by, keep)
    if not done:
        for q in range(n):
            res[q] = math.hypot(re * ax[q] - im * ay[q] + tx - bx[q], im * ax[q] + re * ay[q] + ty - by[q])
    if abs(math.hypot(re, im) - 1.0) > max_scale_step or abs(math.atan2(im, re)) > max_rot:
        return False, 0.0, 0.0, 0.0, 0.0
    if noise_sigmas <= 0:
        return True, re, im, tx, ty
    k = 0
    ss = 0.0
    msq = 0.0
    for q in range(n):
        if kept[q]:
            k += 1
            ss += res[q] * res[q]
            dx = re * ax[q] - im * ay[q] + tx - ax[q]
            dy = im * ax[q] + re * ay[q] + ty - ay[q]
            msq += dx * dx + dy * dy
    var = ss / max(2 * k - 4, 1)
    se = math.sqrt(2.0 * var / k)
    shift = math.sqrt(msq / k)
    if shift <= 1e-12:
        return True, re, im, tx, ty
    f = max(0.0, 1.0 - noise_sigmas * se / shift)
    return True, 1.0 + f * (re - 1.0), f * im, f * tx, f * ty


def warm_up() -> None:
    a = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    lmeds_params(a, a + 1.0, 1.0, 0.0, 1.0, 1.0)
    head_motion(a, a + 1.0, 3.0, 3, 0.25, 0.35, 2.0)
