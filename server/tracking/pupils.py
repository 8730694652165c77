"""Pupil detector: the paper's CDF method (section 3.3.2), plus eye corners.

Per eye ROI (which also holds the brow and, at the top, maybe hair):

1. the ROI is scaled to a small work size, brought to a fixed brightness (its bright part at
   mid grey, through a level low-passed over frames: ``EXPOSURE_LEVEL``; the camera's gain then
   changes neither the ratings nor the confidence), blurred and inverted (dark = high);
2. *restrict to the eye*: a disc grows from the ROI's lower inner corner (nose side, bare
   skin).  For every radius the maximum darkness on that ring is measured; the first
   ring-maximum that stands out (the eye: iris/pupil) stops the growth, so the brow and
   the hair above it are masked out (they can be darker than the pupil);
3. the CDF threshold keeps the darkest ``cdf_fraction`` of the disclosed pixels;
4. maximum search: the candidates are the kept pixels above ``peak_fraction`` of the
   min..max darkness range (at least the CDF set's darkest blob), as connected blobs;
5. best-rated candidates: the CDF blobs grown by half an iris radius (a pale iris is wider
   than its dark blob) plus a window of an iris radius around the last pupil, on a 2-px
   lattice, are rated by the Timm & Barth (2011) gradient objective (evaluated only at
   those pixels: displacement unit vectors x the strongest gradients, a compiled loop,
   :mod:`server.tracking.pupil_kernels`) x darkness x a soft temporal prior x a ROI-side factor (hair or background
   at the ROI's side is never an iris) x a brow factor (a candidate with something about as
   dark 0.75-2.25 iris diameters *below* it is the brow above the eye, not the iris: below an
   iris lie lid and cheek skin); the best few an iris diameter apart are refined on
   the 5x5 pixels around them and to sub-pixel by a parabola;
6. two-eye check (:meth:`PupilDetector.detect_pair`): the pair of candidates that is well
   rated *and* consistent (inter-pupil distance near its long-term value relative to the
   face box, pupil line near the last accepted pair's, with a tolerance growing with that
   pair's age so a real head roll is caught up with, which also keeps the two pupils vertically
   consistent) wins.  A still inconsistent pair lowers the weaker eye's confidence (unless
   the face box moved further since that eye's last confident pupil than the pair misses by:
   a hold would then be further off than the detection), and an
   eye rated below half its usual rating (closed) gets a lower confidence too.  An eye
   whose confidence was lowered at all is not vouched for (``EyeObs.valid`` False): the
   post-processor's fixation holds it, whatever the confidence (which includes the eye's
   contrast, so an absolute floor would hold every eye in dim light);
7. vertical refinement (:func:`refine_pupil`): the output pupil's y is re-rated on the source
   resampled to ``REFINE_PX`` per ROI width (the work image's ~0.02 IPD pixels limited the
   brow raise), and re-rated again from its result when it landed at its grid's edge
   (:meth:`PupilDetector._refine`); x, the pair check and the next frame's prior stay the
   work image's.

At the 48-px work size the iris radius is ~5 px; the per-pixel steps are compiled
(:mod:`server.tracking.pupil_kernels`), and the whole stage costs ~0.2 ms per eye.

Eye corners are not measured here: the dark blob through the pupil moved with the pupil
(gaze ~0).  They are head-fixed, see :mod:`server.tracking.eyes`; ``EyeObs.inner/outer``
stay None.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from . import pupil_kernels as K
from .image_kernels import fixed_point_u8
from .config import PupilConfig
from .rois import Rect
from .upright import wrap_angle


#: Gaussian sigma of the pupil blur as a fraction of the eye ROI width: a quarter of the
#: iris diameter (iris ~11.7 mm, IPD ~63 mm -> 0.19 IPD; eye ROI width = 0.318 W ~ 0.85 IPD)
IRIS_SIGMA = 0.035
#: rows of the eye ROI above this fraction of its height hold the brow, not the eye
EYE_TOP_FRAC = 0.45
#: the disc is opened this far (fraction of the ROI width, ~1.5 iris diameters) beyond the
#: first dark ring, so the whole iris is disclosed even when the ring hit its inner edge
REACH_MARGIN = 0.33


#: exposure: the eye ROI is brought to a fixed brightness before anything else, so the ratings'
#: darkness (255 - grey, squared in the refinement) and the eye's contrast do not change with
#: the camera's gain.  The ROI's EXPOSURE_PCT percentile (its bright part: skin and sclera, which
#: dark brows, lashes and the iris moving in and out of the ROI barely change, unlike the median)
#: is scaled to EXPOSURE_LEVEL (mid grey; the dev clips' eye ROIs sit at 115-154, the unseen
#: faces' at 118-161), through a level low-passed over frames (EXPOSURE_ALPHA per frame, ~10
#: frames: a webcam's auto exposure hunts over a second or two, a blink or a frown changes the
#: ROI within a frame or two), the gain capped at EXPOSURE_GAIN_MAX either way.  Measured over
#: the 20 robustness rows (twenty-first session): markers r brow 0.8662 -> 0.8716, NME pupils
#: 0.0294 -> 0.0291 (16 rows better, 3 worse), r roll 0.9180 -> 0.9229; marker-less r roll
#: 0.8800 -> 0.8836, NME pupils 0.0323 -> 0.0321, r brow 0.7494 -> 0.7490; on the gain rows
#: (x 0.7, x 0.85, the auto exposure swing, the side light) markers r brow 0.8180 -> 0.8432
EXPOSURE_LEVEL = 128.0
EXPOSURE_PCT = 75.0
EXPOSURE_ALPHA = 0.1
EXPOSURE_GAIN_MAX = 3.0
#: temporal prior: weight (the rest is flat) and sigma (fraction of the eye ROI width, ~0.2
#: IPD: a saccade moves the iris at most about its own diameter between frames)
PRIOR_WEIGHT = 0.5
PRIOR_SIGMA = 0.22
#: iris radius as a fraction of the eye ROI width (iris diameter ~0.19 IPD, ROI ~0.86 IPD)
IRIS_R = 0.11
#: strongest gradients used by the objective (an iris rim at r ~5 px has ~30-60 edge pixels)
MAX_GRAD = 120
#: candidates kept per eye for the two-eye check
TOP_K = 3
#: rating falls linearly to 0 within this many iris radii of the ROI's left/right side
BORDER_IRIS = 1.0
#: two-eye check: population IPD / Haar box width, log-IPD sigma (box size jitter ~5-10 %),
#: pupil-line sigma against the last frame (head roll speed; wider before the first pair)
IPD_BOX = 0.29
IPD_SIGMA = 0.12
ROLL_SIGMA_DEG = 5.0
ROLL_SIGMA0_DEG = 25.0
PAIR_SETTLE = 10
#: roll reference age: its sigma grows as sqrt(1 + ROLL_AGE x frames since the last accepted pair)
ROLL_AGE = 1.0
IPD_ALPHA = 0.05
#: a pair this consistent (0..1) is accepted as it is
PAIR_OK = 0.3
#: an eye below this confidence is not used as the next frame's prior
WILD_CONF = 0.2
#: hair / brow: a candidate whose dark blob (at the CDF level, whole ROI) touches the ROI's
#: top border, or reaches more than HAIR_UP iris diameters above it (the iris' own blob
#: plus the upper lid's lashes: ~1.5 diameters), is not an iris (an iris lies inside the
#: eye opening, lid skin above it; hair and brows run upward and off the ROI).  Its rating
#: is scaled by HAIR_FACTOR, so any iris-like candidate wins and a lone hair candidate is
#: rated far below the eye's usual rating (low confidence: fixation holds).  The ROI's
#: *sides* are not a test: on a turned head the iris sits near the nose-side edge and its
#: blob (with the lid shadow or a glasses rim) touches it (BORDER_IRIS handles the sides)
HAIR_UP = 1.5
HAIR_FACTOR = 0.05
#: a candidate inside an ``avoid`` disc (marker mode: a brow sticker) is rated this much lower
AVOID_FACTOR = 0.05
#: closed eye: the rating below this fraction of the eye's typical rating lowers the confidence
OPEN_FRAC = 0.5
TYP_ALPHA = 0.05
#: brow test: the brow is the dark band *above* the eye, so a candidate with a dark
#: structure below it (the eye: iris, or the lash line of a closed lid) 0.75-2.25 iris
#: diameters down, within an iris radius sideways, is the brow.  Below a real iris lie the
#: lower lid and the cheek: skin, about the ROI's median darkness.  With x = (darkness below
#: - median) / (darkness at the candidate - median) the rating is scaled from 1 at
#: x <= BELOW_LO down to BROW_FACTOR at x >= BELOW_HI (a lone brow candidate then rates far
#: below the eye's usual rating: low confidence, fixation holds the last pupil)
BELOW_FROM = 1.5
BELOW_TO = 4.5
BELOW_LO = 0.5
BELOW_HI = 0.8
BROW_FACTOR = 0.2
#: ... and only a band is a brow: the darker of the two points BAND_SIDE iris radii left and
#: right of the candidate, with the same x and ramp, must be dark too (a band runs on to at
#: least one side; an iris has the bright sclera on both, so a dark glasses rim below an
#: iris does not make the iris a brow)
BAND_SIDE = 1.0
#: vertical refinement (:func:`refine_pupil`): the rating is re-evaluated around the chosen
#: pupil on the source resampled to REFINE_PX columns per eye-ROI width (2x the work image:
#: ~0.01 IPD pixels; the dev clips' ROIs are 77-118 source px wide), on the
#: 2 REFINE_GRID + 1 rows (+-1.5 work pixels) x REFINE_COLS columns of whole pixels around
#: it (only y is refined; 7 columns scored the same and cost 1/3 more), from the gradients
#: within REFINE_WIN iris radii (the iris rim and the lids around it: where the lids cut the
#: rim, their arcs constrain the centre too; 2.5 against 2.0 over the 20 robustness rows:
#: NME pupils 0.0358 -> 0.0350 / 0.0346 -> 0.0335 marker-less / markers, 20 of 20 rows better,
#: r brow +0.010 / +0.007, markers r roll -0.004; 3.0 scored as 2.5 on the dev clips), with
#: the darkness (blurred at REFINE_SIGMA, below) raised to REFINE_DARK_POW
REFINE_PX = 96
REFINE_GRID = 3
REFINE_COLS = 3
REFINE_WIN = 2.5
REFINE_DARK_POW = 2.0
#: ... with the darkness blurred at REFINE_SIGMA = 0.0245 ROI widths (~1/9 of the iris
#: diameter; the gradients at 0.35 of it, as on the work image), not the work image's
#: IRIS_SIGMA (0.035): at twice the resolution a tighter darkness peak places the iris better
#: against the lids (over the 20 robustness rows, against 0.035: NME pupils 0.0350 -> 0.0346 /
#: 0.0335 -> 0.0328 marker-less / markers, 20 of 20 rows better in both, markers r brow +0.006
#: (18/20), r mouth_wide +0.002; 0.0175 gained r brow once more but cost r roll on 18 of 20 rows)
REFINE_SIGMA = 0.7 * IRIS_SIGMA
#: a refinement that moved the pupil by REFINE_EDGE of the grid's half height or more (its
#: best row at the grid's edge) is repeated from its result, at most REFINE_STEPS times: the
#: work image's lattice can be further off than the grid reaches (on lp_d3's wide-open eyes
#: the lash line above the iris rated best, 0.05-0.1 IPD high).  Over the 20 robustness
#: rows, against no repeat: markers r brow 0.8332 -> 0.8547 (17/20 rows better, worst row
#: 0.781 -> 0.806), pupil misses 0.0132 -> 0.0086, but r mouth_wide 0.9437 -> 0.9397 (17/20
#: worse); marker-less NME pupils 0.0346 -> 0.0341 (20/20), r brow +0.004, r roll +0.003,
#: r mouth_wide +0.002.  (A taller grid instead, REFINE_GRID 5, cost r mouth_wide more and
#: gained less r brow.)
REFINE_EDGE = 0.8
REFINE_STEPS = 2


@dataclass(slots=True)
class EyeObs:
    pupil: tuple[float, float] | None
    conf: float
    inner: tuple[float, float] | None = None   # corner on the nose side
    outer: tuple[float, float] | None = None
    corner_conf: float = 0.0
    #: the detector vouches for the pupil: False when it lowered the confidence (an eye rated
    #: below OPEN_FRAC of its usual rating, or the weaker eye of an inconsistent pair), so the
    #: post-processor holds the eye (``PointObs.valid``; marker mode's prior checks the pupils
    #: against the brow markers instead)
    valid: bool = True


@dataclass(slots=True)
class _Cands:
    """The best few pupil candidates of one eye (image pixels) and their ratings."""

    xy: np.ndarray        # (k, 2) image pixels, best first
    work: np.ndarray      # (k, 2) work-image pixels
    score: np.ndarray     # (k,) objective x darkness x priors
    conf: float           # darkness contrast of the eye (0..1)
    w: int                # work-image width (ROI-relative units for the prior)
    gain: float = 1.0     # the exposure gain applied to the ROI (see EXPOSURE_LEVEL)


_K3 = np.ones((3, 3), np.uint8)
#: the hair-label map when no pixel can fail the hair test (:func:`_hair_labels` gave None)
_NO_LABELS = np.zeros((1, 1), np.uint16)


def _bitexact_kernel(sigma: float) -> np.ndarray | None:
    """OpenCV's fixed-point Gaussian for 8-bit images (``GaussianBlur`` with ``ksize=(0, 0)``) as
    integer taps summing to 256: the rounded cumulative sums of the float kernel, the centre tap
    the rest.  None when that does not reproduce ``cv2.GaussianBlur`` on a test image (another
    OpenCV version)."""
    n = int(round(sigma * 6 + 1)) | 1
    g = cv2.getGaussianKernel(n, sigma, cv2.CV_64F).ravel() * 256.0
    left = np.diff(np.concatenate(([0.0], np.round(np.cumsum(g[: n // 2])))))
    k = np.concatenate((left, [256.0 - 2.0 * left.sum()], left[::-1])).astype(np.float32)
    test = np.random.default_rng(0).integers(0, 256, (37, 53), dtype=np.uint8)
    return k if np.array_equal(_sep_u8(test, k), cv2.GaussianBlur(test, (0, 0), sigma)) else None


def _sep_u8(img: np.ndarray, k: np.ndarray) -> np.ndarray:
    # integer taps: every partial sum is an integer < 255 * 256 * 256 < 2^24, exact in float32;
    # rounding half up to 8 bits as OpenCV's fixed-point path does
    return fixed_point_u8(cv2.sepFilter2D(img, cv2.CV_32F, k, k))


_BITEXACT: dict[float, np.ndarray | None] = {}


def gauss_u8(img: np.ndarray, sigma: float) -> np.ndarray:
    """``cv2.GaussianBlur(img, (0, 0), sigma)`` for a uint8 image, bit for bit, but without its
    per-call fixed-point kernel set-up (~4x faster on a 48-px eye image)."""
    if sigma not in _BITEXACT:
        _BITEXACT[sigma] = _bitexact_kernel(sigma) if sigma > 0 else None
    k = _BITEXACT[sigma]
    return cv2.GaussianBlur(img, (0, 0), sigma) if k is None else _sep_u8(img, k)


#: Timm & Barth objective at centres (cxs, cys) for unit gradients (ux, uy) at (gxs, gys): mean of
#: max(0, d . g)^2 with d the unit displacement centre -> gradient pixel (float32 arrays; compiled)
_objective = K.objective


def _gradients(img: np.ndarray, region: np.ndarray, sigma: float, max_grad: int
               ) -> tuple[np.ndarray, ...] | None:
    """Strong-gradient pixels of ``img`` in (a pixel around) ``region``: x, y, unit gx, gy."""
    sm = gauss_u8(img, max(0.6, 0.35 * sigma)).astype(np.float32)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)
    # not cv2.magnitude: its SIMD body and scalar tail round differently, so its result
    # depended on the buffers' memory alignment (run-to-run differences up to ~0.02 px)
    mag = K.magnitude(gx, gy)
    grow8 = cv2.dilate(region.view(np.uint8), _K3)
    if cv2.countNonZero(grow8) < 8:
        return None
    mean, std = cv2.meanStdDev(mag, mask=grow8)
    thr = float(mean[0, 0] + 0.3 * std[0, 0])
    gxs, gys, ux, uy, gm = K.strong_gradients(gx, gy, mag, grow8, thr)
    if gxs.size < 4:
        return None
    if gxs.size > max_grad:
        keep = np.argpartition(gm, -max_grad)[-max_grad:]
        gxs, gys, ux, uy = gxs[keep], gys[keep], ux[keep], uy[keep]
    return gxs, gys, ux, uy


def timm_barth(img: np.ndarray, region: np.ndarray, sigma: float, darkf: np.ndarray,
               max_grad: int = 160, centres: np.ndarray | None = None) -> np.ndarray:
    """Timm & Barth (2011) eye-centre objective on ``img`` for the pixels of ``region``.

    For a centre c: mean over strong gradients g_i at x_i of max(0, d_i . g_i)^2, d_i the
    unit vector c -> x_i (the iris is darker than the sclera: its edge gradients point
    away from the centre), weighted by the darkness at c.  Gradients come from ``region``,
    the objective is evaluated at ``centres`` (default: ``region``), -1 elsewhere.  The
    detector itself evaluates it only at its candidate pixels (:func:`_objective`).
    """
    out = np.full(img.shape, -1.0, np.float32)
    g = _gradients(img, region, sigma, max_grad)
    if g is None:
        return out
    cys, cxs = np.nonzero(region if centres is None else centres)
    obj = _objective(*g, cxs.astype(np.float32), cys.astype(np.float32))
    out[cys, cxs] = obj * darkf[cys, cxs]
    return out


def percentile_u8(img: np.ndarray, q: float) -> float:
    """``np.percentile(img, q)`` (its default linear method, the same float), from one partial
    sort: numpy's percentile costs ~60 us on an eye's work image, this ~5 us."""
    a = img.ravel()
    pos = q / 100.0 * (a.size - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, a.size - 1)
    part = np.partition(a, (lo, hi))
    va, vb = float(part[lo]), float(part[hi])
    t = pos - lo
    d = vb - va
    return vb - d * (1.0 - t) if t >= 0.5 else va + d * t


def refine_pupil(gray: np.ndarray, roi: Rect, xy: tuple[float, float], gain: float = 1.0) -> tuple[float, float]:
    """The pupil ``xy`` (image pixels) re-rated at a finer resolution than the work image.

    The detector chooses its candidates on a work image of ``work_px`` (48) columns, where one
    pixel is ~0.02 IPD and the parabola through the lattice maximum's neighbours is all the
    sub-pixel information: the brow raise moves the pupil-to-brow distance by a few
    hundredths of an IPD.  So the same rating (Timm & Barth objective x darkness) is
    evaluated once more around the chosen pupil, on the source resampled to ``REFINE_PX``
    columns per eye-ROI width (a fixed scale, so every kernel and mask is the same each
    frame): the gradients within ``REFINE_WIN`` iris radii (the iris rim and the lid edges
    next to it; every one above the threshold, 300-600 of them, not only the strongest few
    as on the work image), the darkness blurred at ``REFINE_SIGMA`` (tighter than the work
    image's), on the whole pixels within ``REFINE_GRID`` rows and ``REFINE_COLS // 2``
    columns of the pupil, then the parabola through the best pixel's column.  The
    darkness enters squared: the objective alone is flat over the iris when the lids cut its
    rim (a long lid edge points the same way for every centre below it), the darkness peaks
    where the iris is.  Only y is replaced (the refined x cost marker-less r gaze on the dev
    clips); candidate choice, two-eye check and temporal prior stay on the work image.  Near
    the image border or without gradients: ``xy`` unchanged.
    """
    rw = float(roi[2])
    if rw < 8:
        return xy
    rf = _refiner()
    n, g = rf.n, REFINE_GRID
    src = max(4, int(round(n * rw / REFINE_PX)))     # source pixels resampled to n
    xa, ya = int(round(xy[0])) - src // 2, int(round(xy[1])) - src // 2
    if xa < 0 or ya < 0 or xa + src > gray.shape[1] or ya + src > gray.shape[0]:
        return xy
    k = n / src
    crop = cv2.resize(gray[ya:ya + src, xa:xa + src], (n, n), interpolation=cv2.INTER_LINEAR)
    if gain != 1.0:  # the candidates' exposure gain (PupilDetector._exposure_gain)
        crop = cv2.convertScaleAbs(crop, alpha=gain)
    # strong gradients in the window (as :func:`_gradients`, on the fixed disc, but all of them
    # above the threshold, not only the strongest few: the strongest are the lash line's and a
    # glint's, the iris rim's weaker ones then decide less): the blur and the Sobel in one
    # separable filter per axis
    gx = cv2.sepFilter2D(crop, cv2.CV_32F, rf.k_diff, rf.k_smooth)
    gy = cv2.sepFilter2D(crop, cv2.CV_32F, rf.k_smooth, rf.k_diff)
    # the grid around the pupil's position in the crop
    u0, v0 = (xy[0] - xa + 0.5) * k - 0.5, (xy[1] - ya + 0.5) * k - 0.5
    r = rf.reach
    iu = min(max(int(round(u0)), g + r), n - 1 - g - r)
    iv = min(max(int(round(v0)), g + r), n - 1 - g - r)
    # the gradients above mean + 0.3 sd of the disc's magnitudes, their objective on the grid,
    # times the darkness at the grid only (the separable Gaussian as two small matrix products)
    sc = K.refine_rating(gx, gy, crop, rf.disc, rf.dx, rf.dy, rf.ox, rf.oy, iu, iv, rf.band, rf.band_cols, r,
                         REFINE_DARK_POW)
    if sc.size == 0:
        return xy
    c = REFINE_COLS // 2
    j = int(np.argmax(sc))
    m = 2 * c + 1
    jy, jx = min(max(j // m, 1), 2 * g - 1), j % m
    dv = _parabola1(float(sc[(jy - 1) * m + jx]), float(sc[jy * m + jx]), float(sc[(jy + 1) * m + jx]))
    return (xy[0], ya + (iv + jy - g + dv + 0.5) / k - 0.5)


@dataclass(frozen=True, slots=True)
class _Refiner:
    """The refinement's fixed geometry at REFINE_PX (see :func:`refine_pupil`)."""

    n: int                # crop size (pixels at the refinement scale)
    reach: int            # darkness blur reach (3 sigma)
    k_smooth: np.ndarray  # the gradients' blur convolved with Sobel's [1 2 1] ...
    k_diff: np.ndarray    # ... and with its [-1 0 1]
    disc: np.ndarray      # flat indices of the gradient window (REFINE_WIN iris radii)
    dx: np.ndarray        # their columns, rows (float32)
    dy: np.ndarray
    ox: np.ndarray        # grid offsets (row-major)
    oy: np.ndarray
    band: np.ndarray      # (2 g + 1, 2 g + 1 + 2 reach): the Gaussian rows for the grid's pixels
    band_cols: np.ndarray  # (2 c + 1, 2 c + 1 + 2 reach): the same for its columns (c = REFINE_COLS // 2)


@functools.lru_cache(maxsize=1)
def _refiner() -> _Refiner:
    g = REFINE_GRID
    ri = IRIS_R * REFINE_PX
    sigma = REFINE_SIGMA * REFINE_PX
    reach = int(math.ceil(3.0 * sigma))
    # the crop holds the gradient window (+1: the Sobel) and the darkness blur's reach around
    # the grid (+1: the grid may sit a pixel off the crop's centre)
    h = int(math.ceil(max(REFINE_WIN * ri + 1.0, g + reach + 1.0)))
    n = 2 * h + 1
    yy, xx = np.mgrid[0:n, 0:n]
    inside = ((xx - h) ** 2 + (yy - h) ** 2).ravel() <= (REFINE_WIN * ri) ** 2
    disc = np.flatnonzero(inside)
    c = REFINE_COLS // 2
    oy, ox = (a.ravel().astype(np.float32) for a in np.mgrid[-g:g + 1, -c:c + 1])
    kern = cv2.getGaussianKernel(2 * reach + 1, sigma, cv2.CV_32F).ravel()
    band = np.zeros((2 * g + 1, 2 * g + 1 + 2 * reach), np.float32)
    for i in range(2 * g + 1):
        band[i, i:i + 2 * reach + 1] = kern
    gs = max(0.6, 0.35 * sigma)
    gk = cv2.getGaussianKernel(int(round(gs * 6 + 1)) | 1, gs, cv2.CV_64F).ravel()
    k_smooth = np.convolve(gk, [1.0, 2.0, 1.0]).astype(np.float32)
    k_diff = np.convolve(gk, [-1.0, 0.0, 1.0]).astype(np.float32)  # (filters correlate: right minus left)
    band_cols = np.ascontiguousarray(band[g - c: g + c + 1, g - c: g + c + 2 * reach + 1])
    return _Refiner(n, reach, k_smooth, k_diff, disc,
                    xx.ravel()[disc].astype(np.float32), yy.ravel()[disc].astype(np.float32), ox, oy, band,
                    band_cols)


def _parabola1(a: float, b: float, c: float) -> float:
    """Vertex offset (-0.5..0.5) of the parabola through (-1, a), (0, b), (1, c)."""
    den = a - 2.0 * b + c
    return min(max(0.5 * (a - c) / den, -0.5), 0.5) if den < -1e-12 else 0.0


class PupilDetector:
    """CDF pupil detector for the two eye ROIs (``detect_pair``) or one (``detect``)."""

    def __init__(self, config: PupilConfig | None = None) -> None:
        self.cfg = config or PupilConfig()
        self._ring_cache: dict[tuple[int, int, bool], tuple[np.ndarray, int]] = {}
        self._disc_cache: dict[int, np.ndarray] = {}
        self._below_k: dict[tuple[int, int, int], np.ndarray] = {}
        self._edge_cache: dict[tuple[int, float], np.ndarray] = {}
        self._mgrid: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        #: last accepted pupil per eye (inner_right) in work-width units from the ROI's top-left
        self._prev: dict[bool, tuple[float, float]] = {}
        #: per eye: the low-passed bright level of its ROI (see EXPOSURE_LEVEL)
        self._level: dict[bool, float] = {}
        #: pair state: long-term IPD in face-box widths (0 = unknown), last pupil-line angle
        self._ipd_w = 0.0
        self._pairs = 0
        self._roll: float | None = None
        #: pair calls since the last accepted pair (the roll reference's age)
        self._since = 0
        #: typical (long-term) best rating per eye, for the closed-eye test
        self._typ: dict[bool, float] = {}
        #: face-box centre at each eye's last confident output (where a hold would stay)
        self._held_at: dict[bool, tuple[float, float]] = {}
        #: the pupil line's angle (radians, image axes) of the pair accepted by the last
        #: ``detect_pair`` call, None when it accepted none
        self.pair_roll: float | None = None

    def reset(self) -> None:
        self._prev.clear()
        self._level.clear()
        self._typ.clear()
        self._held_at.clear()
        self._ipd_w, self._pairs, self._roll = 0.0, 0, None
        self._since = 0
        self.pair_roll = None

    def turn(self, angle: float) -> None:
        """The images from now on are turned by ``angle`` radians (counter-clockwise on screen:
        the pipeline's upright frame for a tilted head): the pair check's reference pupil line
        turns with them.  The other priors are ROI-relative and stay."""
        if self._roll is not None and angle:
            self._roll -= angle

    # -- one eye ---------------------------------------------------------------------------------
    def detect(self, gray: np.ndarray, roi: Rect, inner_right: bool) -> EyeObs:
        """The best candidate of one eye (temporal prior, no two-eye check)."""
        c = self._candidates(gray, roi, inner_right)
        if c is None:
            return EyeObs(None, 0.0)
        self._prev[inner_right] = (float(c.work[0, 0]) / c.w, float(c.work[0, 1]) / c.w)
        return EyeObs(self._refine(gray, roi, c, 0), c.conf)

    # -- both eyes -------------------------------------------------------------------------------
    def detect_pair(self, gray: np.ndarray, rois: dict[str, Rect],
                    box: tuple[float, float, float, float],
                    avoid: list[tuple[float, float, float]] | None = None,
                    roll_hint: tuple[float, float] | None = None) -> dict[str, EyeObs]:
        """Pupils of ``eye_r`` (image left) and ``eye_l`` (image right) from their ROIs.

        Each eye gives its best few candidates; the pair that is best rated *and*
        geometrically consistent wins: inter-pupil distance near its long-term value
        (relative to the face box width) and pupil line near the last one (head roll moves
        slowly between frames; it also keeps the two pupils vertically consistent).  An eye
        whose best consistent candidate is still off (or much weaker than usual: a closed
        eye) gets a lowered confidence, so the post-processor's fixation holds it.

        ``avoid``: ``(x, y, radius)`` discs of ``gray`` that are no pupil (marker mode: the
        stickers on the brows, which are dark blobs on a pale face, and a low brow brings them
        into the eye's region); a candidate within one is rated AVOID_FACTOR as high.

        ``roll_hint``: ``(angle, sigma)``, radians in ``gray``'s axes, an independent estimate
        of the pupil line (the pipeline's, from the mouth corners' line:
        :meth:`~server.tracking.upright.RollTracker.hint`).  It is combined with the last pair's
        line as two independent normal estimates (precision-weighted), so a pupil line that
        drifts away from the head's over several frames, one small step at a time, is caught.
        """
        self.pair_roll = None
        cands = {side: self._candidates(gray, rois[f"eye_{side}"], side == "r", avoid) for side in ("r", "l")}
        out: dict[str, EyeObs] = {"r": EyeObs(None, 0.0), "l": EyeObs(None, 0.0)}
        cr, cl = cands["r"], cands["l"]
        bw = float(box[2])
        if cr is None or cl is None or bw <= 1:
            for side, c in cands.items():
                if c is not None:
                    self._accept(side == "r", c, 0)
                    opened = self._open(side == "r", c, 0)
                    out[side] = EyeObs(self._refine(gray, rois[f"eye_{side}"], c, 0), c.conf * opened,
                                       valid=opened >= 1.0)
                    if out[side].conf >= WILD_CONF and bw > 1:
                        self._held_at[side == "r"] = (float(box[0]) + 0.5 * bw, float(box[1]) + 0.5 * float(box[3]))
            return out
        settled = self._pairs >= PAIR_SETTLE
        ipd_ref = self._ipd_w if self._ipd_w > 0 else IPD_BOX
        sig_ipd = IPD_SIGMA if settled else 2.0 * IPD_SIGMA
        roll_ref = self._roll if self._roll is not None else 0.0
        # the reference is the last accepted pair's line: the longer ago, the more the head
        # may have rolled since (a random walk: sigma grows with the root of the frames)
        sig_roll = math.radians(ROLL_SIGMA_DEG * math.sqrt(1.0 + ROLL_AGE * self._since)
                                if self._roll is not None else ROLL_SIGMA0_DEG)
        if roll_hint is not None and self._roll is not None:
            wa, wb = 1.0 / (sig_roll * sig_roll), 1.0 / (roll_hint[1] * roll_hint[1])
            roll_ref += wb / (wa + wb) * wrap_angle(roll_hint[0] - roll_ref)
            sig_roll = 1.0 / math.sqrt(wa + wb)
        # the best-rated consistent pair: its consistency, distance (box widths), angle, vector
        i, j, ok, dist_ij, ang_ij, dx_ij, dy_ij = K.pair_rating(cr.xy, cl.xy, cr.score, cl.score, bw, ipd_ref,
                                                                sig_ipd, roll_ref, sig_roll)
        d_ij = (dx_ij, dy_ij)
        both_open = min(self._open(True, cr, int(i)), self._open(False, cl, int(j))) >= 1.0
        if ok >= PAIR_OK and both_open:
            self._since = 0
            self._pairs += 1
            a = max(1.0 / self._pairs, IPD_ALPHA)
            self._ipd_w = dist_ij if self._ipd_w <= 0 else self._ipd_w + a * (dist_ij - self._ipd_w)
            self._roll = self.pair_roll = ang_ij
        else:
            self._since += 1
        for side, c, k in (("r", cr, int(i)), ("l", cl, int(j))):
            opened = self._open(side == "r", c, k)
            conf = prior_conf = c.conf * opened
            vouched = opened >= 1.0
            if ok < PAIR_OK:
                # one of the two is wild: the one rated lower (relative to its usual rating)
                # is not the next frame's prior, and loses confidence (the post-processor
                # then holds its last pupil) unless the head moved further since that pupil
                # than the pair misses by: then a hold would be further off than the
                # detection (a fast head move); the other one stands
                other = cl if side == "r" else cr
                ko = int(j) if side == "r" else int(i)
                mine = float(c.score[k]) / max(self._typ.get(side == "r", float(c.score[k])), 1e-9)
                theirs = float(other.score[ko]) / max(self._typ.get(side != "r", float(other.score[ko])), 1e-9)
                if mine <= theirs:
                    prior_conf = conf * ok / PAIR_OK
                    if self._hold_better(side == "r", d_ij, ipd_ref * bw, roll_ref, box):
                        conf = prior_conf
                        vouched = False
            if prior_conf >= WILD_CONF:
                # only an open, consistent eye is the next frame's prior
                self._accept(side == "r", c, k)
            if conf >= WILD_CONF:
                self._held_at[side == "r"] = (float(box[0]) + 0.5 * bw, float(box[1]) + 0.5 * float(box[3]))
            out[side] = EyeObs(self._refine(gray, rois[f"eye_{side}"], c, k), float(conf), valid=vouched)
        return out

    def _hold_better(self, key: bool, d: tuple[float, float], ipd_px: float, roll: float,
                     box: tuple[float, float, float, float]) -> bool:
        """Whether holding this eye's last confident pupil (what a low confidence makes the
        post-processor do) is expected to be closer than its inconsistent detection: the
        detection is off by about the pair's miss (its pupil-to-pupil vector against the
        reference one), a hold by the head's motion since that pupil (the face box's move)."""
        at = self._held_at.get(key)
        if at is None:
            return True
        miss = math.hypot(float(d[0]) - ipd_px * math.cos(roll), float(d[1]) - ipd_px * math.sin(roll))
        moved = math.hypot(float(box[0]) + 0.5 * float(box[2]) - at[0], float(box[1]) + 0.5 * float(box[3]) - at[1])
        return moved < miss

    def _refine(self, gray: np.ndarray, roi: Rect, c: _Cands, k: int) -> tuple[float, float]:
        """Candidate ``k``'s output position: refined on the source pixels (:func:`refine_pupil`).
        A refinement that lands near its grid's top or bottom row (within REFINE_EDGE of the
        grid's half height) is repeated from there, up to REFINE_STEPS times: the best row lay
        at or beyond the grid's edge.  The work-image position stays the next frame's prior and
        the pair check's input."""
        prev = (float(c.xy[k, 0]), float(c.xy[k, 1]))
        xy = refine_pupil(gray, roi, prev, c.gain)
        edge = REFINE_EDGE * REFINE_GRID * float(roi[2]) / REFINE_PX  # source px
        for _ in range(REFINE_STEPS):
            if abs(xy[1] - prev[1]) < edge:
                break
            prev, xy = xy, refine_pupil(gray, roi, xy, c.gain)
        return xy

    def _open(self, key: bool, c: _Cands, k: int) -> float:
        """Closed-eye factor: the rating relative to this eye's typical rating (0..1)."""
        typ = self._typ.get(key)
        s = float(c.score[k])
        if typ is None:
            return 1.0
        return float(min(1.0, s / (OPEN_FRAC * typ)))

    def _accept(self, key: bool, c: _Cands, k: int) -> None:
        self._prev[key] = (float(c.work[k, 0]) / c.w, float(c.work[k, 1]) / c.w)
        s = float(c.score[k])
        typ = self._typ.get(key)
        self._typ[key] = s if typ is None else typ + TYP_ALPHA * (s - typ)

    # -- candidates ------------------------------------------------------------------------------
    def _ring(self, h: int, w: int, inner_right: bool) -> tuple[np.ndarray, int]:
        """Integer radius grid from the lower inner corner, and the number of radii (every
        radius 0..max occurs on the integer grid: the ring of radius r holds the pixel (r, 0)
        or the row/column through the corner)."""
        key = (h, w, inner_right)
        r = self._ring_cache.get(key)
        if r is None:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            cx = w - 1 if inner_right else 0
            rad = np.sqrt((xx - cx) ** 2 + (yy - (h - 1)) ** 2).astype(np.int32)
            r = self._ring_cache[key] = (rad, int(rad.max()) + 1)
        return r

    def _candidates(self, gray: np.ndarray, roi: Rect, inner_right: bool,
                    avoid: list[tuple[float, float, float]] | None = None) -> _Cands | None:
        x0, y0, rw, rh = roi
        # (a caller's ROI may reach beyond the image: cut to it, its far edges kept)
        x1, y1 = x0 + rw, y0 + rh
        x0, y0 = max(0, x0), max(0, y0)
        crop = gray[y0:max(y0, y1), x0:max(x0, x1)]
        rh, rw = crop.shape[:2]
        if rw < 8 or rh < 8:
            return None
        s = min(1.0, self.cfg.work_px / rw)
        img = crop if s >= 1.0 else cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        gain = self._exposure_gain(img, inner_right)
        if gain != 1.0:
            img = cv2.convertScaleAbs(img, alpha=gain)  # (a new image: ``gray`` is never written)
        h, w = img.shape
        # blur at the iris' scale (diameter ~0.2 IPD ~ 0.22 of the eye ROI width), invert:
        # the darkness maximum is then the iris centre, not a lash or a lid shadow
        sigma = IRIS_SIGMA * w
        blurred = gauss_u8(img, sigma)  # (the darkness is 255 - blurred)
        # 2. restrict to the eye: grow a disc from the lower inner corner; every ring's maximum
        # darkness, smoothed along the radius
        rad, nr = self._ring(h, w, inner_right)
        ring = cv2.GaussianBlur(K.ring_darkness(blurred, rad, nr), (5, 1), 0).ravel()
        # the first ring maximum that stands out stops the disc (the corner itself, bare skin,
        # is not the eye), grown by REACH_MARGIN; and below the brow line: in the average face
        # the brows end ~0.45 of the eye ROI's height from its top, the pupils sit at 0.57-0.80
        # of it.  3. CDF threshold: the darkest fraction of the disclosed pixels; 4. maximum
        # search: the 95 % threshold of their min..max range, the lower of the two
        region, above, blobs = (np.empty((h, w), np.uint8) for _ in range(3))
        ok, med, vmax = K.eye_region(blurred, rad, ring, nr, max(1, int(0.2 * w)), int(round(REACH_MARGIN * w)),
                                     int(EYE_TOP_FRAC * h), self.cfg.cdf_fraction, self.cfg.peak_fraction,
                                     region, above, blobs)
        if not ok:
            return None
        # 5. candidates: the CDF blobs grown by half an iris radius (a pale iris is wider
        # than its dark blob) and a window around the last pupil, on a 2-px lattice
        ri = IRIS_R * w
        cand = cv2.dilate(blobs, self._disc(max(1, int(round(0.5 * ri)))))
        prev = self._prev.get(inner_right)
        px, py = (prev[0] * w, prev[1] * w) if prev is not None else (0.0, 0.0)
        cxs, cys = K.lattice(cand, region, px, py, prev is not None, ri * ri)
        # the rating's temporal prior (the pupil moved little since the last frame, ROI-relative):
        # around (px, py), weight, 2 sigma^2 in work pixels
        prior = (px, py, prev is not None and PRIOR_WEIGHT > 0, PRIOR_WEIGHT, 2.0 * (PRIOR_SIGMA * w) ** 2)
        g = _gradients(img, region, sigma, MAX_GRAD)
        if g is None:
            return None
        fmap = self._factors(blurred, above, med, ri, w, h)
        if avoid:
            r_top = int(EYE_TOP_FRAC * h) - 2  # fmap is 0 above (a brow sticker mostly is)
            for ax, ay, ar in avoid:
                # source -> work pixel centres; only the disc's bounding square, where it
                # reaches the part of the ROI that the candidates can be in
                wx, wy, wr = (ax - x0 + 0.5) * s - 0.5, (ay - y0 + 0.5) * s - 0.5, ar * s
                bx0, bx1 = max(0, int(math.floor(wx - wr))), min(w, int(math.ceil(wx + wr)) + 1)
                by0, by1 = max(r_top, 0, int(math.floor(wy - wr))), min(h, int(math.ceil(wy + wr)) + 1)
                if bx1 <= bx0 or by1 <= by0:
                    continue
                sub = fmap[by0:by1, bx0:bx1]
                yy, xx = self._grid(h, w)
                near = (xx[by0:by1, bx0:bx1] - wx) ** 2 + (yy[by0:by1, bx0:bx1] - wy) ** 2 <= wr * wr
                sub[near] *= AVOID_FACTOR
        # the rating: objective x the per-pixel factors (_factors) x the temporal prior
        score = K.rate(*g, cxs, cys, fmap, *prior)
        # the best few, an iris diameter apart (non-maximum suppression); sub-pixel: the rating
        # on the 5x5 pixels around each lattice maximum (one evaluation for all picks), the best
        # of them refined by a parabola through its neighbours
        xy, work, best = K.best_candidates(*g, cxs, cys, score, np.argsort(-score)[: 4 * TOP_K], fmap, *prior,
                                           4.0 * ri * ri, TOP_K, x0, y0, s)
        if not len(best):
            return None
        contrast = (vmax - med) / 255.0
        return _Cands(xy, work, best, float(min(1.0, contrast * 4.0)), w, gain)

    def _exposure_gain(self, img: np.ndarray, key: bool) -> float:
        """The gain that brings this eye's low-passed bright level to EXPOSURE_LEVEL (see there)."""
        level = percentile_u8(img, EXPOSURE_PCT)
        last = self._level.get(key)
        if last is not None:
            level = last + EXPOSURE_ALPHA * (level - last)
        self._level[key] = level
        if level <= 0.0:
            return EXPOSURE_GAIN_MAX
        return min(EXPOSURE_GAIN_MAX, max(1.0 / EXPOSURE_GAIN_MAX, EXPOSURE_LEVEL / level))

    def _factors(self, blurred: np.ndarray, above: np.ndarray, med: float, ri: float,
                 w: int, h: int) -> np.ndarray:
        """Per work pixel: darkness x ROI-side x hair x brow factor (the rating's parts that do
        not depend on the gradients or the last pupil), one map per eye and frame.  Only the
        rows the candidates and their refinement windows can reach (from 2 above the brow
        line down) are filled; the rows above are 0."""
        r0 = max(0, int(EYE_TOP_FRAC * h) - 2)
        f = np.zeros((h, w), np.float32)
        # an iris is never cut by the ROI's side: a dark blob at the side is hair or the
        # background (and its gradients only ever cover half a disc)
        # hair when the blob under the centre touches the ROI's border or runs upward more
        # than HAIR_UP iris diameters above the centre
        up = HAIR_UP * 2.0 * ri
        lab, top = _hair_labels(above, ri, w, h, up)
        # the brow: the eye (something about as dark) lies below it
        # ... and the brow is a band: dark beside it too (an iris has the bright sclera left
        # and right of it, so a glasses rim below an iris does not make it a brow)
        # (both: the lesser of the two darknesses, below and beside, decides)
        K.factors(blurred, self._below(blurred, ri)[r0:], self._edge(w, ri),
                  lab if lab is not None else _NO_LABELS, top, lab is not None, r0, up, HAIR_FACTOR,
                  max(1, int(round(BAND_SIDE * ri))), med, BELOW_LO, BELOW_HI, BROW_FACTOR, f)
        return f

    def _edge(self, w: int, ri: float) -> np.ndarray:
        """ROI-side factor per work column: 0 at the side, 1 from BORDER_IRIS iris radii in."""
        e = self._edge_cache.get((w, ri))
        if e is None:
            xs = np.arange(w, dtype=np.float32)
            e = np.minimum(xs, (w - 1) - xs) / (BORDER_IRIS * ri)
            e = self._edge_cache[(w, ri)] = np.minimum(np.maximum(e, 0.0), 1.0).astype(np.float32)
        return e

    def _below(self, blurred: np.ndarray, ri: float) -> np.ndarray:
        """Per pixel: the maximum darkness (255 - ``blurred``) BELOW_FROM..BELOW_TO iris radii
        below it, within an iris radius sideways (nothing beyond the ROI's bottom)."""
        a, b, r = int(round(BELOW_FROM * ri)), int(round(BELOW_TO * ri)), max(1, int(round(ri)))
        k = self._below_k.get((a, b, r))
        if k is None:
            k = self._below_k[(a, b, r)] = np.ones((b - a + 1, 2 * r + 1), np.uint8)
        # brightness minimum over rows y..y+(b-a) (a rectangle: OpenCV's separable path),
        # then moved up by a rows: row y holds rows y+a..y+b
        m = cv2.erode(blurred, k, anchor=(r, 0), borderType=cv2.BORDER_CONSTANT, borderValue=255)
        out = np.zeros(blurred.shape, np.float32)
        if a < blurred.shape[0]:
            np.subtract(255.0, m[a:], out=out[: blurred.shape[0] - a], dtype=np.float32)
        return out

    def _grid(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        g = self._mgrid.get((h, w))
        if g is None:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            g = self._mgrid[(h, w)] = (yy, xx)
        return g

    def _disc(self, r: int) -> np.ndarray:
        k = self._disc_cache.get(r)
        if k is None:
            k = self._disc_cache[r] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return k


def _hair_labels(mask: np.ndarray, ri: float, w: int, h: int, up: float | None = None
                 ) -> tuple[np.ndarray | None, np.ndarray]:
    """Dark blobs of ``mask`` (whole ROI) for the hair test: a label map (grown by half an
    iris radius, as the candidates are grown from the blobs) and each label's top row; a
    blob touching the ROI's top border gets top = -inf (hair whatever the centre).
    Label 0 (no blob) has top = +inf (never hair).  With ``up`` (the test's rise in pixels)
    the label map is None when no pixel can fail the test (no blob at the top border, none
    whose grown extent spans more than ``up`` rows)."""
    # 16-bit labels when they cannot overflow (fewer pixels than 65535; the work image has
    # ~2500): the same labels, cheaper
    ltype = cv2.CV_16U if mask.size < 65535 else cv2.CV_32S
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8, ltype=ltype)
    r = max(1, int(round(0.5 * ri)))
    top, needed = K.hair_tops(stats, r, 0.0 if up is None else up, up is not None)
    if not needed:
        return None, top
    # the label maximum over the disc (uint16 dilates directly; 32-bit labels via float32)
    grown = cv2.dilate(lab, _ellipse(r)) if lab.dtype == np.uint16 else \
        cv2.dilate(lab.astype(np.float32), _ellipse(r)).astype(np.int32)
    K.fill_background(lab, grown)
    return lab, top


@functools.lru_cache(maxsize=16)
def _ellipse(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
