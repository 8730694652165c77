"""The compiled kernels (server.tracking.pupil_kernels, image_kernels) against the numpy code they
replaced, kept here as the reference: the same results up to float rounding (bit for bit where
the kernel keeps numpy's order of operations)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from server.tracking import image_kernels as IK
from server.tracking import jit
from server.tracking import pupil_kernels as K
from server.tracking.face import area_resize
from server.tracking.pupils import (BAND_SIDE, BELOW_HI, BELOW_LO, BROW_FACTOR, EYE_TOP_FRAC, HAIR_FACTOR,
                                    HAIR_UP, IRIS_R, IRIS_SIGMA, MAX_GRAD, PRIOR_SIGMA, PRIOR_WEIGHT,
                                    REACH_MARGIN, REFINE_COLS, REFINE_DARK_POW, REFINE_GRID, PupilDetector,
                                    _hair_labels, _refiner, gauss_u8)


def test_the_kernels_are_compiled() -> None:
    """numba is a dependency: without it the kernels would run as Python loops (far too slow)."""
    assert jit.COMPILED


def _eye(seed: int, h: int = 40, w: int = 48) -> np.ndarray:
    """A work-size eye image: skin, a darker brow band, an iris with a pupil, noise."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 170, np.float32)
    img[int(0.25 * h):int(0.38 * h), 6:w - 6] -= 70 * rng.uniform(0.5, 1.0)
    cx, cy = rng.uniform(14, w - 14), rng.uniform(0.6 * h, 0.78 * h)
    yy, xx = np.mgrid[0:h, 0:w]
    img[(xx - cx) ** 2 + (yy - cy) ** 2 < (0.11 * w) ** 2] = rng.uniform(30, 90)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


# -- the numpy reference versions --------------------------------------------------------------

def _ref_objective(gxs, gys, ux, uy, cxs, cys):  # type: ignore[no-untyped-def]
    dx = gxs[None, :] - cxs[:, None]
    dy = gys[None, :] - cys[:, None]
    dot = dx * ux[None, :] + dy * uy[None, :]
    np.maximum(dot, 0.0, out=dot)
    d2 = dx * dx + dy * dy + np.float32(1e-6)
    return (dot * dot / d2).sum(axis=1) / dot.shape[1]


def _ref_region(blurred, rad, nr, w, h, cdf_fraction=0.05, peak_fraction=0.95):  # type: ignore[no-untyped-def]
    dark = np.subtract(np.float32(255.0), blurred, dtype=np.float32)
    order = np.argsort(rad.ravel(), kind="stable")
    starts = np.searchsorted(rad.ravel()[order], np.arange(nr))
    ring = np.maximum.reduceat(dark.ravel()[order], starts)
    ring = cv2.GaussianBlur(ring.reshape(1, -1), (5, 1), 0).ravel()
    lo, hi = float(ring.min()), float(ring.max())
    stop = nr - 1
    if hi - lo > 1e-3:
        level = lo + 0.5 * (hi - lo)
        r_start = max(1, int(0.2 * w))
        mid = ring[r_start:nr - 1]
        hit = np.flatnonzero((mid >= level) & (mid >= ring[r_start + 1:nr]) & (mid >= ring[r_start - 1:nr - 2]))
        if hit.size:
            stop = r_start + int(hit[0])
    region = rad <= stop + int(round(REACH_MARGIN * w))
    region[: int(EYE_TOP_FRAC * h)] = False
    vals = dark[region]
    if vals.size < 10:
        return None
    k_cdf = int((1.0 - cdf_fraction) * (vals.size - 1))
    k_med = vals.size // 2
    part = np.partition(vals, (k_med, k_cdf))
    vmin, vmax = float(vals.min()), float(vals.max())
    level = min(float(part[k_cdf]), vmin + peak_fraction * (vmax - vmin))
    above = dark >= level
    return region, above, above & region, float(part[k_med]), vmax


def _ring(h: int, w: int, inner_right: bool) -> tuple[np.ndarray, int]:
    return PupilDetector()._ring(h, w, inner_right)


@pytest.mark.parametrize("seed", range(12))
def test_eye_region_matches_numpy(seed: int) -> None:
    img = _eye(seed)
    h, w = img.shape
    blurred = gauss_u8(img, IRIS_SIGMA * w)
    rad, nr = _ring(h, w, seed % 2 == 0)
    ring = cv2.GaussianBlur(K.ring_darkness(blurred, rad, nr), (5, 1), 0).ravel()
    region, above, blobs = (np.empty((h, w), np.uint8) for _ in range(3))
    ok, med, vmax = K.eye_region(blurred, rad, ring, nr, max(1, int(0.2 * w)), int(round(REACH_MARGIN * w)),
                                 int(EYE_TOP_FRAC * h), 0.05, 0.95, region, above, blobs)
    ref = _ref_region(blurred, rad, nr, w, h)
    assert ref is not None and ok
    assert np.array_equal(region.astype(bool), ref[0])
    assert np.array_equal(above.astype(bool), ref[1])
    assert np.array_equal(blobs.astype(bool), ref[2])
    assert (med, vmax) == (ref[3], ref[4])


def test_eye_region_refuses_a_tiny_region() -> None:
    blurred = np.full((6, 6), 100, np.uint8)
    rad = np.zeros((6, 6), np.int32)  # every pixel on ring 0: the region is the rows below `top`
    reg, abv, blb = (np.empty((6, 6), np.uint8) for _ in range(3))
    ok, _, _ = K.eye_region(blurred, rad, np.zeros(1, np.float32), 1, 1, 0, 5, 0.05, 0.95, reg, abv, blb)
    assert not ok  # 6 pixels < 10


@pytest.mark.parametrize("has_prev", [True, False])
def test_lattice_matches_numpy(has_prev: bool) -> None:
    rng = np.random.default_rng(3)
    cand = (rng.random((40, 48)) < 0.2).astype(np.uint8)
    region = (rng.random((40, 48)) < 0.7).astype(np.uint8)
    px, py, r2 = 20.3, 27.8, 5.28 ** 2
    xs, ys = K.lattice(cand, region, px, py, has_prev, r2)
    yy, xx = np.mgrid[0:40, 0:48].astype(np.float32)
    c = cand > 0
    if has_prev:
        c |= (xx - px) ** 2 + (yy - py) ** 2 <= r2
    c &= region > 0
    ry, rx = np.nonzero(c[::2, ::2])
    assert np.array_equal(xs, 2 * rx) and np.array_equal(ys, 2 * ry)


def test_lattice_falls_back_to_every_pixel() -> None:
    cand = np.zeros((10, 10), np.uint8)
    cand[3, 5] = 1  # odd row: not on the 2-px lattice
    xs, ys = K.lattice(cand, np.ones((10, 10), np.uint8), 0.0, 0.0, False, 1.0)
    assert xs.tolist() == [5] and ys.tolist() == [3]


@pytest.mark.parametrize("seed", range(6))
def test_gradients_and_objective_match_numpy(seed: int) -> None:
    img = _eye(seed)
    sm = gauss_u8(img, 0.6).astype(np.float32)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)
    mag = K.magnitude(gx, gy)
    ref_mag = gx * gx
    ref_mag += gy * gy
    np.sqrt(ref_mag, out=ref_mag)
    assert np.array_equal(mag, ref_mag)
    mask = np.zeros(img.shape, np.uint8)
    mask[15:, :] = 1
    thr = float(ref_mag[mask > 0].mean())
    xs, ys, ux, uy, gm = K.strong_gradients(gx, gy, mag, mask, thr)
    ry, rx = np.nonzero((mask > 0) & (ref_mag > thr))
    assert np.array_equal(xs, rx.astype(np.float32)) and np.array_equal(ys, ry.astype(np.float32))
    assert np.array_equal(gm, ref_mag[ry, rx])
    assert np.array_equal(ux, gx[ry, rx] / gm) and np.array_equal(uy, gy[ry, rx] / gm)
    cx = np.arange(0, 48, 3, dtype=np.float32)
    cy = np.full_like(cx, 28.0)
    got = K.objective(xs[:MAX_GRAD], ys[:MAX_GRAD], ux[:MAX_GRAD], uy[:MAX_GRAD], cx, cy)
    ref = _ref_objective(xs[:MAX_GRAD], ys[:MAX_GRAD], ux[:MAX_GRAD], uy[:MAX_GRAD], cx, cy)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-9)  # (a loop's sum against numpy's pairwise one)


def test_rate_matches_numpy() -> None:
    rng = np.random.default_rng(5)
    g = tuple(rng.uniform(0, 48, 80).astype(np.float32) for _ in range(2)) + \
        tuple(rng.uniform(-1, 1, 80).astype(np.float32) for _ in range(2))
    fmap = rng.uniform(0, 200, (40, 48)).astype(np.float32)
    xs, ys = rng.integers(0, 48, 50), rng.integers(0, 40, 50)
    w, prev = 48, (0.4, 0.6)
    got = K.rate(*g, xs, ys, fmap, prev[0] * w, prev[1] * w, True, PRIOR_WEIGHT, 2.0 * (PRIOR_SIGMA * w) ** 2)
    cx, cy = xs.astype(np.float32), ys.astype(np.float32)
    ref = _ref_objective(*g, cx, cy) * fmap[ys, xs]
    d2 = (cx - prev[0] * w) ** 2 + (cy - prev[1] * w) ** 2
    ref *= (1.0 - PRIOR_WEIGHT) + PRIOR_WEIGHT * np.exp(-d2 / (2.0 * (PRIOR_SIGMA * w) ** 2))
    np.testing.assert_allclose(got, ref, rtol=1e-5)


@pytest.mark.parametrize("seed", range(6))
def test_factors_match_numpy(seed: int) -> None:
    img = _eye(seed)
    h, w = img.shape
    blurred = gauss_u8(img, IRIS_SIGMA * w)
    det = PupilDetector()
    ri = IRIS_R * w
    above = (blurred < np.percentile(blurred, 20)).astype(np.uint8)
    up = HAIR_UP * 2.0 * ri
    lab, top = _hair_labels(above, ri, w, h, up)
    r0 = max(0, int(EYE_TOP_FRAC * h) - 2)
    med = float(np.median(255.0 - blurred))
    below = det._below(blurred, ri)[r0:]
    d = max(1, int(round(BAND_SIDE * ri)))
    got = np.zeros((h, w), np.float32)
    K.factors(blurred, below, det._edge(w, ri), lab if lab is not None else np.zeros((1, 1), np.uint16), top,
              lab is not None, r0, up, HAIR_FACTOR, d, med, BELOW_LO, BELOW_HI, BROW_FACTOR, got)
    # the numpy version
    dark = np.subtract(np.float32(255.0), blurred, dtype=np.float32)
    f = np.zeros((h, w), np.float32)
    fs, ds = f[r0:], dark[r0:]
    np.multiply(ds, det._edge(w, ri)[None, :], out=fs)
    if lab is not None:
        rows = np.arange(r0, h, dtype=np.float32)[:, None]
        fs[rows - top[lab[r0:]] > up] *= HAIR_FACTOR
    x = below.copy()
    side = np.zeros(ds.shape, np.float32)
    np.maximum(ds[:, : w - 2 * d], ds[:, 2 * d:], out=side[:, d: w - d])
    np.minimum(x, side, out=x)
    x -= med
    x /= np.maximum(ds - med, 1e-3)
    x -= BELOW_LO
    np.minimum(np.maximum(x, 0.0, out=x), BELOW_HI - BELOW_LO, out=x)
    x *= -(1.0 - BROW_FACTOR) / (BELOW_HI - BELOW_LO)
    x += 1.0
    fs *= x
    assert np.array_equal(got, f)


def test_refine_rating_matches_numpy() -> None:
    rf = _refiner()
    rng = np.random.default_rng(7)
    n, g, c, r = rf.n, REFINE_GRID, REFINE_COLS // 2, rf.reach
    yy, xx = np.mgrid[0:n, 0:n]
    crop = np.clip(180 - 120 * (((xx - n / 2) ** 2 + (yy - n / 2 - 2) ** 2) < (0.11 * 96) ** 2)
                   + rng.normal(0, 5, (n, n)), 0, 255).astype(np.uint8)
    gx = cv2.sepFilter2D(crop, cv2.CV_32F, rf.k_diff, rf.k_smooth)
    gy = cv2.sepFilter2D(crop, cv2.CV_32F, rf.k_smooth, rf.k_diff)
    iu = iv = n // 2
    got = K.refine_rating(gx, gy, crop, rf.disc, rf.dx, rf.dy, rf.ox, rf.oy, iu, iv, rf.band, rf.band_cols, r,
                          REFINE_DARK_POW)
    # the numpy version
    gxd, gyd = gx.ravel()[rf.disc], gy.ravel()[rf.disc]
    mag = np.sqrt(gxd * gxd + gyd * gyd)
    mean, std = cv2.meanStdDev(mag)
    sel = np.flatnonzero(mag > float(mean[0, 0] + 0.3 * std[0, 0]))
    obj = _ref_objective(rf.dx[sel], rf.dy[sel], gxd[sel] / mag[sel], gyd[sel] / mag[sel],
                         rf.ox + np.float32(iu), rf.oy + np.float32(iv))
    win = crop[iv - g - r: iv + g + r + 1, iu - c - r: iu + c + r + 1].astype(np.float32)
    dark = 255.0 - (rf.band @ win @ rf.band[g - c: g + c + 1, g - c: g + c + 2 * r + 1].T).ravel()
    ref = obj * np.power(dark, REFINE_DARK_POW)
    np.testing.assert_allclose(got, ref, rtol=1e-4)
    assert int(np.argmax(got)) == int(np.argmax(ref))


def _ref_area_resize(img: np.ndarray, s: float) -> np.ndarray:
    """The numpy version of area_resize's non-integer path."""
    h, w = img.shape
    dw, dh = int(round(w * s)), int(round(h * s))
    inv = 1.0 / s
    integ = cv2.integral(img)
    ux = np.minimum(np.arange(dw + 1) * inv, w)
    uy = np.minimum(np.arange(dh + 1) * inv, h)
    ix = np.minimum(ux.astype(np.intp), w - 1)
    iy = np.minimum(uy.astype(np.intp), h - 1)
    ax, ay = ux - ix, (uy - iy)[:, None]
    r0, r1 = integ[iy], integ[iy + 1]
    top = r0[:, ix]
    top = top + (r0[:, ix + 1] - top) * ax
    bot = r1[:, ix]
    bot = bot + (r1[:, ix + 1] - bot) * ax
    corner = top + (bot - top) * ay
    cell = corner[1:, 1:] - corner[:-1, 1:] - corner[1:, :-1] + corner[:-1, :-1]
    cell /= np.diff(uy)[:, None] * np.diff(ux)
    return np.rint(cell).astype(np.uint8)


@pytest.mark.parametrize("seed", range(8))
def test_area_cells_is_the_numpy_version_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(310, 560, 2))
    img = rng.integers(0, 256, (h, w)).astype(np.uint8)
    s = float(rng.uniform(0.06, 0.9))
    got = area_resize(img, s)
    assert np.array_equal(got, _ref_area_resize(img, s))
    cv = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    assert got.shape == cv.shape and int(np.abs(got.astype(int) - cv).max()) <= 1


def test_area_cells_of_a_flat_image() -> None:
    integ = cv2.integral(np.full((30, 40), 77, np.uint8))
    out = IK.area_cells(integ, 30, 40, 9, 12, 40 / 12)
    assert out.shape == (9, 12) and (out == 77).all()


def test_ring_darkness() -> None:
    blurred = np.array([[10, 200], [50, 90]], np.uint8)
    rad = np.array([[1, 1], [0, 1]], np.int32)
    out = K.ring_darkness(blurred, rad, 2)
    assert out.shape == (1, 2) and out.dtype == np.float32
    assert out[0].tolist() == [255 - 50, 255 - 10]


def test_warm_up_is_idempotent() -> None:
    jit.warm_up()
    jit.warm_up()
    assert math.isfinite(float(K.objective(*(np.ones(4, np.float32),) * 4, np.zeros(1, np.float32),
                                           np.zeros(1, np.float32))[0]))


def _ref_parabola(a, b, c):  # type: ignore[no-untyped-def]
    den = a - 2.0 * b + c
    ok = den < -1e-12
    off = np.where(ok, 0.5 * (a - c) / np.where(ok, den, -1.0), 0.0)
    return np.minimum(np.maximum(off, -0.5), 0.5)


@pytest.mark.parametrize("seed", range(6))
def test_best_candidates_match_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = 40, 48
    g = tuple(rng.uniform(0, 48, 90).astype(np.float32) for _ in range(2)) + \
        tuple(rng.uniform(-1, 1, 90).astype(np.float32) for _ in range(2))
    fmap = rng.uniform(0, 200, (h, w)).astype(np.float32)
    xs, ys = 2 * rng.integers(0, w // 2, 60), 2 * rng.integers(0, h // 2, 60)
    px, py, has, weight, two_sig2 = 20.0, 25.0, True, PRIOR_WEIGHT, 2.0 * (PRIOR_SIGMA * w) ** 2
    score = K.rate(*g, xs, ys, fmap, px, py, has, weight, two_sig2)
    top = np.argsort(-score)[:12]
    ri, x0, y0, s = IRIS_R * w, 101, 57, 0.47
    xy, work, best = K.best_candidates(*g, xs, ys, score, top, fmap, px, py, has, weight, two_sig2,
                                       4.0 * ri * ri, 3, x0, y0, s)
    # the numpy version (pupils.PupilDetector._candidates before the kernel)
    picks: list[int] = []
    for idx in top.tolist():
        if score[idx] <= 0:
            break
        if all((xs[idx] - xs[p]) ** 2 + (ys[idx] - ys[p]) ** 2 >= 4.0 * ri * ri for p in picks):
            picks.append(idx)
            if len(picks) == 3:
                break
    pk = np.asarray(picks)
    oy, ox = (a.ravel() for a in np.mgrid[-2:3, -2:3])
    fxi = np.minimum(np.maximum(xs[pk][:, None] + ox[None, :], 0), w - 1).ravel()
    fyi = np.minimum(np.maximum(ys[pk][:, None] + oy[None, :], 0), h - 1).ravel()
    sc = K.rate(*g, fxi, fyi, fmap, px, py, has, weight, two_sig2).reshape(len(pk), 5, 5)
    am = np.argmax(sc[:, 1:4, 1:4].reshape(len(pk), 9), axis=1)
    iy, ix = am // 3 + 1, am % 3 + 1
    n_ = np.arange(len(pk))
    c0 = sc[n_, iy, ix]
    off = _ref_parabola(np.concatenate((sc[n_, iy, ix - 1], sc[n_, iy - 1, ix])), np.concatenate((c0, c0)),
                        np.concatenate((sc[n_, iy, ix + 1], sc[n_, iy + 1, ix])))
    ref_work = np.empty((len(pk), 2), np.float32)
    ref_work[:, 0] = xs[pk] + ix - 2 + off[:len(pk)]
    ref_work[:, 1] = ys[pk] + iy - 2 + off[len(pk):]
    order = np.argsort(-c0)
    ref_work, ref_best = ref_work[order], c0[order]
    ref_xy = np.empty_like(ref_work)
    ref_xy[:, 0] = x0 + (ref_work[:, 0] + 0.5) / s - 0.5
    ref_xy[:, 1] = y0 + (ref_work[:, 1] + 0.5) / s - 0.5
    assert np.array_equal(best, ref_best)
    np.testing.assert_allclose(work, ref_work, atol=1e-5)
    np.testing.assert_allclose(xy, ref_xy, atol=1e-4)


def test_best_candidates_with_nothing_rated() -> None:
    z = np.zeros(4, np.float32)
    xs = np.array([2, 4], np.int64)
    xy, work, best = K.best_candidates(z, z, z, z, xs, xs, np.zeros(2, np.float32), np.array([0, 1]),
                                       np.ones((8, 8), np.float32), 0.0, 0.0, False, 0.5, 1.0, 4.0, 3, 0, 0, 1.0)
    assert xy.shape == (0, 2) and work.shape == (0, 2) and best.shape == (0,)


@pytest.mark.parametrize("sigma", [0.6, 1.2, 1.7, 2.5])
def test_gauss_u8_is_opencvs_blur_bit_for_bit(sigma: float) -> None:
    img = np.random.default_rng(int(sigma * 10)).integers(0, 256, (41, 57), dtype=np.uint8)
    assert np.array_equal(gauss_u8(img, sigma), cv2.GaussianBlur(img, (0, 0), sigma))


@pytest.mark.parametrize("seed", range(5))
def test_hair_labels_match_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = (cv2.GaussianBlur(rng.random((40, 48)).astype(np.float32), (0, 0), 2.0) > 0.52).astype(np.uint8)
    if seed == 0:
        mask[0, 10:14] = 1  # a blob at the top border
    ri, up = IRIS_R * 48, HAIR_UP * 2.0 * IRIS_R * 48
    lab, top = _hair_labels(mask, ri, 48, 40, up)
    n, ref_lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U)
    ref_top = stats[:, cv2.CC_STAT_TOP].astype(np.float32)
    border = ref_top <= 0
    ref_top[border] = -np.inf
    ref_top[0] = np.inf
    assert np.array_equal(top, ref_top)
    r = max(1, int(round(0.5 * ri)))
    skip = n > 1 and not border[1:].any() and int(stats[1:, cv2.CC_STAT_HEIGHT].max()) - 1 + r <= up
    if skip:
        assert lab is None
    else:
        grown = cv2.dilate(ref_lab, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        assert lab is not None and np.array_equal(lab, np.where(ref_lab > 0, ref_lab, grown))


def test_black_level_is_the_strided_minimum() -> None:
    from server.tracking.frames import BLACK_STEP, black_level

    rng = np.random.default_rng(11)
    for _ in range(50):
        h, w = (int(v) for v in rng.integers(1, 90, 2))
        frame = rng.integers(3, 256, (h, w, 3)).astype(np.uint8)
        for f in (frame, frame[::-1, w // 3:]):  # (a reversed, cut view too)
            if f.size:
                assert black_level(f) == int(f[::BLACK_STEP, ::BLACK_STEP].min())


@pytest.mark.parametrize("seed", range(8))
def test_pair_rating_matches_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    kr, kl = (int(v) for v in rng.integers(1, 4, 2))
    xr = (rng.uniform(0, 20, (kr, 2)) + (100, 200)).astype(np.float32)
    xl = (rng.uniform(0, 20, (kl, 2)) + (190, 200)).astype(np.float32)
    sr = np.sort(rng.uniform(1, 5, kr))[::-1].astype(np.float32)
    sl = np.sort(rng.uniform(1, 5, kl))[::-1].astype(np.float32)
    bw, ipd_ref, sig_ipd, roll_ref, sig_roll = 250.0, 0.37, 0.08, 0.05, math.radians(6.0)
    i, j, ok, dist, ang, dx, dy = K.pair_rating(xr, xl, sr, sl, bw, ipd_ref, sig_ipd, roll_ref, sig_roll)
    d = xl[None, :, :] - xr[:, None, :]
    rd = np.hypot(d[..., 0], d[..., 1]) / bw
    ra = np.arctan2(d[..., 1], d[..., 0])
    dr = (ra - roll_ref + math.pi) % (2.0 * math.pi) - math.pi
    cons = np.exp(-0.5 * (np.log(np.maximum(rd, 1e-6) / ipd_ref) / sig_ipd) ** 2 - 0.5 * (dr / sig_roll) ** 2)
    rate = (sr / sr[0])[:, None] * (sl / sl[0])[None, :] * cons
    ri, rj = np.unravel_index(int(np.argmax(rate)), rate.shape)
    assert (i, j) == (ri, rj)
    assert ok == pytest.approx(float(cons[ri, rj]), rel=1e-5, abs=1e-12)
    assert dist == pytest.approx(float(rd[ri, rj]), rel=1e-6)
    assert ang == pytest.approx(float(ra[ri, rj]), abs=1e-6)
    assert (dx, dy) == (float(d[ri, rj, 0]), float(d[ri, rj, 1]))


_FALLBACK_SCRIPT = """
import json, sys
from server.sources.synthetic import SyntheticActor
from server.tracking import jit
from server.tracking.pipeline import Tracker
actor, tracker, out = SyntheticActor(), Tracker(), []
for i in range(4):
    r = tracker.process(actor.render(i)[0], i / actor.fps)
    out.append({k: [p.x, p.y] for k, p in r.points.items()})
print(json.dumps({"compiled": jit.COMPILED, "points": out}))
"""


def test_without_numba_the_kernels_run_as_python_and_agree() -> None:
    """FACERELAY_NO_JIT=1 (or no numba): the same functions as plain Python, the same points."""
    import json
    import os
    import subprocess
    import sys

    runs = {}
    for flag in ("1", "0"):
        env = {**os.environ, "FACERELAY_NO_JIT": flag}
        done = subprocess.run([sys.executable, "-c", _FALLBACK_SCRIPT], capture_output=True, text=True,
                              env=env, timeout=240, check=True)
        runs[flag] = json.loads(done.stdout.strip().splitlines()[-1])
        if flag == "1":
            assert "numba is not available" in done.stderr  # logged once, as a warning
    assert runs["1"]["compiled"] is False and runs["0"]["compiled"] is True
    assert len(runs["1"]["points"]) == 4 and runs["1"]["points"][-1]
    for a, b in zip(runs["1"]["points"], runs["0"]["points"]):
        assert a.keys() == b.keys()
        for name in a:
            assert abs(a[name][0] - b[name][0]) < 1e-3 and abs(a[name][1] - b[name][1]) < 1e-3, name


def test_warm_up_compiles_what_tracking_calls() -> None:
    """Every kernel signature a tracker uses (both modes, a tilted head) is compiled by warm_up,
    so no frame waits for the compiler (a view where warm_up passed a whole array is another
    signature: face._integral's reused buffer once was)."""
    from server.sources.synthetic import SyntheticActor
    from server.tracking import image_kernels, pupil_kernels
    from server.tracking.config import TrackerConfig
    from server.tracking.pipeline import Tracker
    from server.tracking.processing import motion_kernels

    def signatures() -> dict[str, set[str]]:
        return {f"{m.__name__}.{n}": set(map(str, getattr(m, n).signatures))
                for m in (pupil_kernels, image_kernels, motion_kernels) for n in dir(m)
                if hasattr(getattr(m, n), "signatures")}

    jit.warm_up()
    before = signatures()
    for mode, actor in (("markerless", SyntheticActor()), ("markers", SyntheticActor(markers="blue"))):
        tracker = Tracker(TrackerConfig(mode=mode))
        for i in range(8):
            frame = actor.render(i)[0]
            if i >= 5:  # a tilted head: the upright frame's warp
                h, w = frame.shape[:2]
                frame = cv2.warpAffine(frame, cv2.getRotationMatrix2D((w / 2, h / 2), 25, 1.0), (w, h))
            tracker.process(frame, i / actor.fps)
    after = signatures()
    assert after, "no compiled kernels found"
    assert {k: v - before.get(k, set()) for k, v in after.items() if v - before.get(k, set())} == {}


_BOUNDS_SCRIPT = """
import cv2, numpy as np
from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker
rng = np.random.default_rng(0)
n = 0
for (w, h), mode, rot in (((160, 120), "markerless", 0), ((333, 777), "markerless", 30), ((1280, 720), "markers", -25),
                          ((640, 480), "markers", 0)):
    actor = SyntheticActor(width=w, height=h, markers="blue" if mode == "markers" else False)
    tracker = Tracker(TrackerConfig(mode=mode))
    for i in range(12):
        frame = actor.render(i)[0]
        if rot:
            frame = cv2.warpAffine(frame, cv2.getRotationMatrix2D((w / 2, h / 2), rot, 1.0), (w, h))
        if i % 5 == 4:  # the face cut by the frame's border
            frame = np.ascontiguousarray(frame[:, w // 3:])
        tracker.process(frame, i / 30.0)
        n += 1
tracker = Tracker()
for i in range(20):
    h, w = (int(v) for v in rng.integers(20, 300, 2))
    tracker.process(rng.integers(0, 256, (h, w, 3)).astype(np.uint8), i / 30.0)
    n += 1
print("frames", n)
"""


@pytest.mark.slow
def test_kernels_stay_in_bounds(tmp_path: object) -> None:
    """numba does not check indices (a bad one corrupts memory instead of raising): tracking odd
    frame sizes, tilted and border-cut faces, both modes and noise frames with NUMBA_BOUNDSCHECK=1
    (compiled afresh into a scratch cache) raises no IndexError."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path), "FACERELAY_NO_JIT": "0"}
    done = subprocess.run([sys.executable, "-c", _BOUNDS_SCRIPT], capture_output=True, text=True, env=env,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("frames 68")


def test_a_slow_warm_up_says_so_while_it_runs(monkeypatch: pytest.MonkeyPatch,
                                               caplog: pytest.LogCaptureFixture) -> None:
    """A first run compiles for several seconds: warm_up logs that it is compiling while it
    does (after 1 s), then how long it took; a cached start (fast) logs nothing."""
    import logging
    import time

    from server.tracking import pupil_kernels

    real = pupil_kernels.warm_up
    monkeypatch.setattr(jit, "_warm", False)
    monkeypatch.setattr(pupil_kernels, "warm_up", lambda: (time.sleep(1.4), real()))
    with caplog.at_level(logging.INFO, logger="server.tracking.jit"):
        jit.warm_up()
    text = caplog.text
    assert "compiling the tracking kernels" in text and "compiled the tracking kernels in" in text
    caplog.clear()
    monkeypatch.setattr(jit, "_warm", False)
    monkeypatch.setattr(pupil_kernels, "warm_up", real)
    with caplog.at_level(logging.INFO, logger="server.tracking.jit"):
        jit.warm_up()
    assert "tracking kernels" not in caplog.text
