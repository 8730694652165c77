"""Pupil detector: the paper's CDF method (section 3.3.2), plus eye corners.

Per eye ROI (which also holds the brow and, at the top, maybe hair):

1. the ROI is scaled to a small work size, blurred and inverted (dark = high);
2. *restrict to the eye*: a disc grows from the ROI's lower inner corner (nose side, bare
   skin).  For every radius the maximum darkness on that ring is measured; the first
   ring-maximum that stands out (the eye: iris/pupil) stops the growth, so the brow and
   the hair above it are masked out (they can be darker than the pupil);
3. the CDF threshold keeps the darkest ``cdf_fraction`` of the disclosed pixels;
4. maximum search: the candidates are the kept pixels above ``peak_fraction`` of the
   min..max darkness range (at least the CDF set's darkest blob), as connected blobs;
5. best-rated candidate: the CDF blobs, dilated by an iris radius (a pale iris is wider
   than its dark blob), are rated by the Timm & Barth (2011) gradient objective x darkness
   x a soft temporal prior (last pupil, ROI-relative); the maximum, refined to sub-pixel
   by the centroid of the objective's top, is the pupil centre.

Eye corners are not measured here: the dark blob through the pupil moved with the pupil
(gaze ~0).  They are head-fixed, see :mod:`server.tracking.eyes`; ``EyeObs.inner/outer``
stay None.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import PupilConfig
from .rois import Rect


#: Gaussian sigma of the pupil blur as a fraction of the eye ROI width: a quarter of the
#: iris diameter (iris ~11.7 mm, IPD ~63 mm -> 0.19 IPD; eye ROI width = 0.318 W ~ 0.85 IPD)
IRIS_SIGMA = 0.035
#: rows of the eye ROI above this fraction of its height hold the brow, not the eye
EYE_TOP_FRAC = 0.45
#: the disc is opened this far (fraction of the ROI width, ~1.5 iris diameters) beyond the
#: first dark ring, so the whole iris is disclosed even when the ring hit its inner edge
REACH_MARGIN = 0.33


#: temporal prior: weight (the rest is flat) and sigma (fraction of the eye ROI width, ~0.2
#: IPD: a saccade moves the iris at most about its own diameter between frames)
PRIOR_WEIGHT = 0.5
PRIOR_SIGMA = 0.22
#: sub-pixel centre: centroid of the objective above this fraction of its maximum
SUBPIX_FRAC = 0.8
#: iris radius as a fraction of the eye ROI width (iris diameter ~0.19 IPD, ROI ~0.86 IPD)
IRIS_R = 0.11


def timm_barth(img: np.ndarray, region: np.ndarray, sigma: float, darkf: np.ndarray,
               max_grad: int = 160, centres: np.ndarray | None = None) -> np.ndarray:
    """Timm & Barth (2011) eye-centre objective on ``img`` for the pixels of ``region``.

    For a centre c: mean over strong gradients g_i at x_i of max(0, d_i . g_i)^2, d_i the
    unit vector c -> x_i (the iris is darker than the sclera: its edge gradients point
    away from the centre), weighted by the darkness at c.  Vectorised: centres x gradients;
    gradients come from ``region``, the objective is evaluated at ``centres`` (default:
    ``region``), -1 elsewhere.
    """
    sm = cv2.GaussianBlur(img, (0, 0), max(0.6, 0.35 * sigma)).astype(np.float32)
    gx = cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    grow = cv2.dilate(region.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    mv = mag[grow]
    out = np.full(img.shape, -1.0, np.float32)
    if mv.size < 8:
        return out
    thr = float(mv.mean() + 0.3 * mv.std())
    gys, gxs = np.nonzero(grow & (mag > thr))
    if gxs.size < 4:
        return out
    gm = mag[gys, gxs]
    if gxs.size > max_grad:
        keep = np.argpartition(gm, -max_grad)[-max_grad:]
        gys, gxs, gm = gys[keep], gxs[keep], gm[keep]
    ux, uy = gx[gys, gxs] / gm, gy[gys, gxs] / gm
    cys, cxs = np.nonzero(region if centres is None else centres)
    dx = gxs[None, :] - cxs[:, None].astype(np.float32)
    dy = gys[None, :] - cys[:, None].astype(np.float32)
    nrm = np.sqrt(dx * dx + dy * dy) + 1e-6
    dot = np.maximum(0.0, (dx * ux[None, :] + dy * uy[None, :]) / nrm)
    obj = (dot * dot).mean(axis=1)
    out[cys, cxs] = obj * darkf[cys, cxs]
    return out


@dataclass(slots=True)
class EyeObs:
    pupil: tuple[float, float] | None
    conf: float
    inner: tuple[float, float] | None = None   # corner on the nose side
    outer: tuple[float, float] | None = None
    corner_conf: float = 0.0


class PupilDetector:
    """CDF pupil detector for one eye ROI; ``inner_right`` tells where the nose is."""

    def __init__(self, config: PupilConfig | None = None) -> None:
        self.cfg = config or PupilConfig()
        self._grid_cache: dict[tuple[int, int, bool], np.ndarray] = {}
        self._disc_cache: dict[int, np.ndarray] = {}
        self._mgrid: dict[tuple[int, int], np.ndarray] = {}
        #: last pupil per eye (inner_right) in ROI-width units from the ROI's top-left
        self._prev: dict[bool, tuple[float, float]] = {}

    def _radius(self, h: int, w: int, inner_right: bool) -> np.ndarray:
        key = (h, w, inner_right)
        r = self._grid_cache.get(key)
        if r is None:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            cx = w - 1 if inner_right else 0
            r = np.sqrt((xx - cx) ** 2 + (yy - (h - 1)) ** 2).astype(np.int32)
            self._grid_cache[key] = r
        return r

    def detect(self, gray: np.ndarray, roi: Rect, inner_right: bool) -> EyeObs:
        x0, y0, rw, rh = roi
        if rw < 8 or rh < 8:
            return EyeObs(None, 0.0)
        crop = gray[y0:y0 + rh, x0:x0 + rw]
        s = min(1.0, self.cfg.work_px / rw)
        img = crop if s >= 1.0 else cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        h, w = img.shape
        # blur at the iris' scale (diameter ~0.2 IPD ~ 0.22 of the eye ROI width), invert:
        # the darkness maximum is then the iris centre, not a lash or a lid shadow
        sigma = IRIS_SIGMA * w
        dark = 255 - cv2.GaussianBlur(img, (0, 0), sigma)
        # 2. restrict to the eye: grow a disc from the lower inner corner
        rad = self._radius(h, w, inner_right)
        nr = int(rad.max()) + 1
        ring = np.zeros(nr, np.int32)
        np.maximum.at(ring, rad.ravel(), dark.ravel().astype(np.int32))
        ring = cv2.GaussianBlur(ring.astype(np.float32).reshape(1, -1), (1, 5), 0).ravel()
        lo, hi = float(ring.min()), float(ring.max())
        stop = nr - 1
        if hi - lo > 1e-3:
            level = lo + 0.5 * (hi - lo)
            r_start = int(0.2 * w)  # the corner itself (bare skin) is not the eye
            for r in range(max(1, r_start), nr - 1):
                if ring[r] >= level and ring[r] >= ring[r + 1] and ring[r] >= ring[r - 1]:
                    stop = r
                    break
        reach = stop + int(round(REACH_MARGIN * w))
        region = rad <= reach
        # and below the brow line: in the average face the brows end ~0.45 of the eye ROI's
        # height from its top, the pupils sit at 0.57-0.80 of it
        region[: int(EYE_TOP_FRAC * h)] = False
        vals = dark[region]
        if vals.size < 10:
            return EyeObs(None, 0.0)
        # 3. CDF threshold: the darkest fraction of the disclosed pixels
        cdf_level = np.quantile(vals, 1.0 - self.cfg.cdf_fraction)
        # 4. maximum search + 95 % threshold of the min..max range
        vmin, vmax = float(vals.min()), float(vals.max())
        peak_level = vmin + self.cfg.peak_fraction * (vmax - vmin)
        level = min(float(cdf_level), peak_level)
        mask = ((dark >= level) & region).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return EyeObs(None, 0.0)
        darkf = dark.astype(np.float32)
        px, py = self._refine(img, darkf, labels, region, w, inner_right)
        self._prev[inner_right] = (px / w, py / w)
        contrast = (vmax - float(np.median(vals))) / 255.0
        conf = float(min(1.0, contrast * 4.0))
        pupil = (x0 + (px + 0.5) / s - 0.5, y0 + (py + 0.5) / s - 0.5)
        return EyeObs(pupil, conf)

    def _refine(self, img: np.ndarray, darkf: np.ndarray, labels: np.ndarray, region: np.ndarray,
                w: int, key: bool) -> tuple[float, float]:
        # 5. best-rated candidate: CDF blobs rated by the Timm & Barth objective (iris edges
        # pointing away from the centre) x darkness, at their best pixel
        cand = labels > 0
        # the iris may extend an iris radius beyond the CDF blob (pale irises: the blob is
        # the dark pupil / lash part of it)
        r = max(1, int(round(IRIS_R * w)))
        cand = cv2.dilate(cand.astype(np.uint8), self._disc(r)) > 0
        cand &= region
        sc = timm_barth(img, region, IRIS_SIGMA * w, darkf, centres=cand)
        prev = self._prev.get(key)
        if prev is not None and PRIOR_WEIGHT > 0:
            # temporal prior: the pupil moved little since the last frame (ROI-relative)
            yy, xx = self._grid(*sc.shape)
            d2 = (xx - prev[0] * w) ** 2 + (yy - prev[1] * w) ** 2
            prior = (1.0 - PRIOR_WEIGHT) + PRIOR_WEIGHT * np.exp(-d2 / (2.0 * (PRIOR_SIGMA * w) ** 2))
            sc = np.where(sc > 0, sc * prior, sc)
        iy, ix = np.unravel_index(int(np.argmax(sc)), sc.shape)
        # sub-pixel: centroid of the objective's top within ~half an iris radius
        r = max(1, int(round(0.5 * IRIS_R * w)))
        ya, yb, xa, xb = max(0, iy - r), iy + r + 1, max(0, ix - r), ix + r + 1
        win = sc[ya:yb, xa:xb]
        top = float(sc[iy, ix])
        wts = np.clip(win - SUBPIX_FRAC * top, 0, None)
        yy, xx = np.mgrid[ya:ya + win.shape[0], xa:xa + win.shape[1]]
        sw = float(wts.sum())
        if sw <= 0:
            return float(ix), float(iy)
        cx, cy = float((xx * wts).sum() / sw), float((yy * wts).sum() / sw)
        return cx, cy

    def _grid(self, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
        g = self._mgrid.get((h, w))
        if g is None:
            g = self._mgrid[(h, w)] = np.mgrid[0:h, 0:w].astype(np.float32)
        return g[0], g[1]

    def _disc(self, r: int) -> np.ndarray:
        k = self._disc_cache.get(r)
        if k is None:
            k = self._disc_cache[r] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return k
