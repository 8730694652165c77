"""Mouth detector (the paper's section 3.3.4): lip colour transform, threshold, hull, corners.

1. the mouth ROI is scaled to a small work size and transformed with equation 9,
   ``I = (2G - 2R - 0.5B) / 4``: lips (red dominant) are low, skin is higher;
2. an Otsu threshold inside the ROI gives the lip mask (adaptive to light and skin tone);
3. contours; the lip blob is the large blob nearest the ROI's expected mouth position
   (the nostrils, also separated by eq. 9, sit at the ROI's top);
4. the convex hull smooths the rugged contour; its extreme points give the corners
   (centroid of the three extreme hull-contour points each side), and its boundary at the
   middle column gives the outer top and bottom;
5. inner points: along the middle columns the lip mask has two runs (upper, lower lip)
   when the mouth is open; the gap between them is the opening.  Closed: one run, the
   inner points meet on the lip line (the darkest row of the grey image inside the lips).
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import MouthConfig
from .result import PointObs
from .rois import Rect

#: expected mouth centre in the ROI (fractions of its width / height), from eq. 6-7's ROI
#: and the average face (mouth at ~0.80 of the face width below the box top)
EXPECT_X, EXPECT_Y = 0.5, 0.48
#: the ROI part whose histogram sets the lip threshold (cheeks + lips, no nose, no background)
CORE_X0, CORE_X1, CORE_Y0, CORE_Y1 = 0.2, 0.8, 0.3, 0.8
LIP_FRAC_MIN, LIP_FRAC_MAX = 0.05, 0.30


class MouthDetector:
    def __init__(self, config: MouthConfig | None = None) -> None:
        self.cfg = config or MouthConfig()

    def detect(self, frame: np.ndarray, roi: Rect, face: tuple[float, float, float, float]
               ) -> dict[str, PointObs]:
        x0, y0, rw, rh = roi
        if rw < 12 or rh < 12:
            return {}
        crop = frame[y0:y0 + rh, x0:x0 + rw]
        s = min(1.0, self.cfg.work_px / rw)
        img = crop if s >= 1.0 else cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        h, w = img.shape[:2]
        f = img.astype(np.float32)
        # -I of eq. 9 (lips high), divided by the brightness so that shading and the light
        # level do not read as lip colour (eq. 9 itself scales with the brightness)
        lip = (2.0 * f[:, :, 2] - 2.0 * f[:, :, 1] + 0.5 * f[:, :, 0]) / (4.0 * (f.sum(axis=2) + 30.0))
        lip = cv2.GaussianBlur(lip, (3, 3), 0)
        lo, hi = float(lip.min()), float(lip.max())
        if hi - lo < 1e-3:
            return {}
        l8 = ((lip - lo) * (255.0 / (hi - lo))).astype(np.uint8)
        # Otsu on the ROI's centre (lips + skin), so background and hair at the ROI's
        # sides do not take part in choosing the lip/skin threshold
        core = l8[int(CORE_Y0 * h):int(CORE_Y1 * h), int(CORE_X0 * w):int(CORE_X1 * w)]
        level, _ = cv2.threshold(core, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        # lips cover roughly 5-30 % of the core: keep Otsu within those bounds (a unimodal
        # histogram, e.g. pale lips, would otherwise split the skin)
        q_lo, q_hi = np.quantile(core, (1.0 - LIP_FRAC_MAX, 1.0 - LIP_FRAC_MIN))
        level = float(min(max(level, q_lo), q_hi))
        mask = (l8 > level).astype(np.uint8) * 255
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return {}
        ex, ey = EXPECT_X * w, EXPECT_Y * h
        best, best_cost = None, np.inf
        for c in contours:
            area = cv2.contourArea(c)
            if area < 0.004 * w * h:
                continue
            if cv2.boundingRect(c)[2] < 0.12 * w:
                continue  # a nostril or a spot, not lips (the mouth is >0.25 of the ROI width)
            bx, by, bw, bh = cv2.boundingRect(c)
            cx, cy = bx + bw / 2.0, by + bh / 2.0
            cost = np.hypot((cx - ex) / w, (cy - ey) / h) - 2.0 * area / (w * h)
            if cost < best_cost:
                best, best_cost = c, cost
        if best is None:
            return {}
        # merge the pieces of a split lip (upper / lower lip apart when the mouth opens)
        bx, by, bw, bh = cv2.boundingRect(best)
        pts = [best.reshape(-1, 2)]
        for c in contours:
            if c is best or cv2.contourArea(c) < 0.002 * w * h:
                continue
            cx, cy, cw, ch = cv2.boundingRect(c)
            overlap = min(bx + bw, cx + cw) - max(bx, cx)
            # a lip piece overlaps the blob horizontally and touches its band; the nostrils
            # (narrow, well above the lips) do not
            gap = max(by - (cy + ch), cy - (by + bh))
            if overlap > 0.4 * min(bw, cw) and cw > 0.35 * bw and gap < 0.08 * h:
                pts.append(c.reshape(-1, 2))
        allp = np.concatenate(pts).astype(np.float32)
        hull = cv2.convexHull(allp).reshape(-1, 2).astype(np.float64)
        if len(hull) < 3:
            return {}
        order = np.argsort(allp[:, 0])
        left = allp[order[:3]].astype(np.float64).mean(axis=0)
        right = allp[order[-3:]].astype(np.float64).mean(axis=0)
        midx = 0.5 * (left[0] + right[0])
        ytop, ybot = self._hull_column(hull, midx)
        if ytop is None or ybot is None:
            return {}
        to_src = lambda x, y: (x0 + (x + 0.5) / s - 0.5, y0 + (y + 0.5) / s - 0.5)  # noqa: E731
        width = (right[0] - left[0]) / w
        conf = float(max(0.0, min(1.0, width * 2.0)))
        out = {
            "mouth_r": PointObs(*to_src(*left), conf),   # actor's right = image left
            "mouth_l": PointObs(*to_src(*right), conf),
            "mouth_top": PointObs(*to_src(midx, ytop), conf),
            "mouth_bottom": PointObs(*to_src(midx, ybot), conf),
        }
        if self.cfg.inner:
            inner = self._inner(mask, img, midx, ytop, ybot)
            if inner is not None:
                out["mouth_inner_top"] = PointObs(*to_src(midx, inner[0]), conf * 0.8)
                out["mouth_inner_bottom"] = PointObs(*to_src(midx, inner[1]), conf * 0.8)
        return out

    @staticmethod
    def _hull_column(hull: np.ndarray, x: float) -> tuple[float | None, float | None]:
        """Top and bottom y where the vertical line at ``x`` crosses the hull polygon."""
        ys = []
        n = len(hull)
        for i in range(n):
            (x1, y1), (x2, y2) = hull[i], hull[(i + 1) % n]
            if (x1 - x) * (x2 - x) <= 0 and x1 != x2:
                ys.append(y1 + (x - x1) * (y2 - y1) / (x2 - x1))
        if len(ys) < 2:
            return None, None
        return min(ys), max(ys)

    @staticmethod
    def _inner(mask: np.ndarray, img: np.ndarray, midx: float, ytop: float, ybot: float
               ) -> tuple[float, float] | None:
        h, w = mask.shape
        cx = int(round(midx))
        c0, c1 = max(0, cx - 1), min(w, cx + 2)
        t, b = max(0, int(np.floor(ytop))), min(h, int(np.ceil(ybot)) + 1)
        if b - t < 3:
            return None
        col = (mask[t:b, c0:c1] > 0).mean(axis=1) >= 0.5
        # gap = the longest run of non-lip rows strictly inside the lips
        idx = np.flatnonzero(col)
        if idx.size == 0:
            return None
        first, last = idx[0], idx[-1]
        inside = ~col[first:last + 1]
        if inside.any():
            runs = np.diff(np.concatenate(([0], inside.astype(np.int8), [0])))
            starts, ends = np.flatnonzero(runs == 1), np.flatnonzero(runs == -1)
            k = int(np.argmax(ends - starts))
            if ends[k] - starts[k] >= 1:
                return (t + first + starts[k] - 0.5, t + first + ends[k] - 0.5)
        # closed: the lip line = the darkest row inside the lips
        g = cv2.cvtColor(img[t + first:t + last + 1, c0:c1], cv2.COLOR_BGR2GRAY).mean(axis=1)
        yl = t + first + float(np.argmin(g))
        return (yl, yl)
