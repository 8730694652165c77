"""Eyebrow detector (the paper's section 3.3.3): coarse anchor, then fine shape.

The brow ROI is cut above the detected pupil (inside the eye region, lower border above
the eye), sized in inter-pupil distances (IPD) so it follows the face scale:
x from 0.62 IPD outward to 0.45 IPD inward of the pupil, y from 0.80 to 0.10 IPD above it.

- coarse: strong blur (removes wrinkles), vertical Sobel, adaptive threshold; the thickest
  blob of "dark below bright" response (the brow's upper edge) is the *anchor*;
- fine: Gaussian blur, Sobel, the brow's dark band (pixels darker than an Otsu threshold
  whose vertical gradient pattern is that of a band: bright above, dark inside); the blob
  nearest the anchor is the brow; its contour's extreme points give the corners (centroid of
  the three extreme points each side), and the middle point is the centre line of the blob
  at the middle column (the reference brow points are on the brow's centre line).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .config import BrowConfig
from .result import PointObs
from .rois import Rect

#: brow ROI around the pupil, in IPD: (outward, inward, top above pupil, bottom above pupil)
BROW_OUT, BROW_IN, BROW_TOP, BROW_BOTTOM = 0.62, 0.45, 0.80, 0.10
#: population IPD as a fraction of the Haar face-box width (measured over all clip frames)
IPD_PER_FACE_W = 0.37


def _clip_rect(x0: float, y0: float, x1: float, y1: float, w: int, h: int) -> Rect:
    ix0, iy0 = max(0, int(math.floor(x0))), max(0, int(math.floor(y0)))
    ix1, iy1 = min(w, int(math.ceil(x1))), min(h, int(math.ceil(y1)))
    return (ix0, iy0, max(0, ix1 - ix0), max(0, iy1 - iy0))


class BrowDetector:
    def __init__(self, config: BrowConfig | None = None) -> None:
        self.cfg = config or BrowConfig()
        self.last_rois: dict[str, Rect] = {}

    def brow_roi(self, side: str, pupil: tuple[float, float], ipd: float, w: int, h: int) -> Rect:
        """The brow ROI of the actor's ``side`` ("l" = image right) above ``pupil``."""
        px, py = pupil
        out_sign = 1.0 if side == "l" else -1.0  # outward = away from the nose
        xa = px + out_sign * BROW_OUT * ipd
        xb = px - out_sign * BROW_IN * ipd
        return _clip_rect(min(xa, xb), py - BROW_TOP * ipd, max(xa, xb), py - BROW_BOTTOM * ipd, w, h)

    def detect(self, gray: np.ndarray, rois: dict[str, Rect], points: dict[str, PointObs],
               face: tuple[float, float, float, float]) -> dict[str, PointObs]:
        h, w = gray.shape[:2]
        out: dict[str, PointObs] = {}
        self.last_rois = {}
        pl, pr = points.get("pupil_l"), points.get("pupil_r")
        if pl is not None and pr is not None:
            ipd = math.hypot(pl.x - pr.x, pl.y - pr.y)
            if not (0.25 * face[2] < ipd < 0.55 * face[2]):
                ipd = IPD_PER_FACE_W * face[2]
        else:
            ipd = IPD_PER_FACE_W * face[2]
        for side in ("l", "r"):
            p = points.get(f"pupil_{side}")
            if p is None:
                continue
            roi = self.brow_roi(side, (p.x, p.y), ipd, w, h)
            self.last_rois[f"brow_{side}"] = roi
            found = self._detect_one(gray, roi, side)
            if found is not None:
                inner, mid, outer, conf = found
                out[f"brow_{side}_inner"] = PointObs(inner[0], inner[1], conf)
                out[f"brow_{side}_mid"] = PointObs(mid[0], mid[1], conf)
                out[f"brow_{side}_outer"] = PointObs(outer[0], outer[1], conf)
        return out

    def _detect_one(self, gray: np.ndarray, roi: Rect, side: str):
        x0, y0, rw, rh = roi
        if rw < 8 or rh < 6:
            return None
        crop = gray[y0:y0 + rh, x0:x0 + rw]
        s = min(1.0, self.cfg.work_px / rw)
        img = crop if s >= 1.0 else cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        h, w = img.shape
        # coarse: strong blur + vertical Sobel + adaptive threshold -> thickest blob = anchor
        k = max(3, (w // 6) | 1)
        strong = cv2.GaussianBlur(img, (k, k), 0)
        dy = cv2.Sobel(strong, cv2.CV_32F, 0, 1, ksize=3)
        top_edge = np.clip(-dy, 0, None)  # bright above, dark below: the brow's upper edge
        if float(top_edge.max()) < 1.0:
            return None
        te = cv2.normalize(top_edge, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        _, coarse = cv2.threshold(te, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(coarse, connectivity=8)
        if n <= 1:
            return None
        # thickest = largest area (ties: widest)
        a = int(np.argmax(stats[1:, cv2.CC_STAT_AREA] * 1000 + stats[1:, cv2.CC_STAT_WIDTH])) + 1
        ax, ay = float(cents[a][0]), float(cents[a][1])
        # fine: Gaussian blur + darkness band below the anchor edge
        fine = cv2.GaussianBlur(img, (3, 3), 0)
        _, band = cv2.threshold(fine, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        n2, lab2, st2, c2 = cv2.connectedComponentsWithStats(band, connectivity=8)
        if n2 <= 1:
            return None
        d = np.hypot(c2[1:, 0] - ax, c2[1:, 1] - ay) - 0.02 * st2[1:, cv2.CC_STAT_AREA]
        big = st2[1:, cv2.CC_STAT_WIDTH] >= 0.3 * w
        if big.any():
            d = np.where(big, d, np.inf)
        b = int(np.argmin(d)) + 1
        blob = (lab2 == b).astype(np.uint8)
        contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        cnt = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
        if len(cnt) < 6:
            return None
        order = np.argsort(cnt[:, 0])
        left = cnt[order[:3]].mean(axis=0)
        right = cnt[order[-3:]].mean(axis=0)
        # centre line at the middle column of the blob
        ys, xs = np.nonzero(blob)
        midx = 0.5 * (left[0] + right[0])
        sel = np.abs(xs - midx) <= max(1.0, 0.05 * w)
        if not sel.any():
            return None
        mid = np.array([midx, float(ys[sel].mean())])
        span = (right[0] - left[0]) / w
        conf = float(max(0.0, min(1.0, span * 1.5)))
        to_src = lambda p: (x0 + (p[0] + 0.5) / s - 0.5, y0 + (p[1] + 0.5) / s - 0.5)  # noqa: E731
        # actor's left brow (image right): inner = image-left end; right brow: inner = image-right end
        inner, outer = (left, right) if side == "l" else (right, left)
        return to_src(inner), to_src(mid), to_src(outer), conf
