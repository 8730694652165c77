"""The pupil detector's per-pixel steps as compiled loops (:mod:`server.tracking.jit`).

Each kernel is one step of :mod:`server.tracking.pupils` that used to be a run of small numpy
operations on the 48-px work image (a few thousand pixels: numpy's per-call dispatch and
temporaries cost more than the arithmetic).  The arithmetic is the numpy code's, in the same
float32 precision with the scalars rounded to float32 as numpy rounds Python floats mixed into
float32 arrays, so the results agree with it to the rounding of sums (numpy adds pairwise, a loop
in order) and of ``exp`` (numpy's and LLVM's differ in the last bit).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit, njit_sum


@njit
def eye_region(blurred: np.ndarray, rad: np.ndarray, ring: np.ndarray, nr: int, r_start: int,
               reach_extra: int, top: int, cdf_fraction: float, peak_fraction: float,
               region: np.ndarray, above: np.ndarray, blobs: np.ndarray) -> tuple[bool, float, float]:
    """Steps 2-4 of the detector on the blurred work image (``dark`` = 255 - ``blurred``).

    ``ring`` holds the smoothed ring maxima of the darkness by radius (``rad``: the integer
    radius of every pixel from the lower inner corner).  The first ring maximum that stands out
    (at least half-way from the lowest ring to the highest, a local peak, from ``r_start`` on)
    stops the disc; ``region`` (out, uint8) is the disc grown ``reach_extra`` further, below the
    ``top`` rows.  Over the region's darkness values: the CDF level (the darkest
    ``cdf_fraction``) and the peak level (``peak_fraction`` of min..max), the lower of the two
    is the threshold; ``above`` (out, uint8: darkness >= it, whole image) and ``blobs``
    (``above`` within the region).  Returns (ok, median darkness, maximum darkness); not ok
    when the region holds fewer than 10 pixels or no blob.
    """
    h, w = blurred.shape
    lo = ring[0]
    hi = ring[0]
    for i in range(nr):
        v = ring[i]
        if v < lo:
            lo = v
        if v > hi:
            hi = v
    stop = nr - 1
    if float(hi) - float(lo) > 1e-3:
        level = np.float32(float(lo) + 0.5 * (float(hi) - float(lo)))
        for i in range(r_start, nr - 1):
            m = ring[i]
            if m >= level and m >= ring[i + 1] and m >= ring[i - 1]:
                stop = i
                break
    reach = stop + reach_extra
    hist = np.zeros(256, np.int64)
    n = 0
    for y in range(h):
        for x in range(w):
            inside = y >= top and rad[y, x] <= reach
            region[y, x] = 1 if inside else 0
            if inside:
                hist[255 - blurred[y, x]] += 1
                n += 1
    if n < 10:
        return False, 0.0, 0.0
    # order statistics of the (integer) darkness values from their histogram
    k_cdf = int((1.0 - cdf_fraction) * (n - 1))
    k_med = n // 2
    vmin = -1
    vmax = 0
    cdf_level = -1
    med = -1
    seen = 0
    for v in range(256):
        c = hist[v]
        if c == 0:
            continue
        if vmin < 0:
            vmin = v
        vmax = v
        if cdf_level < 0 and seen + c > k_cdf:
            cdf_level = v
        if med < 0 and seen + c > k_med:
            med = v
        seen += c
    peak_level = vmin + peak_fraction * (vmax - vmin)
    thr = np.float32(min(float(cdf_level), peak_level))
    found = False
    for y in range(h):
        for x in range(w):
            a = np.float32(255 - blurred[y, x]) >= thr
            above[y, x] = 1 if a else 0
            b = a and region[y, x] != 0
            blobs[y, x] = 1 if b else 0
            if b:
                found = True
    return found, float(med), float(vmax)


@njit
def ring_darkness(blurred: np.ndarray, rad: np.ndarray, nr: int) -> np.ndarray:
    """The maximum darkness (255 - ``blurred``) on each ring of integer radius (float32, 1 x nr)."""
    h, w = blurred.shape
    low = np.full(nr, 255, np.int32)
    for y in range(h):
        for x in range(w):
            r = rad[y, x]
            b = np.int32(blurred[y, x])
            if b < low[r]:
                low[r] = b
    out = np.empty((1, nr), np.float32)
    for i in range(nr):
        out[0, i] = np.float32(255 - low[i])
    return out


@njit
def lattice(cand: np.ndarray, region: np.ndarray, px: float, py: float, has_prev: bool,
            r2: float) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pixels: ``cand`` (the grown blobs) plus the disc of squared radius ``r2``
    around the last pupil (``px``, ``py``; work pixels), within ``region``, on the 2-px lattice
    (even rows and columns, row-major), or every such pixel when the lattice holds none.
    Returns (xs, ys)."""
    h, w = cand.shape
    fx = np.float32(px)
    fy = np.float32(py)
    fr = np.float32(r2)
    keep = np.zeros((h, w), np.uint8)
    n_all = 0
    n_lat = 0
    for y in range(h):
        dy = np.float32(y) - fy
        for x in range(w):
            if region[y, x] == 0:
                continue
            k = cand[y, x] != 0
            if not k and has_prev:
                dx = np.float32(x) - fx
                k = dx * dx + dy * dy <= fr
            if k:
                keep[y, x] = 1
                n_all += 1
                if y % 2 == 0 and x % 2 == 0:
                    n_lat += 1
    step = 2 if n_lat > 0 else 1
    n = n_lat if n_lat > 0 else n_all
    xs = np.empty(n, np.int64)
    ys = np.empty(n, np.int64)
    j = 0
    for y in range(0, h, step):
        for x in range(0, w, step):
            if keep[y, x] != 0:
                xs[j] = x
                ys[j] = y
                j += 1
    return xs, ys


@njit
def magnitude(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """sqrt(gx^2 + gy^2) per pixel, float32 (not ``cv2.magnitude``: see ``pupils._gradients``)."""
    h, w = gx.shape
    out = np.empty((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            a = gx[y, x]
            b = gy[y, x]
            out[y, x] = np.sqrt(a * a + b * b)
    return out


@njit
def strong_gradients(gx: np.ndarray, gy: np.ndarray, mag: np.ndarray, mask: np.ndarray, thr: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of ``mask`` whose gradient magnitude exceeds ``thr`` (row-major, as
    ``np.nonzero``): float32 x, y, the unit gradient (ux, uy) and the magnitude."""
    h, w = mag.shape
    t = np.float32(thr)
    n = 0
    for y in range(h):
        for x in range(w):
            if mask[y, x] != 0 and mag[y, x] > t:
                n += 1
    xs = np.empty(n, np.float32)
    ys = np.empty(n, np.float32)
    ux = np.empty(n, np.float32)
    uy = np.empty(n, np.float32)
    gm = np.empty(n, np.float32)
    j = 0
    for y in range(h):
        for x in range(w):
            m = mag[y, x]
            if mask[y, x] != 0 and m > t:
                xs[j] = np.float32(x)
                ys[j] = np.float32(y)
                ux[j] = gx[y, x] / m
                uy[j] = gy[y, x] / m
                gm[j] = m
                j += 1
    return xs, ys, ux, uy, gm


@njit_sum
def objective(gxs: np.ndarray, gys: np.ndarray, ux: np.ndarray, uy: np.ndarray,
              cxs: np.ndarray, cys: np.ndarray) -> np.ndarray:
    """Timm & Barth objective at centres (cxs, cys) for unit gradients (ux, uy) at (gxs, gys):
    mean of max(0, d . g)^2 / |d|^2 with d the displacement centre -> gradient pixel (float32;
    the sum over the gradients in SIMD lanes)."""
    n = cxs.shape[0]
    m = gxs.shape[0]
    out = np.empty(n, np.float32)
    eps = np.float32(1e-6)
    zero = np.float32(0.0)
    for i in range(n):
        cx = cxs[i]
        cy = cys[i]
        acc = np.float32(0.0)
        for j in range(m):
            dx = gxs[j] - cx
            dy = gys[j] - cy
            dot = dx * ux[j] + dy * uy[j]
            dot = dot if dot > zero else zero
            acc += dot * dot / (dx * dx + dy * dy + eps)
        out[i] = acc / np.float32(m)
    return out


@njit
def rate(gxs: np.ndarray, gys: np.ndarray, ux: np.ndarray, uy: np.ndarray, xs: np.ndarray,
         ys: np.ndarray, fmap: np.ndarray, px: float, py: float, has_prev: bool, weight: float,
         two_sig2: float) -> np.ndarray:
    """The rating at the integer pixels (xs, ys): objective x ``fmap`` x the temporal prior
    ``(1 - weight) + weight exp(-d^2 / two_sig2)``, d the distance from (px, py)."""
    n = xs.shape[0]
    cx = np.empty(n, np.float32)
    cy = np.empty(n, np.float32)
    for i in range(n):
        cx[i] = np.float32(xs[i])
        cy[i] = np.float32(ys[i])
    out = objective(gxs, gys, ux, uy, cx, cy)
    fx = np.float32(px)
    fy = np.float32(py)
    a = np.float32(1.0 - weight)
    b = np.float32(weight)
    s = np.float32(two_sig2)
    for i in range(n):
        v = out[i] * fmap[ys[i], xs[i]]
        if has_prev:
            dx = cx[i] - fx
            dy = cy[i] - fy
            v *= a + b * np.exp(-(dx * dx + dy * dy) / s)
        out[i] = v
    return out


@njit
def factors(blurred: np.ndarray, below: np.ndarray, edge: np.ndarray, lab: np.ndarray, top: np.ndarray,
            has_lab: bool, r0: int, up: float, hair_factor: float, d: int, med: float, lo: float,
            hi: float, brow_factor: float, out: np.ndarray) -> None:
    """Fill ``out`` (float32, zero above row ``r0``) with darkness x ROI-side x hair x brow
    factor from row ``r0`` down (``pupils.PupilDetector._factors``): the darkness is 255 -
    ``blurred``, ``below`` the darkness below, from row ``r0``; ``lab`` / ``top`` the
    hair labels and their top rows (``has_lab``: any pixel can fail the hair test); ``d`` the
    band test's sideways reach."""
    hh, w = below.shape
    fup = np.float32(up)
    fhair = np.float32(hair_factor)
    fmed = np.float32(med)
    flo = np.float32(lo)
    span = np.float32(hi - lo)
    slope = np.float32(-(1.0 - brow_factor) / (hi - lo))
    one = np.float32(1.0)
    eps = np.float32(1e-3)
    zero = np.float32(0.0)
    for i in range(hh):
        row = np.float32(r0 + i)
        for x in range(w):
            dv = np.float32(255 - blurred[r0 + i, x])
            f = dv * edge[x]
            if has_lab and row - top[lab[r0 + i, x]] > fup:
                f *= fhair
            side = zero
            if w > 2 * d and d <= x < w - d:
                p = np.float32(255 - blurred[r0 + i, x - d])
                q = np.float32(255 - blurred[r0 + i, x + d])
                side = p if p > q else q
            v = below[i, x]
            if side < v:
                v = side
            v -= fmed
            den = dv - fmed
            if den < eps:
                den = eps
            v /= den
            v -= flo
            if v < zero:
                v = zero
            if v > span:
                v = span
            v *= slope
            v += one
            out[r0 + i, x] = f * v


@njit
def refine_rating(gxf: np.ndarray, gyf: np.ndarray, crop: np.ndarray, disc: np.ndarray, dx: np.ndarray,
                  dy: np.ndarray, ox: np.ndarray, oy: np.ndarray, iu: int, iv: int, band: np.ndarray,
                  bandc: np.ndarray, r: int, dark_pow: float) -> np.ndarray:
    """The vertical refinement's rating on its grid (``pupils.refine_pupil``): the gradients
    ``gxf`` / ``gyf`` (crop-sized) on the ``disc`` pixels (flat indices; ``dx`` / ``dy`` their
    columns and rows) above mean + 0.3 sd of their magnitude, the objective at the grid
    (``ox`` / ``oy`` offsets from (``iu``, ``iv``)) times the darkness there, 255 minus the
    separable Gaussian ``band`` (rows) x ``bandc`` (columns) of ``crop``, raised to
    ``dark_pow``.  Row-major over the grid; empty when fewer than 4 gradients pass."""
    nd = disc.shape[0]
    gxs = gxf.ravel()
    gys = gyf.ravel()
    mag = np.empty(nd, np.float32)
    s1 = 0.0
    s2 = 0.0
    for i in range(nd):
        a = gxs[disc[i]]
        b = gys[disc[i]]
        m = np.sqrt(a * a + b * b)
        mag[i] = m
        s1 += m
        s2 += float(m) * float(m)
    mean = s1 / nd
    var = s2 / nd - mean * mean
    t = np.float32(mean + 0.3 * math.sqrt(var if var > 0.0 else 0.0))
    n = 0
    for i in range(nd):
        if mag[i] > t:
            n += 1
    if n < 4:
        return np.empty(0, np.float32)
    sx = np.empty(n, np.float32)
    sy = np.empty(n, np.float32)
    ux = np.empty(n, np.float32)
    uy = np.empty(n, np.float32)
    j = 0
    for i in range(nd):
        m = mag[i]
        if m > t:
            sx[j] = dx[i]
            sy[j] = dy[i]
            ux[j] = gxs[disc[i]] / m
            uy[j] = gys[disc[i]] / m
            j += 1
    ng = ox.shape[0]
    cx = np.empty(ng, np.float32)
    cy = np.empty(ng, np.float32)
    fu = np.float32(iu)
    fv = np.float32(iv)
    for i in range(ng):
        cx[i] = ox[i] + fu
        cy[i] = oy[i] + fv
    obj = objective(sx, sy, ux, uy, cx, cy)
    rows, k = band.shape           # 2 g + 1 grid rows, 2 g + 1 + 2 r crop rows
    cols, kc = bandc.shape         # 2 c + 1 grid columns, 2 c + 1 + 2 r crop columns
    g = (rows - 1) // 2
    c = (cols - 1) // 2
    y0 = iv - g - r
    x0 = iu - c - r
    tmp = np.zeros((rows, kc), np.float32)
    for a in range(rows):
        for q in range(k):
            wgt = band[a, q]
            if wgt == 0:
                continue
            for x in range(kc):
                tmp[a, x] += wgt * np.float32(crop[y0 + q, x0 + x])
    out = np.empty(rows * cols, np.float32)
    p = np.float32(dark_pow)
    for a in range(rows):
        for b in range(cols):
            acc = np.float32(0.0)
            for x in range(kc):
                acc += tmp[a, x] * bandc[b, x]
            d = np.float32(255.0) - acc
            out[a * cols + b] = obj[a * cols + b] * (d * d if dark_pow == 2.0 else d ** p)
    return out


@njit
def parabola1(a: float, b: float, c: float) -> float:
    """Vertex offset (-0.5..0.5) of the parabola through (-1, a), (0, b), (1, c) (float32)."""
    den = a - np.float32(2.0) * b + c
    if den < -1e-12:
        off = np.float32(0.5) * (a - c) / den
        return min(max(off, np.float32(-0.5)), np.float32(0.5))
    return np.float32(0.0)


@njit
def best_candidates(gxs: np.ndarray, gys: np.ndarray, ux: np.ndarray, uy: np.ndarray, xs: np.ndarray,
                    ys: np.ndarray, score: np.ndarray, top: np.ndarray, fmap: np.ndarray, px: float, py: float,
                    has_prev: bool, weight: float, two_sig2: float, d2min: float, top_k: int, x0: int, y0: int,
                    s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 5's end: of the candidates in ``top`` order (the best rated first), the best
    ``top_k`` at least sqrt(``d2min``) apart with a positive rating; each re-rated on the 5 x 5
    pixels around it (clipped to the image), moved to the best of the inner 3 x 3 and to
    sub-pixel by a parabola per axis.  Returns the picks' image positions (source pixels: ROI
    origin ``x0``, ``y0``, work scale ``s``), work-image positions and ratings, best first."""
    h, w = fmap.shape
    picks = np.empty(top_k, np.int64)
    k = 0
    for t in range(top.shape[0]):
        i = top[t]
        if score[i] <= 0:
            break
        far = True
        for q in range(k):
            ddx = float(xs[i] - xs[picks[q]])
            ddy = float(ys[i] - ys[picks[q]])
            if ddx * ddx + ddy * ddy < d2min:
                far = False
                break
        if far:
            picks[k] = i
            k += 1
            if k == top_k:
                break
    fx = np.empty(25 * k, np.int64)
    fy = np.empty(25 * k, np.int64)
    for q in range(k):
        for j in range(25):
            fx[25 * q + j] = min(max(xs[picks[q]] + j % 5 - 2, 0), w - 1)
            fy[25 * q + j] = min(max(ys[picks[q]] + j // 5 - 2, 0), h - 1)
    sc = rate(gxs, gys, ux, uy, fx, fy, fmap, px, py, has_prev, weight, two_sig2)
    work = np.empty((k, 2), np.float32)
    best = np.empty(k, np.float32)
    for q in range(k):
        b = 25 * q
        jy, jx, m = 1, 1, sc[b + 6]
        for yy in range(1, 4):
            for xx in range(1, 4):
                v = sc[b + 5 * yy + xx]
                if v > m:
                    m, jy, jx = v, yy, xx
        c0 = sc[b + 5 * jy + jx]
        ox = parabola1(sc[b + 5 * jy + jx - 1], c0, sc[b + 5 * jy + jx + 1])
        oy = parabola1(sc[b + 5 * (jy - 1) + jx], c0, sc[b + 5 * (jy + 1) + jx])
        work[q, 0] = np.float32(float(xs[picks[q]] + jx - 2) + float(ox))
        work[q, 1] = np.float32(float(ys[picks[q]] + jy - 2) + float(oy))
        best[q] = c0
    # best first (a stable insertion sort: k <= top_k)
    for q in range(1, k):
        j = q
        while j > 0 and best[j] > best[j - 1]:
            best[j], best[j - 1] = best[j - 1], best[j]
            a0, a1 = work[j, 0], work[j, 1]
            work[j, 0], work[j, 1] = work[j - 1, 0], work[j - 1, 1]
            work[j - 1, 0], work[j - 1, 1] = a0, a1
            j -= 1
    xy = np.empty((k, 2), np.float32)
    fs = np.float32(s)
    half = np.float32(0.5)
    for q in range(k):
        xy[q, 0] = np.float32(x0) + (work[q, 0] + half) / fs - half
        xy[q, 1] = np.float32(y0) + (work[q, 1] + half) / fs - half
    return xy, work, best


@njit
def hair_tops(stats: np.ndarray, r: int, up: float, has_up: bool) -> tuple[np.ndarray, bool]:
    """From ``cv2.connectedComponentsWithStats``' stats: each label's top row (float32; -inf for a
    blob touching the top border: hair whatever the centre; +inf for label 0: never hair), and
    whether any pixel can fail the hair test (a blob at the top border, or one whose extent grown
    by ``r`` spans more than ``up`` rows; always when ``has_up`` is False or there is no blob)."""
    n = stats.shape[0]
    top = np.empty(n, np.float32)
    border = False
    tallest = 0
    for i in range(n):
        t = stats[i, 1]   # cv2.CC_STAT_TOP
        if t <= 0:
            top[i] = -np.inf
            if i > 0:
                border = True
        else:
            top[i] = np.float32(t)
        if i > 0 and stats[i, 3] > tallest:  # cv2.CC_STAT_HEIGHT
            tallest = stats[i, 3]
    top[0] = np.inf
    if has_up and n > 1 and not border and tallest - 1 + r <= up:
        return top, False
    return top, True


@njit
def fill_background(lab: np.ndarray, grown: np.ndarray) -> None:
    """Label 0 (background) pixels of ``lab`` take ``grown``'s label, in place."""
    h, w = lab.shape
    for y in range(h):
        for x in range(w):
            if lab[y, x] == 0:
                lab[y, x] = grown[y, x]


@njit
def pair_rating(xr: np.ndarray, xl: np.ndarray, sr: np.ndarray, sl: np.ndarray, bw: float, ipd_ref: float,
                sig_ipd: float, roll_ref: float, sig_roll: float) -> tuple[int, int, float, float, float, float, float]:
    """The two-eye check (``pupils.PupilDetector.detect_pair``): of every pair of the right eye's
    candidates ``xr`` (k x 2, image px, ratings ``sr`` best first) and the left eye's, the one
    with the best product of the two relative ratings and the consistency (inter-pupil distance
    in face-box widths ``bw`` near ``ipd_ref``, log-normal ``sig_ipd``; pupil line near
    ``roll_ref``, normal ``sig_roll``).  Returns (i, j, consistency, distance / bw, angle,
    dx, dy) of that pair (float32 arithmetic, as the numpy version's)."""
    two_pi = np.float32(2.0 * math.pi)
    pi = np.float32(math.pi)
    fbw = np.float32(bw)
    fref = np.float32(ipd_ref)
    fsi = np.float32(sig_ipd)
    froll = np.float32(roll_ref)
    fsr = np.float32(sig_roll)
    half = np.float32(0.5)
    tiny = np.float32(1e-6)
    best = np.float32(-1.0)
    bi, bj = 0, 0
    bc = bd = ba = bx = by = np.float32(0.0)
    for i in range(xr.shape[0]):
        for j in range(xl.shape[0]):
            dx = xl[j, 0] - xr[i, 0]
            dy = xl[j, 1] - xr[i, 1]
            dist = np.float32(math.hypot(dx, dy)) / fbw
            ang = np.float32(math.atan2(dy, dx))
            dr = (ang - froll + pi) % two_pi - pi
            q = np.float32(math.log(max(dist, tiny) / fref)) / fsi
            e = dr / fsr
            cons = np.float32(math.exp(-half * q * q - half * e * e))
            r = (sr[i] / sr[0]) * (sl[j] / sl[0]) * cons
            if r > best:
                best, bi, bj, bc, bd, ba, bx, by = r, i, j, cons, dist, ang, dx, dy
    return bi, bj, float(bc), float(bd), float(ba), float(bx), float(by)


def warm_up() -> None:
    """Compile every kernel on tiny inputs (the first tracked frame then runs at full speed)."""
    b = np.full((8, 8), 200, np.uint8)
    b[4:6, 3:5] = 20
    rad = np.zeros((8, 8), np.int32)
    for y in range(8):
        for x in range(8):
            rad[y, x] = int(math.hypot(x, 7 - y))
    nr = int(rad.max()) + 1
    ring = ring_darkness(b, rad, nr)
    reg, abv, blb = (np.zeros((8, 8), np.uint8) for _ in range(3))
    eye_region(b, rad, ring.ravel(), nr, 1, 1, 2, 0.05, 0.95, reg, abv, blb)
    xs, ys = lattice(blb, reg, 3.0, 4.0, True, 4.0)
    g = np.ones((8, 8), np.float32)
    mag = magnitude(g, g)
    gxs, gys, ux, uy, _ = strong_gradients(g, g, mag, reg, 0.5)
    fm = np.ones((8, 8), np.float32)
    sc = rate(gxs, gys, ux, uy, xs, ys, fm, 3.0, 4.0, True, 0.5, 2.0)
    best_candidates(gxs, gys, ux, uy, xs, ys, sc, np.argsort(-sc)[:9], fm, 3.0, 4.0, True, 0.5, 2.0, 4.0, 3, 0, 0, 0.5)
    lab = np.zeros((8, 8), np.uint16)
    hair_tops(np.zeros((2, 5), np.int32), 1, 3.0, True)
    fill_background(lab, lab)
    fill_background(lab.astype(np.int32), lab.astype(np.int32))
    top = np.zeros(1, np.float32)
    factors(b, fm, np.ones(8, np.float32), lab, top, False, 0, 3.0, 0.05, 1, 10.0, 0.5, 0.8, 0.2, fm)
    factors(b, fm, np.ones(8, np.float32), lab.astype(np.int32), top, True, 0, 3.0, 0.05, 1, 10.0, 0.5, 0.8, 0.2, fm)
    p2 = np.array([[1.0, 2.0], [3.0, 2.5]], np.float32)
    pair_rating(p2, p2 + 30, np.array([2.0, 1.0], np.float32), np.array([2.0, 1.0], np.float32), 80.0, 0.37, 0.1,
                0.0, 0.1)
    from .pupils import REFINE_DARK_POW, _refiner
    rf = _refiner()
    crop = np.full((rf.n, rf.n), 128, np.uint8)
    gf = np.ones((rf.n, rf.n), np.float32)
    h = rf.n // 2
    refine_rating(gf, gf, crop, rf.disc, rf.dx, rf.dy, rf.ox, rf.oy, h, h, rf.band, rf.band_cols, rf.reach,
                  REFINE_DARK_POW)
