"""Eyelid aperture: how much of the eye (sclera and iris) shows between the lids.

The paper tracks no eyelids; animators ask for blinks first (``../shared/docs``: every peer system
sends ``eyeBlinkLeft/Right``).  A closed eye is skin from brow to cheek, cut by a lash line; an open
one shows the sclera and the iris between the lids.  Both differ from skin in *colour*: skin is the
reddest thing around the eye (YCrCb's Cr well above its neutral 128), the sclera is near-white
(Cr ~128) and an iris, brown, grey or blue, is less red than skin too.  Darkness is not the cue: a
pale iris is not dark, and the lash line of a closed eye is (a grey-level "dark blob height" measure
read lp_d18's pale eyes backwards, r -0.4 against MediaPipe's lid gap).

Per eye, on a patch around the eye corners' midpoint (``PATCH_W`` x ``PATCH_H`` eye widths,
resampled to ``COLS`` x ``ROWS`` pixels so that the cost and the units are the same at every face
size):

1. Cr - 128 per pixel; the skin's level is the patch's ``SKIN_QUANTILE`` (skin covers most of the
   patch even with the eye wide open);
2. each pixel's "eye-ness" = its red deficit against the skin, as a fraction of the skin's own
   redness, clipped to 0..1 (skin 0, sclera ~1);
3. per column, the sum over the rows (the eye-coloured height, in patch heights);
4. the aperture is the ``COLUMN_QUANTILE`` of the columns: the tallest part of the opening, which
   a sideways glance moves but does not shrink.

The eye corners come from :class:`server.tracking.eyes.EyeCornerModel` (head-fixed: they do not
follow the pupil, which a closing lid drags onto the lash line).  The aperture is a relative
measure (its open level depends on the actor, the light and the camera); the post-processor turns
it into the ``eye_blink_l/r`` channels against the eye's running open level
(:mod:`server.tracking.processing.blink`).

Checked against MediaPipe FaceMesh's lid gap (the reference model family) on the development clips:
the blink channel on closed frames (MediaPipe gap below half its median) against open ones (above
0.8 of it), ROC area (l / r, offline ``track``) 1.00 / 1.00 on lp_d0 and lp_d18, 0.91 / 0.84 on
lp_d3 (long winks and frowning squints), 0.82 / 0.95 on lp_d12 (warm light: a dark iris as red as
the skin); ``docs/tracking.md``, "Eyelids".
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import cv2
import numpy as np

from .result import PointObs

#: patch around the corners' midpoint, in eye widths (corner to corner): the whole eye sideways,
#: from the upper lid's crease to the lower lid's, not the brow (~0.7 eye widths above)
PATCH_W = 1.0
PATCH_H = 0.8
#: the patch resampled to this many columns and rows (INTER_AREA: a mean, no aliasing)
COLS = 30
ROWS = 24
#: the skin's Cr level: this quantile of the patch (the open eye covers ~25-35 % of it)
SKIN_QUANTILE = 0.6
#: the aperture: this quantile of the columns' eye-coloured heights
COLUMN_QUANTILE = 0.9
#: below this skin redness (Cr - 128) the image has no colour to go by (a grey or IR camera)
MIN_SKIN_CR = 3.0
#: eyes narrower than this (source px) are not measured (a face under ~60 px)
MIN_EYE_PX = 6.0
#: at least this fraction of the patch must lie inside the frame
MIN_INSIDE = 0.75

_K_SKIN = int(round(SKIN_QUANTILE * (ROWS * COLS - 1)))
_K_COL = int(round(COLUMN_QUANTILE * (COLS - 1)))


def eye_aperture(frame: np.ndarray, inner: tuple[float, float], outer: tuple[float, float]) -> float | None:
    """The eye-coloured height between the lids (0..1 patch heights; see the module docstring)
    of the eye with these corners in a BGR ``frame``, or None when it cannot be measured
    (eye too small, patch mostly outside the frame, no colour)."""
    if frame.ndim != 3 or frame.shape[2] != 3:
        return None
    w = math.dist(inner, outer)
    if not math.isfinite(w) or w < MIN_EYE_PX:
        return None
    cx, cy = 0.5 * (inner[0] + outer[0]), 0.5 * (inner[1] + outer[1])
    hw, hh = 0.5 * PATCH_W * w, 0.5 * PATCH_H * w
    fh, fw = frame.shape[:2]
    x0, x1 = max(0, int(round(cx - hw))), min(fw, int(round(cx + hw)))
    y0, y1 = max(0, int(round(cy - hh))), min(fh, int(round(cy + hh)))
    if x1 - x0 < 2 or y1 - y0 < 2 or (x1 - x0) * (y1 - y0) < MIN_INSIDE * 4.0 * hw * hh:
        return None
    patch = cv2.resize(frame[y0:y1, x0:x1], (COLS, ROWS), interpolation=cv2.INTER_AREA)
    cr = cv2.cvtColor(patch, cv2.COLOR_BGR2YCrCb)[..., 1].astype(np.float32)
    cr -= 128.0
    skin = float(np.partition(cr.ravel(), _K_SKIN)[_K_SKIN])
    if skin < MIN_SKIN_CR:
        return None
    # red deficit against the skin, in the skin's redness: (skin - cr) / skin, clipped to 0..1
    np.subtract(skin, cr, out=cr)
    cr *= 1.0 / skin
    np.clip(cr, 0.0, 1.0, out=cr)
    heights = cr.sum(axis=0)
    return float(np.partition(heights, _K_COL)[_K_COL]) / ROWS


class EyelidDetector:
    """The tracker's eyelid stage (stateless: the open level is the post-processor's)."""

    def measure(self, frame: np.ndarray, corners: Mapping[str, PointObs]) -> dict[str, float]:
        return measure_eyelids(frame, corners)


def measure_eyelids(frame: np.ndarray, corners: Mapping[str, PointObs]) -> dict[str, float]:
    """Apertures of the actor's left and right eye (``"l"`` / ``"r"``) from the eye corners
    (``eye_X_inner`` / ``eye_X_outer``); an eye without corners or not measurable is absent."""
    out: dict[str, float] = {}
    for side in ("l", "r"):
        a, b = corners.get(f"eye_{side}_inner"), corners.get(f"eye_{side}_outer")
        if a is None or b is None:
            continue
        v = eye_aperture(frame, (a.x, a.y), (b.x, b.y))
        if v is not None:
            out[side] = v
    return out
