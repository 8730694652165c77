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
5. the best-rated blob (darkness x size, near the eye's expected row) is the pupil, its
   darkness-weighted centroid the pupil centre (sub-pixel).

Eye corners: the eye opening (iris + lash line) is the dark blob through the pupil in a
looser CDF threshold of a band around the pupil row; its horizontal extremes (centroid
of the three extreme points, as for the brows) are the corners.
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


@dataclass(slots=True)
class EyeObs:
    pupil: tuple[float, float] | None
    conf: float
    inner: tuple[float, float] | None = None   # corner on the nose side
    outer: tuple[float, float] | None = None
    corner_conf: float = 0.0


def _extreme_centroid(xs: np.ndarray, ys: np.ndarray, k: int, take_min: bool) -> tuple[float, float]:
    order = np.argsort(xs)
    sel = order[:k] if take_min else order[-k:]
    return float(xs[sel].mean()), float(ys[sel].mean())


class PupilDetector:
    """CDF pupil detector for one eye ROI; ``inner_right`` tells where the nose is."""

    def __init__(self, config: PupilConfig | None = None) -> None:
        self.cfg = config or PupilConfig()
        self._grid_cache: dict[tuple[int, int, bool], np.ndarray] = {}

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
        n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return EyeObs(None, 0.0)
        darkf = dark.astype(np.float32)
        best, best_score = -1, -1.0
        for i in range(1, n):
            area = stats[i, cv2.CC_STAT_AREA]
            if area < 2:
                continue
            m = labels == i
            score = float(darkf[m].sum() - level * area)
            if score > best_score:
                best, best_score = i, score
        if best < 0:
            return EyeObs(None, 0.0)
        m = labels == best
        wts = darkf[m] - level + 1.0
        ys, xs = np.nonzero(m)
        px = float((xs * wts).sum() / wts.sum())
        py = float((ys * wts).sum() / wts.sum())
        contrast = (vmax - float(np.median(vals))) / 255.0
        conf = float(min(1.0, contrast * 4.0))
        pupil = (x0 + (px + 0.5) / s - 0.5, y0 + (py + 0.5) / s - 0.5)
        inner, outer, cconf = self._corners(dark, px, py, w, h, inner_right)
        to_src = (lambda p: None if p is None else (x0 + (p[0] + 0.5) / s - 0.5, y0 + (p[1] + 0.5) / s - 0.5))
        return EyeObs(pupil, conf, to_src(inner), to_src(outer), cconf)

    def _corners(self, dark: np.ndarray, px: float, py: float, w: int, h: int, inner_right: bool
                 ) -> tuple[tuple[float, float] | None, tuple[float, float] | None, float]:
        """Eye corners: extremes of the dark eye-opening blob through the pupil."""
        half = max(2, int(round(0.12 * w)))
        y0, y1 = max(0, int(py) - half), min(h, int(py) + half + 1)
        band = dark[y0:y1]
        if band.size < 10:
            return None, None, 0.0
        level = np.quantile(band, 0.70)
        mask = (band >= level).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        ix, iy = min(w - 1, max(0, int(round(px)))), min(y1 - y0 - 1, max(0, int(round(py)) - y0))
        lab = labels[iy, ix]
        if lab == 0:
            return None, None, 0.0
        ys, xs = np.nonzero(labels == lab)
        if xs.size < 6:
            return None, None, 0.0
        left = _extreme_centroid(xs.astype(np.float64), ys.astype(np.float64) + y0, 3, True)
        right = _extreme_centroid(xs.astype(np.float64), ys.astype(np.float64) + y0, 3, False)
        inner, outer = (right, left) if inner_right else (left, right)
        return inner, outer, 0.5
