"""PostProcessor: detector output (raw TrackResult) in, smoothed points and channels out.

Order per frame: input checks -> fixation (dropouts, jumps) -> smoothing (accepted points) ->
hold positions for dropped-out points -> face-aligned frame -> blink values (from the eyelid
apertures) -> closing eyes' effective pupils (``closed_eyes.py``) -> features -> neutral
calibration (if running) -> channels (a winking eye's gaze from the open one).  No I/O;
the only clock read is the stage timing.
"""

from __future__ import annotations

import difflib
import logging
import math
import time
from dataclasses import replace
from typing import Any

import numpy as np
from pydantic import ValidationError

from protocol.names import CHANNEL_NAMES, EYE_CORNER_POINTS, POINT_NAMES
from server.tracking.processing.blink import BlinkEstimator
from server.tracking.processing.channels import channels_from_features, eye_features, measure_features
from server.tracking.processing.closed_eyes import ClosedEyes, conjugate_gaze
from server.tracking.processing.config import ProcessingConfig
from server.tracking.processing.face_frame import FaceFrame, face_frame
from server.tracking.processing.filters import FilterEvents, OneEuroFilter, PointFilter, make_filter
from server.tracking.processing.fixation import Fixation
from server.tracking.processing.motion import IDENTITY, box_motion, head_motion
from server.tracking.processing.neutral import FACE_W_PER_IPD, Neutral, NeutralAccumulator, population_neutral
from server.tracking.pupil_model import PupilModel
from server.tracking.result import PointObs, TrackResult

log = logging.getLogger(__name__)

_INDEX = {name: i for i, name in enumerate(POINT_NAMES)}
_N = len(POINT_NAMES)
#: Points that may drive the head-motion estimate.  Eye corners are left out: the tracker
#: models them from the long-term pupil centre in the face box (server/tracking/eyes.py),
#: so they carry the box's lag rather than a measurement of the head.
_MOTION_POINTS = np.array([name not in EYE_CORNER_POINTS for name in POINT_NAMES])
_FILTER_OPTIONS = {"smoothing", "min_cutoff", "beta", "d_cutoff", "buffer_size", "max_gap_s", "link_cutoffs",
                   "pupil_beta", "pupil_d_cutoff", "mouth_beta"}
_LIVE_FILTER_OPTIONS = {"min_cutoff", "beta", "d_cutoff", "pupil_beta", "pupil_d_cutoff", "mouth_beta"}
_PUPILS = np.array([name in ("pupil_l", "pupil_r") for name in POINT_NAMES])
_MOUTH = np.array([name.startswith("mouth") for name in POINT_NAMES])
#: the mouth's vertical points (mouth_open subtracts them), apart from the corners (mouth_wide)
_MOUTH_VERTICAL = np.array([name.startswith("mouth") and name.endswith(("_top", "_bottom")) for name in POINT_NAMES])
_BROWS = np.array([name.startswith("brow") for name in POINT_NAMES])
_MOUTH_CORNERS = np.array([name in ("mouth_l", "mouth_r") for name in POINT_NAMES])
#: link groups of ``link_cutoffs="features"``: pupils with brows (the brow raise subtracts them),
#: the mouth corners (mouth_wide subtracts them), the mouth's top/bottom points (mouth_open), the
#: eye corners (gaze subtracts them from the pupils, but they are modelled from the face box, so
#: they must not be opened by a saccade)
_FEATURE_GROUPS = np.array([0 if name.startswith(("pupil", "brow")) else 3 if _MOUTH_VERTICAL[i]
                            else 1 if name.startswith("mouth") else 2
                            for i, name in enumerate(POINT_NAMES)], dtype=np.int64)
_LIVE_OPTIONS = {"marker_min_cutoff", "motion_noise_sigmas", "ipd_tau_s",  # read from self.config every frame
                 "mouth_min_cutoff", "mouth_open_min_cutoff", "brow_min_cutoff", "blink_gaze", "closed_eyes",
                 "two_way_cutoff_scale", "two_way_marker_cutoff_scale", "mouth_despike", "brow_despike"}
_PUPIL_L, _PUPIL_R = _INDEX["pupil_l"], _INDEX["pupil_r"]


class PostProcessor:
    """Stateful per-stream post-processing of detector results (one instance per video stream)."""

    def __init__(self, config: ProcessingConfig | None = None, two_way: bool = False) -> None:
        self.config = config if config is not None else ProcessingConfig()
        #: one run of a two-way (forward + backward) smoother (``server.tracking.offline.TwoWaySmoother``):
        #: the rest cut-offs are scaled by ``two_way_cutoff_scale`` (no lag to trade against noise)
        #: and ``blink_gaze`` is off (the blink is filled from both sides)
        self.two_way = bool(two_way)
        self.neutral: Neutral | None = population_neutral()
        self._pix: dict[str, tuple[float, float]] = {}  # last frame's output points (pixels)
        self._relative: dict[str, tuple[float, float]] | None = {}  # ... in face units, built when asked
        self.frame: FaceFrame | None = None  # last frame's face-aligned frame
        self.features: dict[str, float | None] = {}
        self.dropped: dict[str, int] = {"bad_results": 0, "unknown_points": 0, "bad_points": 0}
        self._calib: NeutralAccumulator | None = None
        #: the last neutral calibration's progress, for the server's status (None = none asked for):
        #: {"state": "calibrating", "frames": n, "of": N} (n face frames averaged so far; 0 while no face
        #: is seen) or {"state": "done", "frames": N, "t": source time it finished}
        self.calibration: dict[str, Any] | None = None
        self._filter_events = FilterEvents()
        self._prev_obs = np.full((_N, 2), np.nan)  # last frame's observations (head motion) ...
        self._prev_usable = np.zeros(_N, dtype=bool)  # ... and which of them may drive it
        self._cut_key: tuple | None = None  # _row_cutoffs' cache: (marker names, cut-offs) ...
        self._cut: np.ndarray | None = None  # ... and the array it gave
        self._prev_face: tuple[float, float, float, float] | None = None
        self.motion_source = "none"  # how the last frame's head motion was estimated
        self._ipd = PupilModel()  # opt-in (ipd_tau_s > 0): IPD following the face scale (server/tracking/pupil_model.py)
        self.blink = BlinkEstimator()  # eyelid apertures -> eye_blink_l/r (processing/blink.py)
        self._closed = ClosedEyes()  # closing eyes' effective pupils for the channels (processing/closed_eyes.py)
        self._build()

    # ------------------------------------------------------------------ state
    def _build(self) -> None:
        c = self.config
        self._filter: PointFilter = _make_filter(c)
        self._fix = Fixation(_N, hold_frames=c.hold_frames, hold_seconds=c.hold_seconds, conf_floor=c.conf_floor,
                             jump_max=_row_jump_max(c), jump_confirm=c.jump_confirm, held_conf=c.held_conf,
                             row_hold_seconds=_row_hold_seconds(c))

    def reset(self) -> None:
        """Forget filters and held points (keeps the neutral and any running calibration)."""
        self._accumulate_events()
        self._filter.reset()
        self._fix.reset()
        self._prev_usable = np.zeros(_N, dtype=bool)
        self._prev_face = None
        self._ipd.reset()
        self.blink.reset()
        self._closed.reset()
        self._pix, self._relative, self.frame, self.features = {}, {}, None, {}

    @property
    def relative(self) -> dict[str, tuple[float, float]]:
        """The last frame's output points in face units (empty without a face frame)."""
        if self._relative is None:
            f = self.frame
            self._relative = {} if f is None else {n: f.to_face(*p) for n, p in self._pix.items()}
        return self._relative

    def _accumulate_events(self) -> None:
        e = self._filter.events
        self._filter_events.duplicate_t += e.duplicate_t
        self._filter_events.backwards_t += e.backwards_t
        self._filter_events.gaps += e.gaps
        e.duplicate_t = e.backwards_t = e.gaps = 0

    @property
    def stats(self) -> dict[str, int]:
        """Cumulative counts of what was dropped, held, rejected or repaired."""
        e = self._filter.events
        out = dict(self.dropped)
        out.update(self._fix.counts.as_dict())
        out["duplicate_t"] = self._filter_events.duplicate_t + e.duplicate_t
        out["backwards_t"] = self._filter_events.backwards_t + e.backwards_t
        out["time_gaps"] = self._filter_events.gaps + e.gaps
        return {k: int(v) for k, v in out.items()}  # (some counters are numpy integers: JSON-safe)

    def set_option(self, name: str, value: object) -> None:
        """Change one :class:`ProcessingConfig` field, validated; unknown name or bad value -> ValueError."""
        fields = ProcessingConfig.model_fields
        if name not in fields:
            # (the nearest names, not all of them: the whole list ran past the protocol's 512-character
            # error text and was cut mid-word)
            close = difflib.get_close_matches(str(name), list(fields), n=3, cutoff=0.5)
            hint = f"did you mean {', '.join(close)}? " if close else ""
            raise ValueError(f"unknown processing option {name!r}; {hint}the {len(fields)} options are listed "
                             f"in docs/tracking.md (ProcessingConfig, server/tracking/processing/config.py)")
        try:
            # strict: a live option's value must have its type (True is no cut-off of 1.0, "2" no 2.0;
            # an int still passes for a float)
            new = ProcessingConfig.model_validate({**self.config.model_dump(), name: value}, strict=True)
        except ValidationError as exc:
            msg = "; ".join(e["msg"] for e in exc.errors())
            raise ValueError(f"invalid value {value!r} for processing option {name!r}: {msg}") from None
        old = self.config
        self.config = new
        if name in _FILTER_OPTIONS and getattr(old, name) != getattr(new, name):
            if name in _LIVE_FILTER_OPTIONS and isinstance(self._filter, OneEuroFilter):
                _tune(self._filter, new)  # live tweak, keeps state
            else:
                self._accumulate_events()
                self._filter = _make_filter(new)
        elif name == "mouth_hold_seconds":
            self._fix.row_hold_seconds = _row_hold_seconds(new)
        elif name in ("jump_max", "mouth_corner_jump_max"):
            self._fix.jump_max = _row_jump_max(new)
        elif name not in _FILTER_OPTIONS and name not in _LIVE_OPTIONS:
            setattr(self._fix, name, getattr(new, name))
        log.info("processing option %s = %r", name, getattr(new, name))

    # ------------------------------------------------------------ calibration
    def calibrate_neutral(self, frames: int = 15) -> None:
        """Average the next ``frames`` face frames into the neutral (replaces it when done)."""
        if not isinstance(frames, int) or isinstance(frames, bool) or frames < 1:
            raise ValueError(f"calibrate_neutral needs a positive frame count, got {frames!r}")
        if self._calib is not None:
            log.info("neutral calibration of %d frames replaces the pending one (%d of %d frames averaged)",
                     frames, self._calib.seen, self._calib.target)
        self._calib = NeutralAccumulator(frames, self.neutral or population_neutral())
        self.calibration = {"state": "calibrating", "frames": 0, "of": int(frames)}

    @property
    def calibrating(self) -> bool:
        return self._calib is not None

    def set_neutral(self, neutral: Neutral | dict | None) -> None:
        """Install a neutral (a Neutral, its ``to_dict()``, or None = population average)."""
        if neutral is None:
            self.neutral = population_neutral()
        elif isinstance(neutral, Neutral):
            self.neutral = replace(neutral)
        elif isinstance(neutral, dict):
            self.neutral = Neutral.from_dict(neutral)
        else:
            raise ValueError(f"neutral must be a Neutral, a dict or None, got {type(neutral).__name__}")

    # ---------------------------------------------------------------- process
    def process(self, raw: TrackResult) -> TrackResult:
        """Smoothed, fixated points and every protocol channel for one detector result."""
        t0 = time.perf_counter()
        if not isinstance(raw, TrackResult):
            raise TypeError(f"process() needs a TrackResult, got {type(raw).__name__}")
        t = float(raw.t) if isinstance(raw.t, (int, float)) and math.isfinite(raw.t) else math.nan
        face = _check_face(raw.face)
        if math.isnan(t) or (raw.face is not None and face is None):
            self.dropped["bad_results"] += 1
            log.debug("dropping a result with bad t=%r or face=%r", raw.t, raw.face)
            return self._empty(raw, "face_lost", "bad timestamp or face box")

        # plain lists first, one array each (a numpy item assignment per point costs more)
        xy_l = [math.nan] * (2 * _N)
        valid_l = [False] * _N
        conf_l = [0.0] * _N
        isfinite = math.isfinite
        for name, p in raw.points.items():
            i = _INDEX.get(name)
            if i is None:
                self.dropped["unknown_points"] += 1
                continue
            try:
                x, y, c = float(p.x), float(p.y), float(p.conf)
            except (AttributeError, TypeError, ValueError):
                self.dropped["bad_points"] += 1
                continue
            if not (isfinite(x) and isfinite(y)):
                self.dropped["bad_points"] += 1
                continue
            xy_l[2 * i] = x
            xy_l[2 * i + 1] = y
            valid_l[i] = bool(p.valid)
            conf_l[i] = c if isfinite(c) else 0.0
        xy = np.array(xy_l).reshape(_N, 2)
        valid = np.array(valid_l)
        conf = np.array(conf_l)

        has_face = face is not None or any(valid_l)
        face_c = None if face is None else (face[0] + face[2] / 2.0, face[1] + face[3] / 2.0)
        scale = _face_scale(face, xy, raw.width)
        if not has_face:
            self._fix.step(t, xy, valid, conf, None, scale)  # ages held points towards expiry
            return self._empty(raw, "face_lost", raw.message, t0)

        motion = self._head_motion(xy, valid, conf, face)
        step = self._fix.step(t, xy, valid, conf, face_c, scale, motion)
        restart = step.relocate | step.expired
        if np.count_nonzero(restart):
            self._filter.reset(np.flatnonzero(restart))
        smooth = self._filter.update(t, xy, step.accept, scale, motion, self._row_cutoffs(raw))
        self._fix.store(step.accept, smooth, face_c, scale)

        points: dict[str, PointObs] = {}
        pix: dict[str, tuple[float, float]] = {}
        accept = step.accept.tolist()
        out_xy = smooth.tolist()
        if self.config.blink_gaze and not self.two_way and step.held[_PUPIL_L] and step.held[_PUPIL_R]:
            _follow_blink_gaze(step.held_xy, xy_l, valid_l)
        held_xy = step.held_xy.tolist() if np.count_nonzero(step.held) else None
        held_conf = step.held_conf.tolist() if held_xy is not None else None
        for i, (name, ok) in enumerate(zip(POINT_NAMES, accept)):
            if ok:
                x, y = out_xy[i]
                c = min(1.0, max(0.0, conf_l[i]))
            elif held_xy is not None and step.held[i]:
                x, y = held_xy[i]
                c = held_conf[i]  # type: ignore[index]
            else:
                continue
            if not (isfinite(x) and isfinite(y)):
                continue
            points[name] = PointObs(x, y, c, ok)
            pix[name] = (x, y)
        if self.config.ipd_tau_s > 0 and self.config.smoothing != "none":  # "none": the detector's points
            self._ipd.tau_s = float(self.config.ipd_tau_s)
            points = self._ipd.update(points, t)
            pix = {name: (p.x, p.y) for name, p in points.items()}

        self.frame = frame = face_frame(points)
        self._pix = pix
        self._relative = None
        lids = raw.eyelids if isinstance(raw.eyelids, dict) else {}
        blinks = self.blink.update(t, lids)
        closure = {"l": blinks["eye_blink_l"], "r": blinks["eye_blink_r"]}
        self.features = measure_features(pix, frame, raw.rois, face, raw.width, raw.height)
        closed_eyes = self.config.closed_eyes
        if closed_eyes:
            eff = self._closed.pupils(pix, closure, t, motion, scale)
            if eff is not None and frame is not None:
                # closing eyes: their brow heights and gaze are measured from their effective
                # pupils (the face frame, so roll, scale and the mouth, stays the detected one's)
                self.features.update(eye_features({**pix, **eff}, raw.rois, frame))
        neutral = self.neutral if self.neutral is not None else population_neutral()
        if neutral.head_size is None and self.features.get("head_size"):
            neutral.head_size = self.features["head_size"]  # first face seen sets the head-scale neutral
            self.neutral = neutral
        if self._calib is not None:
            self._calib.add(self.features)
            if self._calib.done:
                self.neutral = neutral = self._calib.result()
                self._calib = None
                self.calibration = {"state": "done", "frames": int(neutral.frames), "t": round(float(raw.t), 3)}
                log.info("neutral calibrated from %d frames: %s", neutral.frames, neutral.to_dict())
            else:
                self.calibration = {"state": "calibrating", "frames": self._calib.seen, "of": self._calib.target}
        channels = channels_from_features(self.features, neutral)
        if closed_eyes:
            conjugate_gaze(channels, closure)
        channels.update(blinks)
        timings = dict(raw.timings)
        timings["processing"] = (time.perf_counter() - t0) * 1000.0
        return TrackResult(t=raw.t, width=raw.width, height=raw.height, face=face, points=points,
                           channels=channels, markers=list(raw.markers), state="tracking", mode=raw.mode,
                           timings=timings, rois=dict(raw.rois), message=raw.message, eyelids=dict(lids),
                           turn=raw.turn if isinstance(raw.turn, float) else 0.0)

    def _head_motion(self, xy: np.ndarray, valid: np.ndarray, conf: np.ndarray,
                     face: tuple[float, float, float, float] | None) -> np.ndarray:
        """The head's motion since the last face frame: from the points seen in both, else the box."""
        usable = valid & (conf >= self.config.conf_floor)  # (valid rows are finite: see process)
        common = usable & self._prev_usable  # (_prev_usable holds motion points only)
        m = None
        if np.count_nonzero(common) >= 3:
            m = head_motion(self._prev_obs[common], xy[common], self.config.motion_noise_sigmas)
        if m is not None:
            self.motion_source = "points"
        elif face is not None and self._prev_face is not None:
            m, self.motion_source = box_motion(self._prev_face, face), "box"
        else:
            m, self.motion_source = IDENTITY, "none"
        self._prev_obs = xy  # (read only where _prev_usable)
        self._prev_usable = usable & _MOTION_POINTS
        if face is not None:
            self._prev_face = face
        return m

    def _row_cutoffs(self, raw: TrackResult) -> np.ndarray | None:
        """Per-row One-Euro rest cut-off: the mouth gets ``mouth_min_cutoff``, marker-sourced points
        ``marker_min_cutoff``; in a two-way run (``two_way``) those of the rows with a speed term
        (beta > 0) times ``two_way_cutoff_scale`` (marker-sourced rows: ``two_way_marker_cutoff_scale``);
        None when every row uses ``min_cutoff``."""
        markers = raw.markers
        names = frozenset(m.name for m in markers if getattr(m, "name", None)) if markers else frozenset()
        c = self.config
        mouth, brow, vert = c.mouth_min_cutoff, c.brow_min_cutoff, c.mouth_open_min_cutoff
        scale = float(c.two_way_cutoff_scale) if self.two_way else 1.0
        marker_scale = float(c.two_way_marker_cutoff_scale) if self.two_way else 1.0
        if not names and mouth is None and brow is None and vert is None and scale == 1.0:
            return None
        # (the speed gains decide which rows a two-way run scales)
        key = (names, c.min_cutoff, mouth, vert, brow, c.marker_min_cutoff, scale, marker_scale,
               (c.beta, c.pupil_beta, c.mouth_beta) if scale != 1.0 or marker_scale != 1.0 else None)
        if self._cut_key == key:
            return self._cut  # (the filter only reads it)
        cut = np.full(_N, float(c.min_cutoff))
        if mouth is not None:
            cut[_MOUTH] = float(mouth)
        if vert is not None:
            cut[_MOUTH_VERTICAL] = float(vert)
        if brow is not None:
            cut[_BROWS] = float(brow)
        marker = np.zeros(_N, bool)
        for name in names:
            i = _INDEX.get(name)
            if i is not None:
                cut[i] = float(c.marker_min_cutoff)
                marker[i] = True
        if scale != 1.0 or marker_scale != 1.0:
            # only rows with a speed term: a fast move opens their filter, so a lower rest cut-off
            # removes noise at rest; a row without one (the mouth, mouth_beta 0) is a constant
            # low-pass, and a lower cut-off would attenuate speech-rate motion (docs/tracking.md).
            # Marker rows have their own factor: their noise is far below the detectors'
            fast = _row_beta(c) > 0
            cut[fast & ~marker] *= scale
            cut[fast & marker] *= marker_scale
        self._cut_key, self._cut = key, cut
        return cut

    def _empty(self, raw: TrackResult, state: str, message: str = "", t0: float | None = None) -> TrackResult:
        timings = dict(raw.timings) if isinstance(raw.timings, dict) else {}
        if t0 is not None:
            timings["processing"] = (time.perf_counter() - t0) * 1000.0
        self._pix, self._relative, self.frame, self.features = {}, {}, None, {}
        return TrackResult(t=raw.t if isinstance(raw.t, (int, float)) else 0.0, width=raw.width, height=raw.height,
                           face=None, points={}, channels={name: None for name in CHANNEL_NAMES},
                           markers=list(raw.markers or []), state=state, mode=raw.mode, timings=timings,
                           rois={}, message=message)


def _follow_blink_gaze(held_xy: np.ndarray, obs_xy: list[float], valid: list[bool]) -> None:
    """Both pupils held while the detector still sees both but vouches for neither (a blink): move the
    held pair (``held_xy``, in place) sideways by the mean horizontal offset of the detections from it.

    The eyes move together, so the mean of the two (individually noisy) detections follows a saccade
    made during the blink, which a plain hold lags until the eyes open; their difference (the pupil
    distance, which mouth_wide / mouth_open / roll divide by or measure) and both heights (a closing lid
    pulls the detections onto the lash line: brow raise) stay held.  ``ProcessingConfig.blink_gaze``."""
    xl, xr = obs_xy[2 * _PUPIL_L], obs_xy[2 * _PUPIL_R]
    if valid[_PUPIL_L] or valid[_PUPIL_R] or not (math.isfinite(xl) and math.isfinite(xr)):
        return  # a pupil held for another reason (missing, an implausible jump): the hold stands
    dx = 0.5 * ((xl - held_xy[_PUPIL_L, 0]) + (xr - held_xy[_PUPIL_R, 0]))
    if math.isfinite(dx):
        held_xy[_PUPIL_L, 0] += dx
        held_xy[_PUPIL_R, 0] += dx


def _make_filter(c: ProcessingConfig) -> PointFilter:
    """The point filter bank of config ``c`` (One-Euro: link groups, the pupils' own speed term)."""
    groups = {"features": _FEATURE_GROUPS, "face": np.zeros(_N, dtype=np.int64), "none": None}[c.link_cutoffs]
    return make_filter(c.smoothing, _N, min_cutoff=c.min_cutoff, beta=c.beta, d_cutoff=c.d_cutoff,
                       buffer_size=c.buffer_size, max_gap_s=c.max_gap_s, groups=groups,
                       row_beta=_row_beta(c),
                       row_d_cutoff=np.where(_PUPILS, c.pupil_d_cutoff, c.d_cutoff), conjugate=_PUPILS)


def _row_beta(c: ProcessingConfig) -> np.ndarray:
    """Per-row One-Euro beta: the pupils' own, the mouth's own (when set), else ``beta``."""
    mouth = c.beta if c.mouth_beta is None else c.mouth_beta
    return np.where(_PUPILS, c.pupil_beta, np.where(_MOUTH, mouth, c.beta))


def _row_jump_max(c: ProcessingConfig) -> float | np.ndarray:
    """The fixation's jump threshold (face widths per frame): per row when the mouth corners have their own."""
    if c.mouth_corner_jump_max is None:
        return float(c.jump_max)
    return np.where(_MOUTH_CORNERS, float(c.mouth_corner_jump_max), float(c.jump_max))


def _row_hold_seconds(c: ProcessingConfig) -> np.ndarray | None:
    """Per-row hold limit (s) for the fixation: the mouth's own when set (NaN = the common one)."""
    if c.mouth_hold_seconds is None:
        return None
    return np.where(_MOUTH, float(c.mouth_hold_seconds), np.nan)


def _tune(f: OneEuroFilter, c: ProcessingConfig) -> None:
    """Set a One-Euro bank's speed parameters from ``c`` without touching its state."""
    f.min_cutoff, f.beta, f.d_cutoff = float(c.min_cutoff), float(c.beta), float(c.d_cutoff)
    f.row_beta = _row_beta(c)
    f.row_d_cutoff = np.where(_PUPILS, c.pupil_d_cutoff, c.d_cutoff)


def _check_face(face: object) -> tuple[float, float, float, float] | None:
    """The face box as 4 finite floats with positive size, or None when absent or malformed."""
    if face is None:
        return None
    try:
        x, y, w, h = (float(v) for v in face)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (x, y, w, h)) or w <= 0 or h <= 0:
        return None
    return (x, y, w, h)


def _face_scale(face: tuple[float, float, float, float] | None, xy: np.ndarray, width: int) -> float:
    """Face width in pixels: the box, else pupils * population ratio, else the points' spread."""
    if face is not None:
        return face[2]
    pl, pr = xy[_INDEX["pupil_l"]], xy[_INDEX["pupil_r"]]
    if np.isfinite(pl).all() and np.isfinite(pr).all():
        d = float(np.hypot(*(pl - pr)))
        if d > 1.0:
            return d * FACE_W_PER_IPD
    finite = np.isfinite(xy).all(axis=1)
    if finite.sum() >= 2:
        span = float(np.ptp(xy[finite, 0]))
        if span > 1.0:
            return span * 1.3
    return max(float(width) / 4.0, 1.0)
