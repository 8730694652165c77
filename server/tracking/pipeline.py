"""The tracking core: one BGR frame + its timestamp in, one :class:`TrackResult` out.

    tracker = Tracker(TrackerConfig(mode="markerless"))
    result = tracker.process(frame_bgr, t)      # t = the frame's real timestamp in seconds

Stages: face (Haar, tracked) -> ROIs (eq. 1-7) -> pupils (CDF) -> eyelids -> brows + mouth (marker-less
detectors, or the colour-marker tracker in mode "markers") -> post-processing (smoothing,
fixation, channels; :mod:`server.tracking.processing`).  Bad frames never raise: they give
a "face_lost" result whose ``message`` says why.
"""

from __future__ import annotations

import logging
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from .brows import BrowDetector
from .config import TrackerConfig
from .eyes import EyeCornerModel
from .face import FaceTracker
from .frames import black_level, frame_problem
from .jit import warm_up
from .lids import EyelidDetector
from .mouth import MouthDetector
from .yaw import YawParallax
from .pupils import PupilDetector
from .result import HELD_MESSAGE, PointObs, TrackResult
from .rois import select_rois
from .upright import RollTracker, Turn, UprightCanvas, face_centre

log = logging.getLogger(__name__)
#: frame size changes logged at INFO; the rest at DEBUG (a folder of mixed-size images changes every frame)
SIZE_CHANGE_LOGS = 3
#: the reported eye corners' box: the stabilised box moved by the part of this frame's Haar box
#: offset beyond this share of the width (about two sigmas of the Haar jitter, 1.1-1.4 % W; one,
#: 0.015, let the jitter into still heads' gaze in marker mode): see :func:`lag_corrected`
CORNER_LAG_BAND = 0.025
#: the eyelid patches' eye centres low-pass time constant (s): the reported corners' 4 s (gaze's
#: frame, ``EyeCornerModel.tau_s``) let a look aside shift the patch off the eye for longer (the
#: synthetic actor's open eyes read up to 0.27 closed in marker mode instead of 0.16), so the
#: patches keep the 2 s the corners had until the twenty-seventh session
LID_CORNER_TAU_S = 2.0
_EYE_CORNERS = ("eye_l_inner", "eye_l_outer", "eye_r_inner", "eye_r_outer")


def _shifted(points: dict[str, PointObs], shift: tuple[float, float]) -> dict[str, PointObs]:
    dx, dy = shift
    if dx == 0.0 and dy == 0.0:
        return points
    return {n: PointObs(p.x + dx, p.y + dy, p.conf, p.valid) for n, p in points.items()}


def lag_corrected(box: tuple[float, float, float, float], raw: tuple[float, float, float, float] | None,
                  band: float, turn: Turn | None = None) -> tuple[float, float, float, float]:
    """``box`` (the stabilised face box) moved, per axis, by the part of the Haar box ``raw``'s
    centre offset from it beyond ``band`` x its width (in the upright frame of ``turn``).

    The stabiliser smooths the Haar box and lags a moving head by up to ``max_lag`` (0.03 W);
    the eye corners hang on the box, the pupils do not, so that lag read as gaze (a head swaying
    0.12 of the frame's width at 1.5 Hz: r gaze 0.787 -> 0.642).  The Haar box itself does not
    lag but jitters by about 1.2 % W, which the corners must not carry: the offset within the
    band is left to the stabiliser.  Used for the reported eye corners only (the corner model,
    the eyelids and the brows keep ``box``: moving them too cost the live r brow)."""
    if raw is None:
        return box
    x, y, w, h = box
    # (centres in pixel-centre coordinates, the turns' convention: face_centre)
    cx, cy = raw[0] + 0.5 * raw[2] - 0.5, raw[1] + 0.5 * raw[3] - 0.5
    if turn is not None:
        cx, cy = turn.to_upright(cx, cy)
    dx, dy = cx - (x + 0.5 * w - 0.5), cy - (y + 0.5 * h - 0.5)
    b = band * w
    dx = math.copysign(max(0.0, abs(dx) - b), dx)
    dy = math.copysign(max(0.0, abs(dy) - b), dy)
    return box if dx == 0.0 and dy == 0.0 else (x + dx, y + dy, w, h)


def _post_processor(config: TrackerConfig) -> Any | None:
    """The colleague-owned post-processor, when it is in the tree (else None: raw results)."""
    if not config.postprocess:
        return None
    try:
        from .processing import PostProcessor, ProcessingConfig
    except ImportError:  # pragma: no cover - only before server/tracking/processing exists
        log.warning("server.tracking.processing not available: channels stay empty")
        return None
    return PostProcessor(ProcessingConfig(**config.processing))


def _line_angle(a: PointObs | None, b: PointObs | None) -> float | None:
    """The angle (radians, image axes) of the line b -> a, None without both or when a is not
    to the right of b."""
    if a is None or b is None or a.x - b.x <= 1.0:
        return None
    return math.atan2(a.y - b.y, a.x - b.x)


class _MarkerSeam:
    """Small seam to the colour-marker tracker (``server.tracking.markers``)."""

    def __init__(self, spec: Any) -> None:
        """``spec``: a profile name or file (``load_profile``), or a ready MarkerProfile."""
        from .markers import MarkerTracker, load_profile

        self.tracker = MarkerTracker(load_profile(spec) if isinstance(spec, str) else spec)

    def set_profile(self, profile: Any) -> None:
        self.tracker.set_profile(profile)

    def detect(self, frame: np.ndarray, face: tuple[float, float, float, float],
               rois: dict[str, tuple[int, int, int, int]], pupils: dict[str, PointObs],
               constrain: bool = True, roll: float = 0.0) -> Any:
        return self.tracker.detect(frame, face, rois, pupils, constrain, roll)

    def reset(self) -> None:
        self.tracker.reset()

    def stickers(self, turn: Turn | None) -> list[tuple[float, float, float]]:
        """Last frame's brow-sticker discs ``(x, y, radius)`` for the pupil detector to keep off
        (a sticker's diameter as the radius: a pupil is never that near a brow sticker), in the
        detection frame (``turn``: a tilted head's upright frame)."""
        if turn is None:
            return list(self.tracker.last_stickers)
        return [(*turn.to_upright(x, y), d) for x, y, d in self.tracker.last_stickers]

    def face_support(self, frame: np.ndarray) -> Any:
        """For FaceTracker.update: the markers' rigid motion carries the box over Haar misses."""
        return lambda predicted: self.tracker.follow(frame, predicted)


@dataclass(slots=True)
class FrameDetection:
    """What :meth:`Tracker.detect` measured on one frame's pixels; :meth:`Tracker.finish` makes the
    result of it (marker mode's pupil prior, the eye corners, post-processing: no pixels)."""

    t: float
    width: int
    height: int
    #: why there is no face (a bad frame's problem, "no face"), else None
    lost: str | None = None
    box: tuple[float, float, float, float] | None = None
    rois: dict[str, Any] = field(default_factory=dict)
    #: the detectors' points (marker mode: without the pupils, which the prior checks first)
    points: dict[str, PointObs] = field(default_factory=dict)
    #: marker mode: the pupil detector's pupils and the markers' detection
    pupils: dict[str, PointObs] = field(default_factory=dict)
    markers: Any | None = None
    #: the eyelid aperture per eye (``"l"`` / ``"r"``)
    eyelids: dict[str, float] = field(default_factory=dict)
    #: the upright frame's turn for a tilted head (radians; 0 = the image itself)
    turn: float = 0.0
    #: nothing observed the face this frame: its last box is held and nothing was measured
    held: bool = False
    #: the reported eye corners' shift without the box's lag (lag_corrected): in the detection
    #: frame marker-less (upright for a tilted head), on the image in marker mode
    corner_shift: tuple[float, float] = (0.0, 0.0)
    timings: dict[str, float] = field(default_factory=dict)


def _timestamp(t: object) -> float | None:
    """``t`` as seconds: any real number (numpy scalars too), finite; else None."""
    if isinstance(t, bool) or not isinstance(t, numbers.Real):
        return None
    v = float(t)
    return v if math.isfinite(v) else None


class Tracker:
    """Camera-free tracking core (see module docstring).  One instance per video stream."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        warm_up()  # the compiled kernels (once per process: loaded from numba's cache, or compiled)
        self.face = FaceTracker(self.config.face)
        self.pupils = PupilDetector(self.config.pupils)
        self.corners = EyeCornerModel()
        self.lids = EyelidDetector()
        #: the eyelid patches' own corner model (see detect): a patch sits on the eye where it is
        #: now, so its centre follows the mean gaze faster than the reported corners' (gaze's frame)
        self._lid_corners = EyeCornerModel(tau_s=LID_CORNER_TAU_S)
        self.brows = BrowDetector(self.config.brows)
        self.mouth = MouthDetector(self.config.mouth)
        #: the mouth's midline points moved by the head's turn, read from the brows (``yaw.py``)
        self.yaw = YawParallax()
        self.post = _post_processor(self.config)
        #: the head's roll, and the upright frame the detectors use for a tilted head (upright.py)
        self.roll = RollTracker()
        self._canvas = UprightCanvas()
        self._turned = 0.0  # the roll the last detection frame was turned by
        self._markers: _MarkerSeam | None = None
        self.frames = 0
        #: frames not measured, by cause ("held_box": the face was not observed and its last box was
        #: held, so the detectors did not run; the result keeps the box, without points)
        self.dropped: dict[str, int] = {"bad_frames": 0, "no_face": 0, "bad_timestamps": 0, "held_box": 0}
        #: the last good timestamp and frame size (a new size resets the tracking state)
        self._last_t = 0.0
        self._size: tuple[int, int] | None = None
        #: frame size changes seen (each resets the tracking state; the first SIZE_CHANGE_LOGS are logged at INFO)
        self._size_changes = 0
        if self.config.mode == "markers":
            self._markers = _MarkerSeam(self.config.markers)

    # -- control -----------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self.config.mode

    def set_mode(self, mode: str, markers: str | None = None) -> None:
        """Switch between "markerless" and "markers" (optionally with a new marker profile)."""
        if mode not in ("markerless", "markers"):
            raise ValueError(f"unknown tracking mode {mode!r} (markerless|markers)")
        if mode == "markers" and (self._markers is None or markers is not None):
            # the new profile first: a bad name raises with the old configuration untouched
            self._markers = _MarkerSeam(self.config.markers if markers is None else markers)
        if markers is not None:
            self.config.markers = markers
        self.config.mode = mode  # type: ignore[assignment]
        if self.post is not None:
            self.post.reset()

    def set_marker_profile(self, profile: Any) -> None:
        """Use a MarkerProfile (e.g. from ``profile_from_sample``; a preset name or profile file is
        loaded first); switches to markers.  ValueError (ProfileError) for anything else, with the
        tracker as it was."""
        from .markers import MarkerProfile, load_profile

        if isinstance(profile, str):
            profile = load_profile(profile)
        if not isinstance(profile, MarkerProfile):
            raise ValueError(f"set_marker_profile needs a MarkerProfile, a preset name or a profile file, "
                             f"not {type(profile).__name__}")
        profile.resolved_layout()  # (ProfileError for a layout that cannot be used, before anything changes)
        if self._markers is None:
            # the new profile itself, not the configured one first (that may be what is being fixed)
            self._markers = _MarkerSeam(profile)
        else:
            self._markers.set_profile(profile)
        self.config.mode = "markers"

    def set_option(self, name: str, value: object) -> object:
        """Change one post-processing option live (``smoothing``, ``min_cutoff``, ``beta``, ...).

        Validated by :class:`ProcessingConfig`; an unknown name or a bad value raises ValueError
        with the list of valid options.  Returns the value as applied.
        """
        if self.post is None:
            raise ValueError("options need the post-processor (postprocess=True)")
        self.post.set_option(name, value)
        return getattr(self.post.config, name)

    def set_marker_prior(self, prior: Any) -> None:
        """Use ``prior`` (a ``PupilPrior``, e.g. one primed on the start of the same input by
        :func:`server.tracking.offline.prime_marker_prior`); switches to marker mode."""
        if self._markers is None:
            self._markers = _MarkerSeam(self.config.markers)
        self._markers.tracker.pupil_prior = prior
        self.config.mode = "markers"

    def calibrate_neutral(self, frames: int = 15) -> None:
        """The next ``frames`` face frames define the neutral face (channels 0 there)."""
        if self.post is None:
            raise RuntimeError("neutral calibration needs the post-processor (postprocess=True)")
        self.post.calibrate_neutral(frames)

    @property
    def calibration(self) -> dict | None:
        """The last neutral calibration's progress (``PostProcessor.calibration``), None when none."""
        return None if self.post is None else self.post.calibration

    def reset(self) -> None:
        """Forget the tracked face and all temporal state (e.g. on a new source; :meth:`detect`
        calls it when the frame size changes).  The actor's neutral, and a calibration in progress,
        are kept: they belong to the actor, not to the frames."""
        self.face.reset()
        self.pupils.reset()
        self.roll.reset()
        self._turned = 0.0
        self.corners.reset()
        self._lid_corners.reset()
        self.mouth.reset()
        self.yaw.reset()
        if hasattr(self.brows, "reset"):
            self.brows.reset()
        if self._markers is not None:
            self._markers.reset()
        if self.post is not None:
            self.post.reset()

    # -- per frame ---------------------------------------------------------------------------
    def process(self, frame: np.ndarray, t: float) -> TrackResult:
        """Track one BGR frame taken at time ``t`` (seconds)."""
        return self.finish(self.detect(frame, t))

    def detect(self, frame: np.ndarray, t: float) -> FrameDetection:
        """The per-pixel half of :meth:`process`: face, ROIs, pupils, then brows + mouth or the
        markers.  Its state never depends on :meth:`finish`'s, so detections can be finished later
        (offline tracking primes the marker pupil prior on them first, ``server.tracking.offline``)."""
        self.frames += 1
        ts = _timestamp(t)
        problem = frame_problem(frame, self.config.min_frame_px)
        if problem is not None:
            self.dropped["bad_frames"] += 1
            shape = getattr(frame, "shape", (0, 0))
            h, w = (int(shape[0]), int(shape[1])) if len(shape) in (2, 3) else (0, 0)
            return FrameDetection(self._last_t if ts is None else ts, w, h, lost=problem)
        h, w = frame.shape[:2]
        if ts is None:
            # nothing is measured on a frame without a usable time (a NaN would poison every
            # filter and the face tracker's motion model for good): face lost, counted
            self.dropped["bad_timestamps"] += 1
            return FrameDetection(self._last_t, w, h, lost=f"bad timestamp {t!r:.40} (a finite number of "
                                                            f"seconds is needed)")
        t = self._last_t = ts
        if self._size != (w, h):
            if self._size is not None:
                # another camera mode or source: boxes, ROIs and motion of the old size mean nothing
                # a folder of mixed-size images changes size on every frame: tell the first few
                self._size_changes += 1
                level = logging.INFO if self._size_changes <= SIZE_CHANGE_LOGS else logging.DEBUG
                log.log(level, "frame size changed from %dx%d to %dx%d: tracking state reset%s", *self._size, w, h,
                        " (further size changes are logged at DEBUG)" if self._size_changes == SIZE_CHANGE_LOGS else "")
                self.reset()
            self._size = (w, h)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        markers_on = self.config.mode == "markers" and self._markers is not None
        support = self._markers.face_support(frame) if markers_on else None
        # a tilted head: Haar searches turned by its roll, the detectors run on the face region
        # turned upright (upright.py); marker mode turns only the pupils and eyelids (its markers
        # are found and named on the image, from their own geometry)
        ask = self.roll.detect_roll
        obs = self.face.update(gray, t, support, roll=ask)
        t1 = time.perf_counter()
        timings["face"] = (t1 - t0) * 1000.0
        if obs is None:
            self.roll.lost(t)
            self.dropped["no_face"] += 1
            return FrameDetection(t, w, h, lost="no face", timings=timings)
        box = obs.box
        if self.face.search_roll != ask:  # found by a search at another angle
            self.roll.found_at(self.face.search_roll, t)
        turn: Turn | None = None
        image = frame
        if self.roll.detect_roll:
            turn = Turn.about(box, self.roll.detect_roll)
            if not obs.held:  # (a held frame measures nothing: no upright canvas for it)
                frame, gray = self._canvas.warp(frame, box, turn)
        r = turn.roll if turn is not None else 0.0
        if r != self._turned:
            # the detection frame turned since the last frame: the detectors' position priors
            # turn with it (about this frame's face centre, where the turn is made)
            delta = r - self._turned
            centre = face_centre(box)
            self.pupils.turn(delta)
            self.brows.turn(delta, centre)
            self.mouth.turn(delta, centre)
            self._turned = r
        rois = select_rois(box, w, h)
        d = FrameDetection(t, w, h, box=box, rois=rois, timings=timings, turn=r)
        if obs.held:
            # nothing observed the face this frame (Haar, the appearance match, the shift and the
            # markers all missed) and the box is the last one: a face that moved on (a fast turn
            # or a head whip) is no longer in it, and the detectors would measure whatever is
            # there.  No points are measured; the post-processor holds the channels, marked not
            # valid (fixation), until the face is seen again or lost after hold_s.
            self.dropped["held_box"] += 1
            d.held = True
        else:
            # (marker mode places its corners on the image, in finish_raw; marker-less in the
            # detection frame, upright for a tilted head)
            cb = lag_corrected(box, obs.raw, CORNER_LAG_BAND, None if markers_on else turn)
            d.corner_shift = (cb[0] - box[0], cb[1] - box[1])
            self._detect_features(d, frame, gray, box, rois, t, markers_on, image, turn)
            # the roll from this frame: the accepted pupil pair's line and the mouth corners' (the
            # markers' in marker mode, on the image), both in image axes
            pair = self.pupils.pair_roll
            mouth_pts = d.markers.points if markers_on and d.markers is not None else d.points
            mouth = _line_angle(mouth_pts.get("mouth_l"), mouth_pts.get("mouth_r"))
            self.roll.update(None if pair is None else pair + r,
                             None if mouth is None else mouth + (0.0 if markers_on else r), t)
        if turn is not None:
            # the ROIs are the upright frame's in both modes (the markers do not use them)
            d.rois = {k: turn.rect_to_image(v) for k, v in d.rois.items()}
            if not markers_on:  # (marker mode's pupils were turned back before the markers)
                d.points = {k: turn.point_to_image(p) for k, p in d.points.items()}
        return d

    def _detect_features(self, d: FrameDetection, frame: np.ndarray, gray: np.ndarray,
                         box: tuple[float, float, float, float], rois: dict[str, Any], t: float,
                         markers_on: bool, image: np.ndarray, turn: Turn | None) -> None:
        """Pupils, eyelids, then brows + mouth or the markers, into ``d`` (``frame`` / ``gray``:
        the image, or the upright frame of a tilted head, ``turn``; ``image``: the image, where
        the markers are found; marker mode's pupils are turned back before they are)."""
        timings = d.timings
        t1 = time.perf_counter()
        # both eyes at once: the two-eye check (IPD, pupil line) rejects a wild single eye
        pupils = d.pupils if markers_on else d.points
        avoid = self._markers.stickers(turn) if markers_on else None
        hint = self.roll.hint(0.0 if turn is None else turn.roll, t)
        for side, eye in self.pupils.detect_pair(gray, rois, box, avoid, hint).items():
            if eye.pupil is not None:
                # marker mode: the prior checks the pupils against the brow markers (holding the
                # eyes the detector does not vouch for cost its brow and mouth_wide)
                pupils[f"pupil_{side}"] = PointObs(eye.pupil[0], eye.pupil[1], eye.conf, eye.valid or markers_on)
        if not markers_on:
            # eye corners: head-fixed (long-term eye centre in the face frame), never the pupil's;
            # the brow detector reads them (marker mode: in finish, from the checked pupils)
            d.points.update(self.corners.update(box, d.points, t))
        t2 = time.perf_counter()
        timings["pupils"] = (t2 - t1) * 1000.0
        # the eyelids around head-fixed eye corners of their own (LID_CORNER_TAU_S), fed with the
        # detector's pupils (marker mode: the output's corners wait for the pupil prior, in finish)
        d.eyelids = self.lids.measure(frame, self._lid_corners.update(box, d.pupils if markers_on else d.points, t))
        t_lids = time.perf_counter()
        timings["lids"] = (t_lids - t2) * 1000.0
        t2 = t_lids
        if markers_on:
            if turn is not None:
                d.pupils = {k: turn.point_to_image(p) for k, p in d.pupils.items()}
            d.markers = self._markers.detect(image, box, rois, d.pupils, constrain=False,
                                             roll=0.0 if turn is None else turn.roll)
            timings["markers"] = (time.perf_counter() - t2) * 1000.0
        else:
            for name, p in self.brows.detect(gray, rois, d.points, box).items():
                d.points[name] = p
            t3 = time.perf_counter()
            timings["brows"] = (t3 - t2) * 1000.0
            rois.update(self.brows.last_rois)
            black = None if turn is None else black_level(image)  # (the canvas is not the whole image)
            for name, p in self.mouth.detect(frame, rois["mouth"], box, black).items():
                d.points[name] = p
            if self.config.mouth.yaw_parallax:
                self.yaw.apply(d.points, t)
            timings["mouth"] = (time.perf_counter() - t3) * 1000.0
            # the reported eye corners (gaze's frame) without the box's lag; the brows, lids and
            # the corner model itself keep the stabilised box's (lag_corrected)
            d.points.update(_shifted({n: d.points[n] for n in _EYE_CORNERS if n in d.points}, d.corner_shift))

    def finish(self, d: FrameDetection) -> TrackResult:
        """The result of a :meth:`detect`: marker mode's pupils checked against the brow markers,
        the eye corners, post-processing.  Call it once per detection, in the detections' order."""
        return self.post_process(self.finish_raw(d))

    def finish_raw(self, d: FrameDetection) -> TrackResult:
        """:meth:`finish` without the post-processing: the raw result (marker mode's pupils
        checked, the eye corners; a face-lost result for a detection without a face), for a
        post-processing that runs elsewhere (``server.tracking.offline``, ``.lookahead``)."""
        if d.lost is not None:
            return TrackResult(t=d.t, width=d.width, height=d.height, state="face_lost", mode=self.config.mode,
                               timings=d.timings, message=d.lost)
        points = d.points
        message = HELD_MESSAGE if d.held else ""
        markers = []
        mask: np.ndarray | None = None
        mask_roi: tuple[int, int, int, int] | None = None
        det = d.markers
        if det is not None:
            t0 = time.perf_counter()
            prior = self._markers.tracker.pupil_prior if self._markers is not None else None
            # the pupils checked against the brow markers' frame
            points.update(prior.update(d.pupils, det.points) if d.pupils and prior is not None else d.pupils)
            # the corners' eye centres from the pupils the prior checked (their separation is the
            # brow markers' then; the detector's would put the corners wider or narrower)
            points.update(_shifted(self.corners.update(d.box, points, d.t), d.corner_shift))
            points.update(det.points)
            markers = list(det.markers)
            mask, mask_roi = det.mask, det.mask_roi
            message = det.state if not det.problem else f"{det.state}: {det.problem}"
            d.timings["markers"] = d.timings.get("markers", 0.0) + (time.perf_counter() - t0) * 1000.0
        raw = TrackResult(t=d.t, width=d.width, height=d.height, face=d.box, points=points, markers=markers,
                          state="tracking", mode=self.config.mode, timings=d.timings, rois=d.rois,
                          message=message, eyelids=d.eyelids, turn=d.turn)
        if mask is not None:
            raw.mask, raw.mask_roi = mask, mask_roi
        return raw

    def post_process(self, raw: TrackResult) -> TrackResult:
        """``raw`` (from :meth:`finish_raw`) through this tracker's post-processor; ``raw`` itself
        without one, or when post-processing fails (logged: a processing bug must not stop tracking)."""
        if self.post is None:
            return raw
        try:
            out = self.post.process(raw)
        except Exception:  # noqa: BLE001 - never let post-processing kill a frame
            log.exception("post-processing failed on a %s frame; returning the raw result", raw.state)
            return raw
        if raw.mask is not None:  # the post-processor builds a new result: carry the marker mask over
            out.mask, out.mask_roi = raw.mask, raw.mask_roi
        return out
