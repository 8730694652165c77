"""Face detector and tracker: Haar cascade (largest face), tracked in a small window.

Full-frame Haar detection costs 17-30 ms on a 512 px frame.  Once a face is found we only
search a window around it (the box grown by ``search_margin``), scaled down so that the
face is ``track_px`` wide, and only at scales within ``scale_range`` of the current one:
a few hundred microseconds.  The full frame is searched again (on a downscaled image)
only when the face is lost, and every ``redetect_interval_s`` to pick up a larger face.

Between Haar frames the box is carried by the face's own shift: phase correlation of the
face region, block-averaged to 64 px, between consecutive frames (~0.1 ms).  Haar runs on
every ``haar_every``-th frame (``FaceConfig.haar_every``; and whenever the shift is unclear or
Haar missed last time) and pulls the shift-carried box halfway to its detection, so its jitter
is averaged while the shift follows the motion without lag (``haar_every = 1``, the default:
Haar on every frame, no shift).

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
import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from .config import FaceConfig
from .image_kernels import area_cells

log = logging.getLogger(__name__)

Box = tuple[float, float, float, float]


def load_cascade(name: str) -> cv2.CascadeClassifier:
    """A cascade by file name (looked up in ``cv2.data.haarcascades``) or by path."""
    path = name if os.path.isfile(name) else os.path.join(cv2.data.haarcascades, name)
    cascade = cv2.CascadeClassifier(path)
    if cascade.empty():
        raise ValueError(f"cannot load Haar cascade {name!r} (looked at {path})")
    return cascade


#: below this many source pixels OpenCV's own INTER_AREA is the faster of the two (measured:
#: ~0.03 ms at 300x300 scaled to 60 px, where the integral route has ~0.08 ms of fixed numpy cost)
_AREA_CV2_MAX_PX = 300 * 300

#: a face lost less than this long ago (seconds) is searched for at its own size only,
#: within this factor either way (the wide window search's scale range)
_PRIOR_S = 1.0
_PRIOR_RANGE = 1.5
#: that search's frame is scaled so that its smallest face is this many px: at the whole-range
#: search's 28 px the coarse search found 0.96 of the dev clips' faces (the whole-range search
#: 0.986: there a large face is far above 28 px); at 40 px 0.986 again, in ~3 ms instead of ~25 ms
_BAND_PX = 40
#: the box is carried from frame to frame by the face's shift (phase correlation of the face
#: block-averaged to ``_FLOW_PX``, trusted above ``_FLOW_MIN_RESPONSE`` and below
#: ``_FLOW_MAX_SHIFT`` widths); Haar runs on every ``FaceConfig.haar_every``-th such frame and
#: moves the box by ``_HAAR_GAIN`` of its difference (and on every frame without a clear shift).
#: 1 = Haar on every frame, no shift (the default for now: at 4 the face stage costs ~0.55 ms
#: instead of ~1.1 ms and the box is as rigid on the dev clips with less jitter, but the pupil
#: detector then locks onto the brow on lp_d3 frames 57-107 and the eye-region floor test fails)
_HAAR_GAIN = 0.5
_FLOW_PX = 64
_FLOW_MIN_RESPONSE = 0.2
_FLOW_MAX_SHIFT = 0.25
#: a measured shift below this (patch px; 0.16 % of the face width) is sensor noise, not motion:
#: without it a still head's box would creep by a random walk of the noise between Haar frames;
#: the reference frame is then kept, so a slow drift still adds up until it is measured
_FLOW_NOISE_PX = 0.1
#: a second look sees the face this many px wide (the tracking window's ``track_px`` is the
#: cheap first look): the wide retry after a window miss and the confirmation of a lost face's
#: candidate.  The cascade scans each scale in 2 px steps while the face is under 2x its 20 px
#: window in the searched image and in 1 px steps above (4x the positions, so a blurred or
#: glare-covered face gathers the neighbour detections it needs); 48 = 2 x 20 px with 20 %
#: to spare for a face smaller than predicted.  At 36 px (2 px steps) the wide retry missed the
#: face on lp_d12 (60 px/frame head moves, glasses) where the 48 px one found it: detection
#: 0.978 -> 0.995 with 0 false faces on the dev clips; the retry runs on ~3 % of the frames,
#: ~2.5 ms instead of ~1.3 ms
_LOOK_PX = 48
#: a whole-range search that finds nothing upright is tried turned by this roll, either way in
#: turn, on every 4th such search: the frontal cascade finds a face to about +-15-20 deg of roll,
#: so 25 deg covers heads tilted to about 40 deg
ACQUIRE_ROLL = math.radians(25.0)
#: a face partly out of the frame (a lean to the side, a head at the image's edge): the cascade
#: needs the whole face in its window, and at the frame's edge it lost the face once its cheek
#: touched the border (lp_d0 moved right by 170 px, its face box 10 px past the edge: 30 % of
#: the frames found; by 185 px: none).  The window searches (and a band search, by this share of
#: its smallest face) therefore look past the edge by up to this share of the face's width, the
#: frame's border pixels repeated there (BORDER_REPLICATE); the robustness bench's `lean` row measures it
EDGE_PAD = 0.3
#: ... only when the search inside the frame found nothing and the face's box lies within this
#: share of its width of the frame's edge (or beyond it): everywhere else the search is as it was
EDGE_NEAR = 0.1


def _near_edge(box: tuple[float, float, float, float], w: int, h: int, d: float) -> bool:
    """``box`` lies within ``d`` px of the frame's edge, or past it."""
    x, y, bw, bh = box
    return x < d or y < d or x + bw > w - d or y + bh > h - d


#: per-thread integral-image buffer for :func:`area_resize`: a fresh (h+1) x (w+1) int32 array per
#: call (~0.7 MB for a 425 px face window) is new memory each frame, and its page faults cost
#: about 3x the integral itself (measured 55 vs 240 us per call, min of 9 on a shared machine)
_INTEG = threading.local()


def _integral(img: np.ndarray) -> np.ndarray:
    """``cv2.integral(img)`` (int32) written into a reused per-thread buffer (a view of it)."""
    h, w = img.shape[:2]
    buf: np.ndarray | None = getattr(_INTEG, "buf", None)
    if buf is None or buf.shape[0] <= h or buf.shape[1] <= w:
        rows, cols = (h + 1, w + 1) if buf is None else (max(h + 1, buf.shape[0]), max(w + 1, buf.shape[1]))
        buf = _INTEG.buf = np.empty((rows + 32, cols + 32), np.int32)  # room for a slightly larger face
    return cv2.integral(img, sum=buf[:h + 1, :w + 1])


def area_resize(img: np.ndarray, s: float) -> np.ndarray:
    """``cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)`` for one-channel uint8.

    OpenCV's non-integer INTER_AREA walks every source pixel with scalar code (0.25-0.35 ms for a
    500 px face window).  Each output pixel is the mean of the source over a cell with fractional
    borders; the pixel-cell integral of the image is exactly bilinear between integer points, so
    bilinear samples of ``cv2.integral`` at the cell corners give the same cell sums (~0.12 ms).
    The result equals OpenCV's up to float rounding (1 grey level in ~0.01 % of pixels).
    """
    h, w = img.shape[:2]
    dw, dh = int(round(w * s)), int(round(h * s))
    inv = 1.0 / s if s > 0 else 0.0
    if (h * w <= _AREA_CV2_MAX_PX or img.ndim != 2 or s >= 1.0 or dw < 1 or dh < 1
            or abs(inv - round(inv)) < 1e-9):  # OpenCV's integer-factor path is fast (and rounds up)
        return cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    # the cell means from bilinear samples of the integral at the cell corners (compiled)
    return area_cells(_integral(img), h, w, dh, dw, inv)  # (the integral is valid until the next call)


def window_past_edge(gray: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """``gray[y0:y1, x0:x1]`` for a window that may reach past the frame: the part outside is
    the frame's border pixels repeated (a view of ``gray`` when the window is inside)."""
    h, w = gray.shape[:2]
    cx0, cy0, cx1, cy1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    crop = gray[cy0:cy1, cx0:cx1]
    if (cx0, cy0, cx1, cy1) == (x0, y0, x1, y1) or crop.size == 0:
        return crop
    return cv2.copyMakeBorder(crop, cy0 - y0, y1 - cy1, cx0 - x0, x1 - cx1, cv2.BORDER_REPLICATE)


def _thumbnail(gray: np.ndarray) -> np.ndarray:
    """The frame's 16 x 16 px block means (the idle gate's change test; sensor noise averages out)."""
    h, w = gray.shape[:2]
    return cv2.resize(gray, (max(1, w // 16), max(1, h // 16)), interpolation=cv2.INTER_AREA)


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
                 deadband_pos: float, deadband_scale: float, max_lag: float = 0.05) -> None:
        self.min_cutoff = min_cutoff
        self.max_lag = max_lag
        self.beta = beta
        self.scale_cutoff = scale_cutoff
        self.db_pos = deadband_pos
        self.db_scale = deadband_scale
        self.reset()

    def reset(self) -> None:
        self._filt: list[float] | None = None  # cx, cy, log(w)
        self._deriv = [0.0, 0.0, 0.0]
        self._out: list[float] | None = None
        self._t = 0.0

    @staticmethod
    def _alpha(cutoff: float, dt: float) -> float:
        tau = 1.0 / (2.0 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def update(self, box: Box, t: float) -> Box:
        # plain floats (three numbers: numpy's per-call cost was most of the time); the same
        # IEEE operations in the same order, and np.hypot (math.hypot rounds differently in
        # ~0.2 % of cases)
        x, y, w, h = box
        meas = [x + w / 2.0, y + h / 2.0, math.log(max(w, 1.0))]
        filt, out, deriv = self._filt, self._out, self._deriv
        if filt is None or out is None:
            self._filt = list(meas)
            self._out = list(meas)
            self._t = t
            return self.box
        dt = t - self._t
        if dt <= 0:
            dt = 1.0 / 30.0  # repeated / unordered timestamps: assume a nominal frame step
        self._t = t
        w_ref = math.exp(filt[2])
        raw_d = [(m - f) / dt for m, f in zip(meas, filt)]
        raw_d[0] /= w_ref                       # face widths per second
        raw_d[1] /= w_ref
        a_d = self._alpha(1.0, dt)
        for i in range(3):
            deriv[i] += a_d * (raw_d[i] - deriv[i])
        speed = float(np.hypot(deriv[0], deriv[1]))
        a_pos = self._alpha(self.min_cutoff + self.beta * speed, dt)
        a_scale = self._alpha(self.scale_cutoff + self.beta * abs(deriv[2]), dt)
        filt[0] += a_pos * (meas[0] - filt[0])
        filt[1] += a_pos * (meas[1] - filt[1])
        filt[2] += a_scale * (meas[2] - filt[2])
        # bounded lag: the One-Euro's speed estimate is itself low-passed, so at the start of a
        # fast move it still smooths hard; a measurement further than max_lag widths away is
        # beyond the Haar jitter (~1.5 % W, 3 sigma ~ 5 %), i.e. real motion: follow it so the
        # filtered box is never more than max_lag behind
        if self.max_lag > 0:
            lx, ly = meas[0] - filt[0], meas[1] - filt[1]
            dist_lag = float(np.hypot(lx, ly))
            bound = self.max_lag * w_ref
            if dist_lag > bound:
                k = (dist_lag - bound) / dist_lag
                filt[0] += lx * k
                filt[1] += ly * k
        w_out = math.exp(out[2])
        dx, dy = filt[0] - out[0], filt[1] - out[1]
        dist = float(np.hypot(dx, dy))
        band = self.db_pos * w_out
        if dist > band:
            k = (dist - band) / dist
            out[0] += dx * k
            out[1] += dy * k
        ds = filt[2] - out[2]
        if abs(ds) > self.db_scale:
            out[2] += ds - math.copysign(self.db_scale, ds)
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
    supported: bool = False  # Haar missed; an external observation (colour markers) moved the box
    held: bool = False  # nothing observed the face this frame (no Haar, appearance, shift or support): the last box


class FaceTracker:
    """Finds the largest face, then tracks it frame to frame (see module docstring)."""

    def __init__(self, config: FaceConfig | None = None) -> None:
        self.cfg = config or FaceConfig()
        self._cascade = load_cascade(self.cfg.cascade)
        c = self.cfg
        self._stab = BoxStabilizer(c.min_cutoff, c.beta, c.scale_cutoff, c.deadband_pos, c.deadband_scale,
                                   c.max_lag)
        self._raw: Box | None = None        # last Haar box (unstabilised)
        self._last_seen: float = -math.inf  # time of the last detection
        self._last_full: float = -math.inf  # time of the last full-frame search
        self._vel: tuple[float, float] = (0.0, 0.0)  # raw box centre velocity, px/s
        # last detected face at tracking scale (``_template``): the crop is kept per detection
        # and only resized when a miss needs it (~0.15 ms a frame saved)
        self._tpl: np.ndarray | None = None
        self._tpl_src: tuple[np.ndarray, float] | None = None
        self._bridged: Box | None = None  # template-tracked box while Haar misses
        self._base_t: float = -math.inf   # time of the last observed box (Haar, support or bridge)
        self._prior: tuple[float, float] | None = None  # last detected width and its time
        # last frame's face for this frame's shift (patch, region x0/y0/factor, box)
        self._flow_ref: tuple[np.ndarray, tuple[int, int, int], Box] | None = None
        self._hann: np.ndarray | None = None
        self._flow_keep: tuple[np.ndarray, tuple[int, int, int], Box] | None = None
        self._flow_n = 0
        self._haar_ok = False             # the last Haar search found the face
        #: Haar on every n-th tracked frame (FaceConfig.haar_every; settable live)
        self.haar_every = max(1, int(self.cfg.haar_every))
        self.flow_frames = 0  # frames whose box came from the shift alone (no Haar)
        self.full_searches = 0
        self.past_edge = 0  # faces found only by a search past the frame's edge (EDGE_PAD)
        self.supported = 0  # frames carried by the external support (marker mode)
        #: idle gate (FaceConfig.idle_*): first frame's time, the last fruitless whole-frame
        #: search's time and thumbnail, and the faceless frames it skipped
        self._start_t: float | None = None
        self._idle_t = -math.inf
        self._idle_thumb: np.ndarray | None = None
        self.idle_skips = 0
        #: the head roll (radians) this update searches at: the caller's estimate (``update``'s
        #: ``roll``), or during a whole-range search the angle being tried; after ``update`` the
        #: roll the face was found at (what the detectors' upright frame should use)
        self.search_roll = 0.0
        self._acq_k = 0  # fruitless whole-range searches so far (every 4th also tries a turn)
        #: the tracker's own clock (:meth:`_clock`): last time, its offset from the frames' t and
        #: the last forward step
        self._clock_t: float | None = None
        self._clock_off = 0.0
        self._clock_dt = 1.0 / 30.0

    def _clock(self, t: float) -> float:
        """The time this tracker runs on: the frames' ``t`` while it moves forward; when it repeats
        or goes back (a looping file, a broken camera clock, ``t`` = 0 on every frame), one step of
        the last forward interval on from the previous frame, and the frames' intervals from there.
        So a hold or a search interval still expires after its time's worth of frames (before, a
        face that had left was held as tracking for as long as ``t`` did not advance)."""
        prev = self._clock_t
        ti = t + self._clock_off
        if prev is not None:
            if ti <= prev:
                ti = prev + self._clock_dt
                self._clock_off = ti - t
            else:
                self._clock_dt = min(max(ti - prev, 1.0 / 240.0), 0.5)
        self._clock_t = ti
        return ti

    def reset(self) -> None:
        """Forget the face (e.g. a new source): the next search covers every size at once."""
        self._drop()
        self._prior = None
        self._start_t = None
        self._idle_t = -math.inf
        self._idle_thumb = None
        self._acq_k = 0
        self._clock_t, self._clock_off = None, 0.0

    def _drop(self) -> None:
        """The face is lost: forget the box and its motion (its last size stays a search hint)."""
        self._stab.reset()
        self._vel = (0.0, 0.0)
        self._tpl = None
        self._tpl_src = None
        self._bridged = None
        self._raw = None
        self._last_seen = -math.inf
        self._last_full = -math.inf
        self._base_t = -math.inf
        self._flow_ref = None
        self._haar_ok = False

    @property
    def tracking(self) -> bool:
        return self._raw is not None

    # -- detection primitives --------------------------------------------------------------
    def _detect(self, img: np.ndarray, min_px: int, max_px: int, scale_factor: float, roll: float = 0.0,
                centre: tuple[float, float] | None = None) -> np.ndarray:
        """Haar boxes in ``img``; with ``roll`` (radians, the head's pupil-line angle) on ``img``
        turned about ``centre`` (default: its middle) so that such a head is upright, each box's
        centre turned back (its size kept: the box is the face's, in the face's own frame)."""
        m: np.ndarray | None = None
        if roll:
            h, w = img.shape[:2]
            c = centre if centre is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
            m = cv2.getRotationMatrix2D(c, math.degrees(roll), 1.0)
            img = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.cfg.equalize:
            img = cv2.equalizeHist(img)
        found = self._cascade.detectMultiScale(
            img, scaleFactor=scale_factor, minNeighbors=self.cfg.min_neighbors,
            minSize=(min_px, min_px), maxSize=(max_px, max_px))
        found = np.asarray(found, dtype=np.float64).reshape(-1, 4)
        if m is not None and len(found):
            inv = cv2.invertAffineTransform(m)  # (pixel-centre coordinates; boxes are edge-based)
            cx = found[:, 0] + found[:, 2] / 2.0 - 0.5
            cy = found[:, 1] + found[:, 3] / 2.0 - 0.5
            found[:, 0] = inv[0, 0] * cx + inv[0, 1] * cy + inv[0, 2] + 0.5 - found[:, 2] / 2.0
            found[:, 1] = inv[1, 0] * cx + inv[1, 1] * cy + inv[1, 2] + 0.5 - found[:, 3] / 2.0
        return found

    def search_band(self, gray: np.ndarray, lo: float, hi: float, px: float | None = None,
                    roll: float = 0.0, past_edge: bool = False) -> list[Box]:
        """Faces ``lo``..``hi`` px wide anywhere in the frame, largest first, searched on the frame
        scaled so that a ``lo`` face is ``px`` wide (default ``detect_min_px``); a head rolled by
        ``roll`` radians is looked for on the frame turned upright about its middle; ``past_edge``:
        when nothing is found, again with the frame's border repeated around it (EDGE_PAD of the
        band's smallest face), for a face partly out of the frame."""
        s = min(1.0, (px or self.cfg.detect_min_px) / max(lo, 1.0))
        img = gray if s >= 1.0 else area_resize(gray, s)
        min_px = max(20, int(round(lo * s)))
        max_px = min(max(img.shape[:2]), int(math.ceil(hi * s)))
        if min_px > min(img.shape[:2]) or max_px < min_px:
            return []
        found = self._detect(img, min_px, max_px, 1.1, roll)
        if len(found) == 0 and past_edge:
            # a face partly out of the frame (see EDGE_PAD): the frame's border repeated around it
            pad = int(math.ceil(EDGE_PAD * min_px))
            found = self._detect(cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE),
                                 min_px, max_px, 1.1, roll)
            found[:, :2] -= pad
        found = found / s
        boxes = [tuple(map(float, b)) for b in found]
        boxes.sort(key=lambda b: -b[2] * b[3])
        return boxes  # type: ignore[return-value]

    def detect_full(self, gray: np.ndarray, roll: float = 0.0) -> list[Box]:
        """All faces in the frame (downscaled search over every size), largest first; ``roll``:
        heads rolled that much (radians), on the frame turned upright."""
        h, w = gray.shape[:2]
        return self.search_band(gray, self.cfg.min_face_frac * min(h, w), float(max(h, w)), roll=roll)

    def detect_near(self, gray: np.ndarray, box: Box, margin: float | None = None,
                    scale_range: float | None = None, px: float | None = None,
                    roll: float | None = None, past_edge: bool = False) -> Box | None:
        """The face near ``box`` (window search with the face ``px`` wide, default ``track_px``), or None.

        ``past_edge``: the search for a face partly out of the frame instead: only when ``box``
        lies within EDGE_NEAR of the frame's edge, in the window let past the edge by EDGE_PAD
        of the face (the part outside the frame is its border repeated); else None.

        ``roll`` (radians; default: the roll this update searches at, ``search_roll``): the window
        is turned about the box centre so that a head rolled that much is upright for the cascade
        (which loses a face beyond ~15-20 deg of roll); the window is grown so that the turned
        one still holds the margin's pixels."""
        margin = self.cfg.search_margin if margin is None else margin
        scale_range = self.cfg.scale_range if scale_range is None else scale_range
        roll = self.search_roll if roll is None else roll
        h, w = gray.shape[:2]
        x, y, bw, bh = box
        m = margin * bw
        if roll:
            grow = abs(math.cos(roll)) + abs(math.sin(roll))
            m = (0.5 * bw + m) * grow - 0.5 * bw
        box_m = (x - m, y - m, x + bw + m, y + bh + m)
        if not past_edge:
            return self._detect_window(gray, box, box_m, (0.0, 0.0, float(w), float(h)), px, scale_range, roll)
        if not _near_edge(box, w, h, EDGE_NEAR * bw):
            return None
        # a face partly out of the frame: the cascade needs all of it in its window, so the
        # window reaches past the edge (by up to EDGE_PAD of the face), the border repeated
        pad = EDGE_PAD * bw
        found = self._detect_window(gray, box, box_m, (-pad, -pad, w + pad, h + pad), px, scale_range, roll)
        if found is not None:
            self.past_edge += 1
        return found

    def _detect_window(self, gray: np.ndarray, box: Box, win: tuple[float, float, float, float],
                       limit: tuple[float, float, float, float], px: float | None, scale_range: float,
                       roll: float) -> Box | None:
        """:meth:`detect_near`'s search in the window ``win`` (x0, y0, x1, y1) cut to ``limit``
        (the frame, or past it: the part outside the frame is its border repeated)."""
        h, w = gray.shape[:2]
        x, y, bw, bh = box
        x0, y0 = max(int(math.floor(limit[0])), int(win[0])), max(int(math.floor(limit[1])), int(win[1]))
        x1 = min(int(math.ceil(limit[2])), int(math.ceil(win[2])))
        y1 = min(int(math.ceil(limit[3])), int(math.ceil(win[3])))
        if min(x1, w) - max(x0, 0) < 20 or min(y1, h) - max(y0, 0) < 20:
            return None
        s = min(1.0, (px or self.cfg.track_px) / bw)
        crop = window_past_edge(gray, x0, y0, x1, y1)
        img = crop if s >= 1.0 else area_resize(crop, s)
        exp_px = bw * s
        min_px = max(20, int(exp_px / scale_range))
        max_px = int(math.ceil(exp_px * scale_range))
        if min_px > min(img.shape[:2]):
            return None
        centre = ((x + bw / 2 - x0) * s - 0.5, (y + bh / 2 - y0) * s - 0.5) if roll else None
        found = self._detect(img, min_px, max_px, self.cfg.track_scale_factor, roll, centre)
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

    def detect_larger(self, gray: np.ndarray, box: Box) -> list[Box]:
        """Faces at least ``larger_frac`` x the tracked one's width anywhere in the frame, largest first.

        The periodic check only has to find a face *larger* than the tracked one, so it can run
        on a frame scaled until the tracked face is ``detect_min_px`` wide: a few thousand
        pixels instead of the full search's ~50k, ~1 ms instead of 17-30 ms.
        """
        return self.search_band(gray, self.cfg.larger_frac * box[2], float(max(gray.shape[:2])))

    # -- tracking --------------------------------------------------------------------------
    def _acquire(self, gray: np.ndarray, t: float) -> Box | None:
        """Full-frame search, largest face first; a candidate is confirmed by a finer window search.

        A face seen in the last ``_PRIOR_S`` (lost in a fast move, a blur, a turn) is looked for at
        its own size only (``_PRIOR_RANGE`` either way), on a frame scaled so that the smallest such
        face is ``_BAND_PX`` wide: ~3 ms instead of the 17-30 ms of a search over every size, which
        runs for a new face and once the lost one has been gone longer than that.
        """
        whole = not (self._prior is not None and t - self._prior[1] <= _PRIOR_S)
        thumb: np.ndarray | None = None
        if whole and self._idle(t):
            thumb = _thumbnail(gray)
            if not self._idle_due(thumb, t):
                self.idle_skips += 1
                return None
        self._last_full = t
        self.full_searches += 1
        if not whole:
            pw = self._prior[0]  # type: ignore[index]
            cands = self.search_band(gray, pw / _PRIOR_RANGE, pw * _PRIOR_RANGE, _BAND_PX, self.search_roll,
                                     past_edge=True)
            found = self._first_confirmed(gray, cands, _LOOK_PX)  # at least the candidate's resolution
            if found is not None:
                return found
        else:
            hint = self.search_roll
            upright = self.detect_full(gray, hint)
            found = self._first_confirmed(gray, upright)
            if found is not None:
                return found
            # a head tilted beyond the cascade's reach (about +-15-20 deg) is looked for at
            # +-ACQUIRE_ROLL from the caller's roll, one angle on every 4th fruitless search (a
            # faceless frame costs 1.25 searches on average; every other one cost 1.5, 73 instead
            # of 45 ms a frame on lp_d12's empty room; an upright face is found at once), and
            # both angles on the first one (since start or reset): a head already tilted either
            # way when tracking starts is found on the first frame, not the fifth
            k = self._acq_k
            self._acq_k += 1
            if k % 4 == 0:
                turns = (ACQUIRE_ROLL, -ACQUIRE_ROLL) if k == 0 else (ACQUIRE_ROLL if k % 8 == 0 else -ACQUIRE_ROLL,)
                for turn in turns:
                    self.search_roll = hint + turn
                    found = self._first_confirmed(gray, self.detect_full(gray, self.search_roll))
                    if found is not None:
                        return found
                self.search_roll = hint
            # last, the upright candidates looked at closer (``_LOOK_PX`` instead of the tracking
            # size): a head bowed forward under hair (``st_sample2_2`` of the unseen set) was a
            # candidate on 11 of its first 12 frames but confirmed at 36 px on none, and at 48 px
            # on all 11 (unseen detection 0.989 -> 0.997, still no false face).  Only after the
            # turned searches, and only when 36 px missed: a tilted head (the rot+22 robustness
            # row) confirmed upright at 48 px started with the wrong roll and lost frames, and
            # confirming every candidate at 48 px moved the dev boxes (r brow 0.804 -> 0.763)
            if upright:
                found = self._first_confirmed(gray, upright, _LOOK_PX)
                if found is not None:
                    return found
        if thumb is not None:
            self._idle_t, self._idle_thumb = t, thumb
        return None

    def _idle(self, t: float) -> bool:
        """No face for ``idle_after_s`` (since the first frame for a new source): the gate is on."""
        if self._start_t is None or t < self._start_t:
            self._start_t = t
        c = self.cfg
        return c.idle_interval_s > 0 and t - max(self._last_seen, self._start_t) > c.idle_after_s

    def _idle_due(self, thumb: np.ndarray, t: float) -> bool:
        """Whether the idle gate lets a whole-frame search run now (see ``FaceConfig.idle_*``)."""
        c = self.cfg
        last = self._idle_thumb
        if last is None or last.shape != thumb.shape or not (0.0 <= t - self._idle_t < c.idle_interval_s):
            return True
        if t - self._idle_t < c.idle_min_gap_s:
            return False
        return int(cv2.absdiff(thumb, last).max()) >= c.idle_change

    def _first_confirmed(self, gray: np.ndarray, cands: list[Box], px: float | None = None) -> Box | None:
        """The first of ``cands`` (largest first) that :meth:`_confirm` confirms, or None."""
        for cand in cands:
            confirmed = self._confirm(gray, cand, px)
            if confirmed is not None:
                return confirmed
        return None

    def _confirm(self, gray: np.ndarray, cand: Box, px: float | None = None) -> Box | None:
        """A second, finer window search around a candidate (the face ``px`` wide, default
        ``track_px``), settled at the tracking scale range.

        A candidate of the coarse search for a lost face is checked at ``_LOOK_PX``: at the
        tracking size (36 px) the pitched-up head of lp_d12 that the 40 px search found was missed
        (the whole-range search had found it only when its candidate was small, i.e. looked at
        with more pixels)."""
        confirmed = self.detect_near(gray, cand, scale_range=1.5, px=px)
        if confirmed is None:  # a candidate partly out of the frame (a search past the edge found it)
            confirmed = self.detect_near(gray, cand, scale_range=1.5, px=px, past_edge=True)
        if confirmed is not None:
            confirmed = self.detect_near(gray, confirmed) or confirmed
        return confirmed

    def _predicted(self, t: float) -> Box | None:
        """The last observed box (Haar, support or bridge) moved by the box's recent velocity to
        time ``t`` (at most 1 W)."""
        if self._raw is None:
            return None
        x, y, w, h = self._bridged if self._bridged is not None else self._raw
        dt = min(max(t - self._base_t, 0.0), self.cfg.hold_s)
        dx, dy = self._vel[0] * dt, self._vel[1] * dt
        d = math.hypot(dx, dy)
        if d > w:
            dx, dy = dx * w / d, dy * w / d
        return (x + dx, y + dy, w, h)

    def _track_velocity(self, box: Box, t: float) -> None:
        """Update the box-centre velocity (px/s, lightly low-passed) from the last observed box."""
        base = self._bridged if self._bridged is not None else self._raw
        if base is not None and t > self._base_t:
            dt = t - self._base_t
            v = ((box[0] + box[2] / 2 - base[0] - base[2] / 2) / dt,
                 (box[1] + box[3] / 2 - base[1] - base[3] / 2) / dt)
            self._vel = (0.5 * (self._vel[0] + v[0]), 0.5 * (self._vel[1] + v[1]))
        else:
            self._vel = (0.0, 0.0)
        self._base_t = t

    def _crop(self, gray: np.ndarray, box: Box, margin: float) -> tuple[np.ndarray, float, int, int] | None:
        """``box`` grown by ``margin`` widths, cut from ``gray`` (a view), with the scale that makes
        the face track_px wide."""
        h, w = gray.shape[:2]
        x, y, bw, bh = box
        m = margin * bw
        x0, y0 = max(0, int(x - m)), max(0, int(y - m))
        x1, y1 = min(w, int(math.ceil(x + bw + m))), min(h, int(math.ceil(y + bh + m)))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        return gray[y0:y1, x0:x1], self.cfg.track_px / bw, x0, y0

    def _patch(self, gray: np.ndarray, box: Box, margin: float) -> tuple[np.ndarray, float, int, int] | None:
        """``box`` grown by ``margin`` widths, cut from ``gray`` and scaled so the face is track_px wide."""
        cut = self._crop(gray, box, margin)
        if cut is None:
            return None
        crop, s, x0, y0 = cut
        return area_resize(crop, s), s, x0, y0

    @property
    def _template(self) -> np.ndarray | None:
        """The last detected face at tracking scale, resized on first use (only a Haar miss needs it)."""
        if self._tpl is None and self._tpl_src is not None:
            crop, s = self._tpl_src
            self._tpl = area_resize(crop, s)
            self._tpl_src = None
        return self._tpl

    def _bridge(self, gray: np.ndarray, pred: Box) -> Box | None:
        """Where the last detected face's appearance is now (template match near ``pred``), or None.

        Haar misses a face for a few frames under motion blur, yaw or glasses glare; the face
        still looks like it did a frame ago.  A normalised cross-correlation of the last detected
        face (at tracking scale, ~36 px: ~0.1 ms) keeps the box on the head meanwhile, only
        while the hold lasts, and only for a clear match (``bridge_min_score``).
        """
        if self._template is None:
            return None
        cut = self._patch(gray, pred, self.cfg.lost_margin)
        if cut is None:
            return None
        img, s, x0, y0 = cut
        tpl = self._template
        if img.shape[0] < tpl.shape[0] or img.shape[1] < tpl.shape[1]:
            return None
        res = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)
        _, score, _, (mx, my) = cv2.minMaxLoc(res)
        if score < self.cfg.bridge_min_score:
            return None
        bw = pred[2]
        return (x0 + mx / s, y0 + my / s, bw, bw)

    def _flow_patch(self, gray: np.ndarray, region: tuple[int, int, int]) -> np.ndarray | None:
        x0, y0, k = region
        side = k * _FLOW_PX
        h, w = gray.shape[:2]
        if x0 < 0 or y0 < 0 or x0 + side > w or y0 + side > h:
            return None
        crop = gray[y0:y0 + side, x0:x0 + side]
        img = crop if k == 1 else cv2.resize(crop, (_FLOW_PX, _FLOW_PX), interpolation=cv2.INTER_AREA)
        return img.astype(np.float32)

    def _flow_begin(self, gray: np.ndarray, box: Box) -> None:
        """Keep the face at ``box``, block-averaged to ``_FLOW_PX`` (an integer factor: ~0.03 ms),
        as the reference for the next frame's shift."""
        self._flow_ref = None
        x, y, bw, _ = box
        k = max(1, int(bw // _FLOW_PX))
        side = k * _FLOW_PX
        region = (int(round(x + bw / 2 - side / 2)), int(round(y + bw / 2 - side / 2)), k)
        patch = self._flow_patch(gray, region)
        if patch is not None:
            self._flow_ref = (patch, region, box)

    def _flow_step(self, gray: np.ndarray) -> Box | None:
        """The last frame's box moved by the face's shift since then (phase correlation of the same
        frame region), or None when there is no clear shift."""
        if self._flow_ref is None:
            return None
        ref, region, box = self._flow_ref
        self._flow_ref = None
        self._flow_keep = None
        cur = self._flow_patch(gray, region)
        if cur is None:
            return None
        if self._hann is None:
            self._hann = cv2.createHanningWindow((_FLOW_PX, _FLOW_PX), cv2.CV_32F)
        (dx, dy), response = cv2.phaseCorrelate(ref, cur, self._hann)
        k = region[2]
        shift = math.hypot(dx, dy)
        if response < _FLOW_MIN_RESPONSE or shift * k > _FLOW_MAX_SHIFT * box[2]:
            return None
        if shift < _FLOW_NOISE_PX:
            self._flow_keep = (ref, region, box)  # the next frame is compared with the same one
            return box
        return (box[0] + dx * k, box[1] + dy * k, box[2], box[3])

    def _flow_only(self, gray: np.ndarray, moved: Box, t: float, detected: bool) -> FaceObs:
        """A frame whose box is the last one moved by the measured shift: between Haar frames
        (``detected``: Haar found the face at most ``haar_every`` frames ago) or over a Haar miss."""
        self._track_velocity(moved, t)
        self._bridged = moved
        if self._flow_keep is not None:  # no motion: keep the reference, so slow drift adds up
            self._flow_ref = self._flow_keep
        else:
            self._flow_begin(gray, moved)
        self.flow_frames += 1
        return FaceObs(self._stab.update(moved, t), None, detected, False)

    def _observe(self, det: Box, t: float, gray: np.ndarray | None = None) -> None:
        """Record a detection: velocity, last box, the face's size for a re-acquisition, template."""
        self._track_velocity(det, t)
        self._bridged = None
        self._raw = det
        self._last_seen = t
        self._prior = (det[2], t)
        if gray is not None and self.cfg.bridge_min_score < 1.0:
            cut = self._crop(gray, det, 0.0)
            self._tpl = None
            self._tpl_src = None if cut is None else (cut[0].copy(), cut[1])

    def update(self, gray: np.ndarray, t: float,
               support: Callable[[Box], Box | None] | None = None, roll: float = 0.0) -> FaceObs | None:
        """Track the face in a grey frame at time ``t`` (seconds).

        ``support`` (marker mode): called with the predicted box when Haar misses a tracked face;
        it returns where other evidence of *this* face puts the box (the colour markers' rigid
        motion, :meth:`MarkerTracker.follow`) or None.  A supported frame counts as an observation
        (the face is kept, no full-frame search); the appearance template stays the last Haar
        face.  Without Haar or support the usual hold / bridge / loss rules apply.

        ``roll`` (radians, the head's pupil-line angle in the image; the pipeline's estimate from
        the last frames): the cascade searches turned by it, so a tilted head stays found;
        ``search_roll`` then says the roll the face was found at (a whole-range search may find
        it at another angle).
        """
        full = False
        det: Box | None = None
        self.search_roll = float(roll)
        t = self._clock(t)
        pred = self._predicted(t)
        moved = self._flow_step(gray) if pred is not None and self.haar_every > 1 else None
        if moved is not None:
            pred = moved
            self._flow_n += 1
            if self._haar_ok and self._flow_n % self.haar_every:
                return self._flow_only(gray, moved, t, True)
        if pred is not None:
            det = self.detect_near(gray, pred)
            if det is None:
                # a fast move can leave the window: look again in a wider one (still cheap)
                # with a finer look (``_LOOK_PX``): what the first look missed is often blur
                det = self.detect_near(gray, pred, margin=self.cfg.lost_margin, scale_range=1.5,
                                       px=_LOOK_PX)
                if det is None:
                    # a face partly out of the frame (EDGE_PAD): the same look past the edge
                    det = self.detect_near(gray, pred, margin=self.cfg.lost_margin, scale_range=1.5,
                                           px=_LOOK_PX, past_edge=True)
                if det is not None:
                    det = self.detect_near(gray, det) or det
            interval = self.cfg.redetect_interval_s
            if det is not None and interval > 0 and t - self._last_full >= interval:
                # periodic check for a larger face elsewhere (the tracked one wins overlaps);
                # only larger faces matter, so the search runs on a coarse frame (~1 ms)
                self._last_full = t
                for other in self.detect_larger(gray, det):
                    if _iou(other, det) >= 0.3 or other[2] <= det[2]:
                        continue
                    confirmed = self._confirm(gray, other)
                    if confirmed is not None and _iou(confirmed, det) < 0.3 and confirmed[2] > det[2]:
                        log.info("switching to a larger face at %s", confirmed)
                        self._stab.reset()
                        self._vel = (0.0, 0.0)
                        self._raw = None
                        det = confirmed
                        break
        if det is None and pred is not None and support is not None:
            moved = support(pred)
            if moved is not None:
                self._observe(moved, t)
                self.supported += 1
                return FaceObs(self._stab.update(moved, t), None, False, False, True)
        bridged: Box | None = None
        if det is None and pred is not None and t - self._last_seen <= self.cfg.hold_s:
            bridged = self._bridge(gray, pred)
        # a full search when nothing is tracked, when the misses go on, and at once when neither
        # Haar nor the appearance finds the face near where it was (a lost face is searched for
        # at its own size first: a few ms), so a box the face has left is not held
        if det is None and (self._raw is None or t - self._last_seen > self.cfg.hold_s / 2
                            or (bridged is None and moved is None)):
            full = True
            det = self._acquire(gray, t)
            if det is not None and self._raw is not None and _iou(det, self._raw) < 0.1:
                self._stab.reset()  # a different place: do not glide there
                self._raw = None
        if det is not None:
            fused = det
            if moved is not None and not full:
                # Haar corrects the shift-carried box, position and size, by a fraction
                # (its jitter is averaged)
                g = _HAAR_GAIN
                fused = (moved[0] + g * (det[0] - moved[0]), moved[1] + g * (det[1] - moved[1]),
                         moved[2] + g * (det[2] - moved[2]), moved[3] + g * (det[3] - moved[3]))
            self._observe(det, t, gray)
            self._haar_ok = True
            if self.haar_every > 1:  # (the shift reference is only read between Haar frames)
                self._flow_begin(gray, fused)
            else:
                self._flow_ref = None
            return FaceObs(self._stab.update(fused, t), det, True, full)
        self._haar_ok = False
        if moved is not None and self._raw is not None and t - self._last_seen <= self.cfg.hold_s:
            return self._flow_only(gray, moved, t, False)  # Haar missed: the shift bridges
        if self._raw is not None and t - self._last_seen <= self.cfg.hold_s:
            if bridged is not None:
                self._track_velocity(bridged, t)
                self._bridged = bridged
                return FaceObs(self._stab.update(bridged, t), None, False, full)
            return FaceObs(self._stab.box, None, False, full, held=True)
        self._drop()
        return None
