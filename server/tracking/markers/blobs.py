"""Colour segmentation of the face ROI into marker blobs (HSV threshold, clean-up, contours, centres)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from server.tracking.markers.colour import roi_hsv
from server.tracking.markers.profile import MarkerColor, MarkerProfile

_KERNEL3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
#: zero margin kept around the colour pixels for the clean-up (> the 3x3 passes' reach of 2 px)
_PAD = 4


@dataclass(slots=True)
class Blob:
    """One marker candidate in source pixels."""

    x: float
    y: float
    diameter: float      # equivalent-area diameter, pixels
    role: str            # the colour's role: "all" | "brows" | "mouth"
    color: str


@dataclass(slots=True)
class BlobStats:
    """What the segmentation dropped (and split), for diagnostics."""

    contours: int = 0
    too_small: int = 0
    too_large: int = 0
    bad_shape: int = 0
    split: int = 0
    #: (colour name, share of the ROI) of the colours that matched too much of the face to be stickers
    widespread: list[tuple[str, float]] = field(default_factory=list)


#: two stickers that touch (close on the face, or brought together by a turned head, where the
#: far brow is foreshortened) are one blob of twice a sticker's area, elongated like two
#: discs side by side (2 when just touching): a blob of at least SPLIT_AREA times the colour's
#: median blob area and SPLIT_ELONG elongation is taken for two, at the centroids of its halves
#: either side of its minor axis.  Single stickers measure 0.8-1.5 times the median
#: area and at most 1.25 elongation on the unseen-face marker set (docs/unseen.md), touching
#: pairs 2.0-2.8 and 2.2-2.35; a colour needs SPLIT_MIN blobs for a median
SPLIT_AREA, SPLIT_ELONG, SPLIT_MIN = 1.7, 1.6, 3


#: a colour whose pixels cover more than this share of the face ROI matches the face itself (skin,
#: lips, hair, clothing), not stickers: its blobs are not markers.  Stickers cover 0.25-0.6 % of the
#: ROI on the painted dev clips and at most 2.4 % on the unseen-face marker set (a face lit blue);
#: a red profile on a face without stickers covers 15-18 % (lips and skin)
MAX_COVER = 0.08

#: seed of OpenCV's RNG for :func:`cv2.fitEllipse` (reproducible degenerate fits)
FIT_SEED = 0x5EED


def color_mask(hsv: np.ndarray, color: MarkerColor, out: np.ndarray | None = None) -> np.ndarray:
    """Binary mask (0/255) of the pixels inside the colour's HSV bounds, hue wrap-around handled."""
    if not color.wraps:
        return cv2.inRange(hsv, color.lo, color.hi, dst=out)
    lo1, hi1 = color.lo, (179, color.hi[1], color.hi[2])
    lo2, hi2 = (0, color.lo[1], color.lo[2]), color.hi
    m = cv2.inRange(hsv, lo1, hi1, dst=out)
    return cv2.bitwise_or(m, cv2.inRange(hsv, lo2, hi2), dst=m)


def find_blobs(roi_bgr: np.ndarray, offset: tuple[int, int], face_width: float, profile: MarkerProfile,
               stats: BlobStats | None = None, black: int = 0) -> tuple[list[Blob], np.ndarray]:
    """Blobs of every profile colour in ``roi_bgr`` (a view of the frame at ``offset``).

    Colours are measured above the frame's lifted black level (:func:`roi_hsv` of ``black``).
    Returns the blobs (source coordinates) and the combined, cleaned binary mask (ROI-sized).
    Size limits are relative to ``face_width``; shape limits use the fitted ellipse.
    """
    stats = stats if stats is not None else BlobStats()
    hsv = roi_hsv(roi_bgr, black)
    d_min = profile.min_size * face_width
    d_max = profile.max_size * face_width
    # opening removes speckle only when markers are big enough to survive a 3x3 erosion
    do_open = d_min >= 4.0
    ox, oy = offset
    combined: np.ndarray | None = None
    blobs: list[Blob] = []
    rh, rw = hsv.shape[:2]
    for color in profile.colors:
        raw = color_mask(hsv, color)
        cover = cv2.countNonZero(raw) / float(max(1, rh * rw))
        if cover > MAX_COVER:
            # the colour is the face's, not a sticker's: no blobs (the raw mask is still shown, so
            # the preview's mask view says what the profile matches)
            stats.widespread.append((color.name, cover))
            combined = raw.copy() if combined is None else cv2.bitwise_or(combined, raw)
            continue
        # clean-up and contours only on the part holding colour pixels: its bounding box grown
        # by _PAD zero pixels (or up to the ROI's edge), so both 3x3 morphology passes see the
        # same neighbourhoods as on the whole ROI -- bit-identical, at a fraction of the pixels
        bx, by, bw, bh = cv2.boundingRect(raw)
        mask = np.zeros((rh, rw), np.uint8)
        if bw > 0:
            x0, y0 = max(0, bx - _PAD), max(0, by - _PAD)
            x1, y1 = min(rw, bx + bw + _PAD), min(rh, by + bh + _PAD)
            part = raw[y0:y1, x0:x1]
            if do_open:
                part = cv2.morphologyEx(part, cv2.MORPH_OPEN, _KERNEL3)
            part = cv2.morphologyEx(part, cv2.MORPH_CLOSE, _KERNEL3)  # fill specular pin-holes
            mask[y0:y1, x0:x1] = part
            contours, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                           offset=(x0, y0))
        else:
            contours = ()
        combined = mask if combined is None else cv2.bitwise_or(combined, mask)
        stats.contours += len(contours)
        found = [b for b in (_blob_from_contour(cnt, d_min, d_max, profile, stats) for cnt in contours) if b is not None]
        for bx, by, d in _split_pairs(found, stats):
            blobs.append(Blob(bx + ox, by + oy, d, color.role, color.name))
    if combined is None:  # pragma: no cover - profiles have >= 1 colour
        combined = np.zeros(roi_bgr.shape[:2], np.uint8)
    return blobs, combined


class _Fit(NamedTuple):
    """A contour that can be a sticker: centre, equivalent-area diameter, its fitted ellipse's
    elongation and major-axis angle (radians; 1 and 0 for a contour too short to fit), and the
    contour itself."""

    x: float
    y: float
    d: float
    elong: float
    angle: float
    contour: np.ndarray


def _split_pairs(found: list[_Fit], stats: BlobStats) -> list[tuple[float, float, float]]:
    """``(x, y, diameter)`` of one colour's blobs, a blob of two touching stickers split in two
    (SPLIT_AREA, SPLIT_ELONG)."""
    if len(found) < SPLIT_MIN or all(b.elong < SPLIT_ELONG for b in found):
        return [(b.x, b.y, b.d) for b in found]  # (no candidate: no median needed, every frame's case)
    d_med = float(np.median([b.d for b in found]))
    out: list[tuple[float, float, float]] = []
    for b in found:
        if b.d * b.d >= SPLIT_AREA * d_med * d_med and b.elong >= SPLIT_ELONG:
            halves = _halves(b)
            if halves is not None:
                out += [(x, y, d_med) for x, y in halves]
                stats.split += 1
                continue
        out.append((b.x, b.y, b.d))
    return out


def _halves(b: _Fit) -> list[tuple[float, float]] | None:
    """Centroids of the blob's two halves either side of the line through its centre across
    its major axis: for two equal touching discs, their centres."""
    x0, y0, w, h = cv2.boundingRect(b.contour)
    fill = np.zeros((h, w), np.uint8)
    cv2.drawContours(fill, [b.contour], -1, 1, -1, offset=(-x0, -y0))
    ys, xs = np.nonzero(fill)
    px, py = xs + float(x0), ys + float(y0)
    along = (px - b.x) * math.cos(b.angle) + (py - b.y) * math.sin(b.angle)
    out = []
    for side in (along < 0.0, along >= 0.0):
        if not side.any():
            return None
        out.append((float(px[side].mean()), float(py[side].mean())))
    return out


def _blob_from_contour(cnt: np.ndarray, d_min: float, d_max: float, profile: MarkerProfile,
                       stats: BlobStats) -> _Fit | None:
    """The centre, size and shape of a contour that can be a sticker, else None (counted)."""
    n = len(cnt)
    # pixel area: polygon area of the boundary centres + half the perimeter (pixel half-widths)
    area = cv2.contourArea(cnt) + 0.5 * cv2.arcLength(cnt, True) + 1.0
    d = 2.0 * math.sqrt(area / math.pi)
    if d < d_min:
        stats.too_small += 1
        return None
    if d > d_max:
        stats.too_large += 1
        return None
    if n >= 6:
        # OpenCV jitters a degenerate (e.g. collinear) contour with its global RNG before
        # fitting: a fixed seed keeps the result reproducible run to run
        cv2.setRNGSeed(FIT_SEED)
        (cx, cy), (a, b), ang = cv2.fitEllipse(cnt)
        major, minor = max(a, b), min(a, b)
        if minor <= 0.0 or major / minor > profile.max_elongation:
            stats.bad_shape += 1
            return None
        # fitted on boundary pixel centres: the ellipse is ~1 px smaller than the pixel blob
        ell_area = math.pi * (major + 1.0) * (minor + 1.0) / 4.0
        if area / ell_area < profile.min_fill:
            stats.bad_shape += 1
            return None
        # (OpenCV's angle is the first axis'; the major one is the other when b > a)
        return _Fit(float(cx), float(cy), d, major / minor, math.radians(ang if a >= b else ang + 90.0), cnt)
    m = cv2.moments(cnt)
    if m["m00"] > 1e-6:
        return _Fit(m["m10"] / m["m00"], m["m01"] / m["m00"], d, 1.0, 0.0, cnt)
    pts = cnt.reshape(-1, 2).astype(np.float64)
    return _Fit(float(pts[:, 0].mean()), float(pts[:, 1].mean()), d, 1.0, 0.0, cnt)
