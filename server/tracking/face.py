"""Face detector and tracker: Haar cascade (largest face), tracked in a small window.

Full-frame Haar detection costs 17-30 ms on a 512 px frame.  Once a face is found we only
search a window around it (the box grown by ``search_margin``), scaled down so that the
face is ``track_px`` wide, and only at scales within ``scale_range`` of the current one:
a few hundred microseconds.  The full frame is searched again (on a downscaled image)
only when the face is lost, and every ``redetect_interval_s`` to pick up a larger face.

The raw Haar boxes wobble by a few pixels from frame to frame (the cascade's scan grid and
rectangle grouping), which would move every ROI and every point.  :class:`BoxStabilizer`
low-passes the detections and then only lets the reported box follow the part of the
motion that exceeds a small dead band: the box is still when the head is still, and
follows real motion with a bounded lag (at most the dead band).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import cv2
import numpy as np

from .config import FaceConfig

log = logging.getLogger(__name__)

Box = tuple[float, float, float, float]


def load_cascade(name: str) -> cv2.CascadeClassifier:
    """A cascade by file name (looked up in ``cv2.data.haarcascades``) or by path."""
    path = name if os.path.isfile(name) else os.path.join(cv2.data.haarcascades, name)
    cascade = cv2.CascadeClassifier(path)
    if cascade.empty():
        raise ValueError(f"cannot load Haar cascade {name!r} (looked at {path})")
    return cascade


def _iou(a: Box, b: Box) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    ix = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    iy = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = ix * iy
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


class BoxStabilizer:
    """Adaptive low-pass + dead-band follower on a square box (centre x, centre y, log width).

    The low-pass is a One-Euro filter (Casiez et al. 2012) on the real timestamps: its
    cut-off rises with the speed of the box, so a still head gives a still box while a fast
    head move is followed with little lag.  Speeds are measured in face widths per second,
    so the behaviour does not depend on resolution.  The dead band then removes the last
    pixel of wobble: the reported box only moves by the part of a change beyond it.
    """

    def __init__(self, min_cutoff: float, beta: float, scale_cutoff: float,
                 deadband_pos: float, deadband_scale: float) -> None:
        self.min_cutoff = min_cutoff
        self.beta = beta
        self.scale_cutoff = scale_cutoff
        self.db_pos = deadband_pos
        self.db_scale = deadband_scale
        self.reset()

    def reset(self) -> None:
        self._filt: np.ndarray | None = None  # cx, cy, log(w)
        self._deriv = np.zeros(3)
        self._out: np.ndarray | None = None
        self._t = 0.0

    @staticmethod
    def _alpha(cutoff: float, dt: float) -> float:
        tau = 1.0 / (2.0 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def update(self, box: Box, t: float) -> Box:
        x, y, w, h = box
        meas = np.array([x + w / 2.0, y + h / 2.0, math.log(max(w, 1.0))])
        if self._filt is None or self._out is None:
            self._filt = meas.copy()
            self._out = meas.copy()
            self._t = t
            return self.box
        dt = t - self._t
        if dt <= 0:
            dt = 1.0 / 30.0  # repeated / unordered timestamps: assume a nominal frame step
        self._t = t
        w_ref = math.exp(self._filt[2])
        raw_d = (meas - self._filt) / dt
        raw_d[:2] /= w_ref                      # face widths per second
        a_d = self._alpha(1.0, dt)
        self._deriv += a_d * (raw_d - self._deriv)
        speed = float(np.hypot(self._deriv[0], self._deriv[1]))
        a_pos = self._alpha(self.min_cutoff + self.beta * speed, dt)
        a_scale = self._alpha(self.scale_cutoff + self.beta * abs(self._deriv[2]), dt)
        self._filt[:2] += a_pos * (meas[:2] - self._filt[:2])
        self._filt[2] += a_scale * (meas[2] - self._filt[2])
        w_out = math.exp(self._out[2])
        d = self._filt[:2] - self._out[:2]
        dist = float(np.hypot(d[0], d[1]))
        band = self.db_pos * w_out
        if dist > band:
            self._out[:2] += d * ((dist - band) / dist)
        ds = float(self._filt[2] - self._out[2])
        if abs(ds) > self.db_scale:
            self._out[2] += ds - math.copysign(self.db_scale, ds)
        return self.box

    @property
    def box(self) -> Box:
        assert self._out is not None
        cx, cy, lw = self._out
        w = math.exp(lw)
        return (float(cx - w / 2.0), float(cy - w / 2.0), float(w), float(w))


@dataclass(slots=True)
class FaceObs:
    """The tracked face in one frame."""

    box: Box            # stabilised box (what ROIs are built from)
    raw: Box | None     # this frame's Haar box (None when the box is held over a miss)
    detected: bool      # a detection supports this frame
    full_search: bool   # a full-frame search ran this frame


class FaceTracker:
    """Finds the largest face, then tracks it frame to frame (see module docstring)."""

    def __init__(self, config: FaceConfig | None = None) -> None:
        self.cfg = config or FaceConfig()
        self._cascade = load_cascade(self.cfg.cascade)
        c = self.cfg
        self._stab = BoxStabilizer(c.min_cutoff, c.beta, c.scale_cutoff, c.deadband_pos, c.deadband_scale)
        self._raw: Box | None = None        # last Haar box (unstabilised)
        self._last_seen: float = -math.inf  # time of the last detection
        self._last_full: float = -math.inf  # time of the last full-frame search
        self.full_searches = 0

    def reset(self) -> None:
        self._stab.reset()
        self._raw = None
        self._last_seen = -math.inf
        self._last_full = -math.inf

    @property
    def tracking(self) -> bool:
        return self._raw is not None

    # -- detection primitives --------------------------------------------------------------
    def _detect(self, img: np.ndarray, min_px: int, max_px: int, scale_factor: float) -> np.ndarray:
        if self.cfg.equalize:
            img = cv2.equalizeHist(img)
        found = self._cascade.detectMultiScale(
            img, scaleFactor=scale_factor, minNeighbors=self.cfg.min_neighbors,
            minSize=(min_px, min_px), maxSize=(max_px, max_px))
        return np.asarray(found, dtype=np.float64).reshape(-1, 4)

    def detect_full(self, gray: np.ndarray) -> list[Box]:
        """All faces in the frame (downscaled search), largest first."""
        h, w = gray.shape[:2]
        min_face = self.cfg.min_face_frac * min(h, w)
        s = min(1.0, self.cfg.detect_min_px / max(min_face, 1.0))
        img = gray if s >= 1.0 else cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        min_px = max(20, int(round(min_face * s)))
        found = self._detect(img, min_px, max(img.shape[:2]), 1.1) / s
        boxes = [tuple(map(float, b)) for b in found]
        boxes.sort(key=lambda b: -b[2] * b[3])
        return boxes  # type: ignore[return-value]

    def detect_near(self, gray: np.ndarray, box: Box, margin: float | None = None,
                    scale_range: float | None = None) -> Box | None:
        """The face near ``box`` (window search at tracking resolution), or None."""
        margin = self.cfg.search_margin if margin is None else margin
        scale_range = self.cfg.scale_range if scale_range is None else scale_range
        h, w = gray.shape[:2]
        x, y, bw, bh = box
        m = margin * bw
        x0, y0 = max(0, int(x - m)), max(0, int(y - m))
        x1, y1 = min(w, int(math.ceil(x + bw + m))), min(h, int(math.ceil(y + bh + m)))
        if x1 - x0 < 20 or y1 - y0 < 20:
            return None
        s = min(1.0, self.cfg.track_px / bw)
        crop = gray[y0:y1, x0:x1]
        img = crop if s >= 1.0 else cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        exp_px = bw * s
        min_px = max(20, int(exp_px / scale_range))
        max_px = int(math.ceil(exp_px * scale_range))
        if min_px > min(img.shape[:2]):
            return None
        found = self._detect(img, min_px, max_px, self.cfg.track_scale_factor)
        if len(found) == 0:
            return None
        found = found / s
        found[:, 0] += x0
        found[:, 1] += y0
        # the detection most consistent with the prior: near its centre, similar size
        cx, cy = x + bw / 2, y + bh / 2
        cost = (np.hypot(found[:, 0] + found[:, 2] / 2 - cx, found[:, 1] + found[:, 3] / 2 - cy) / bw
                + np.abs(np.log(found[:, 2] / bw)))
        return tuple(map(float, found[int(np.argmin(cost))]))  # type: ignore[return-value]

    # -- tracking --------------------------------------------------------------------------
    def _acquire(self, gray: np.ndarray, t: float, current: Box | None) -> Box | None:
        """Full-frame search; a candidate is confirmed by a second, finer window search."""
        self._last_full = t
        self.full_searches += 1
        for cand in self.detect_full(gray):
            if current is not None and _iou(cand, current) > 0.3:
                return self.detect_near(gray, current)  # the face we track is the largest
            confirmed = self.detect_near(gray, cand, scale_range=1.5)
            if confirmed is not None:  # settle at the tracking scale range at once
                confirmed = self.detect_near(gray, confirmed) or confirmed
            if confirmed is not None:
                return confirmed
        return None

    def update(self, gray: np.ndarray, t: float) -> FaceObs | None:
        """Track the face in a grey frame at time ``t`` (seconds)."""
        full = False
        det: Box | None = None
        if self._raw is not None:
            det = self.detect_near(gray, self._raw)
            interval = self.cfg.redetect_interval_s
            if det is not None and interval > 0 and t - self._last_full >= interval:
                # periodic check for a larger face elsewhere (the tracked one wins ties)
                full = True
                other = self._acquire(gray, t, det)
                if other is not None and _iou(other, det) < 0.3 and other[2] > det[2]:
                    log.info("switching to a larger face at %s", other)
                    self._stab.reset()
                    det = other
        if det is None and (self._raw is None or t - self._last_seen > self.cfg.hold_s / 2):
            full = True
            det = self._acquire(gray, t, None)
            if det is not None and self._raw is not None and _iou(det, self._raw) < 0.1:
                self._stab.reset()  # a different place: do not glide there
        if det is not None:
            self._raw = det
            self._last_seen = t
            return FaceObs(self._stab.update(det, t), det, True, full)
        if self._raw is not None and t - self._last_seen <= self.cfg.hold_s:
            return FaceObs(self._stab.box, None, False, full)
        self.reset()
        return None
