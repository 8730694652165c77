"""MarkerTracker: colour-marker detection on the face ROI, named onto the protocol's points."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from server.tracking.frames import black_level
from server.tracking.markers.blobs import Blob, BlobStats, find_blobs
from server.tracking.markers.layout import BROW_L, BROW_R
from server.tracking.markers.naming import FaceFrame, MarkerNamer
from server.tracking.markers.profile import MarkerProfile
from server.tracking.markers.pupil_prior import PupilPrior
from server.tracking.result import WIDESPREAD_TEXT, Marker, PointObs

log = logging.getLogger(__name__)

Box = tuple[float, float, float, float]

#: face frames in a row without any marker before marker mode says so in the log (2 s at 30 fps)
NO_MARKERS_WARN = 60


@dataclass
class MarkerDetection:
    """One frame's marker result.

    - ``markers``: every accepted blob, numbered: named ones first with ``id`` = the point's
      index in the layout (stable over time), then unassigned ones (``name`` None) by x;
    - ``points``: point name -> PointObs for the named markers found this frame (missing = absent);
    - ``state``: "ok" (every layout point found), "partial", or "no_markers" (none named);
    - ``mask`` / ``mask_roi``: the cleaned binary mask of the face ROI and that ROI (x, y, w, h);
    - ``pupils``: the given pupils constrained by the brow markers (:class:`PupilPrior`); the
      given pupils unchanged when the brows are missing; empty when no pupils were given;
    - ``problem``: why a colour gave no markers, when the reason is the profile ("" otherwise):
      a colour covering much of the face (``blobs.MAX_COVER``) is skin, lips or clothing.
    """

    markers: list[Marker] = field(default_factory=list)
    points: dict[str, PointObs] = field(default_factory=dict)
    state: str = "no_markers"
    mask: np.ndarray | None = None
    mask_roi: tuple[int, int, int, int] | None = None
    dropped: dict[str, int] = field(default_factory=dict)
    pupils: dict[str, PointObs] = field(default_factory=dict)
    problem: str = ""


class MarkerTracker:
    """Detects the profile's colour markers inside the face ROI and names them.

    Call :meth:`detect` once per frame with the face box (and the pupils when known: they give
    the eye line, so the naming is roll-aware; without them the roll is taken from the last
    frame's brow markers).  Identity is kept from frame to frame; :meth:`reset` forgets it
    (e.g. after the face was lost or the actor changed).
    """

    def __init__(self, profile: MarkerProfile) -> None:
        self.set_profile(profile)

    def set_profile(self, profile: MarkerProfile) -> None:
        """Switch colours/layout; forgets identities (they belong to the old layout).  A profile
        whose layout cannot be resolved raises ProfileError with the tracker unchanged."""
        layout = profile.resolved_layout()
        self.profile = profile
        self.layout = layout
        self._ids = {n: i for i, n in enumerate(self.layout.points)}
        self._namer = MarkerNamer(self.layout)
        self._last_brows: dict[str, tuple[float, float]] = {}
        self._last_xy: list[tuple[float, float]] = []
        #: last frame's blobs that can be brow stickers, (x, y, diameter) in image pixels: the
        #: pupil detector keeps off them (``PupilDetector.detect_pair``'s ``avoid``)
        self.last_stickers: list[tuple[float, float, float]] = []
        self.pupil_prior = PupilPrior()
        self._last_named: dict[str, tuple[float, float]] = {}
        self._last_box: Box | None = None
        self.follows = 0  # frames where the markers carried the face box (see follow)
        self._prior_ran = False
        self.frames = 0
        self.dropped = {"bad_face_box": 0, "bad_frame": 0, "implausible_pupils": 0}
        #: the colours already logged as matching the face itself (blobs.MAX_COVER)
        self._widespread_told: set[str] = set()
        #: face frames in a row without a named marker (NO_MARKERS_WARN)
        self._no_marker_run = 0

    def reset(self) -> None:
        self._namer.reset()
        self._last_brows = {}
        self._last_xy = []
        self.last_stickers = []
        self._last_named = {}
        self._last_box = None
        self.pupil_prior.reset()

    # ---- per frame ------------------------------------------------------------------------
    def detect(self, frame_bgr: np.ndarray, face_box: Box | None,
               rois: dict[str, tuple[int, int, int, int]] | None = None,
               pupils: dict[str, PointObs] | None = None, constrain: bool = True,
               roll: float = 0.0) -> MarkerDetection:
        """Markers of one frame.  ``rois`` is accepted for the pipeline's convenience and unused:
        markers are searched in the enlarged face box, which contains every marker ROI.
        ``det.pupils`` replaces the given pupils (checked against the brow markers).  With
        ``constrain=False`` the pupil prior is left to the caller (``det.pupils`` = the given
        pupils; ``pupil_prior.update(pupils, det.points)`` is then what ``detect`` would have done).
        ``roll`` (radians, image axes) is the head's roll as the caller knows it (the pipeline's
        upright frame of a tilted head): the pupils' line is checked against it, and without
        usable pupils or brow markers the face frame is turned by it."""
        det = self._detect(frame_bgr, face_box, pupils, constrain, roll)
        if not self._prior_ran:
            det.pupils = dict(pupils or {})
        if face_box is not None:
            self._note_found(det)
        return det

    def _note_found(self, det: MarkerDetection) -> None:
        """A face without any marker for NO_MARKERS_WARN frames in a row is logged once (the live
        server's frames then carry no brow / mouth points, which said nothing of why), and the
        markers' return after it."""
        if det.state == "no_markers":
            self._no_marker_run += 1
            if self._no_marker_run == NO_MARKERS_WARN and not det.problem:
                log.warning("marker mode: no %s markers found on the face for %d frames (stickers off or out of "
                            "light, or a profile that does not match them: sample a sticker's colour)",
                            self.profile.name, NO_MARKERS_WARN)
        else:
            if self._no_marker_run >= NO_MARKERS_WARN:
                log.info("marker mode: markers found again after %d frames without", self._no_marker_run)
            self._no_marker_run = 0

    def _detect(self, frame_bgr: np.ndarray, face_box: Box | None,
                pupils: dict[str, PointObs] | None, constrain: bool = True, roll: float = 0.0) -> MarkerDetection:
        self.frames += 1
        self._prior_ran = False
        if not _is_bgr(frame_bgr):
            self.dropped["bad_frame"] += 1
            return MarkerDetection()
        roi = self._roi(frame_bgr.shape, face_box)
        if roi is None:
            if face_box is not None:
                self.dropped["bad_face_box"] += 1
            self._last_xy = []
            self.last_stickers = []
            self._last_named = {}
            return MarkerDetection()
        x0, y0, w, h = roi
        stats = BlobStats()
        blobs, mask = find_blobs(frame_bgr[y0:y0 + h, x0:x0 + w], (x0, y0), float(face_box[2]),
                                 self.profile, stats, black_level(frame_bgr))
        det = MarkerDetection(mask=mask, mask_roi=roi,
                              dropped={"too_small": stats.too_small, "too_large": stats.too_large,
                                       "bad_shape": stats.bad_shape, "widespread": len(stats.widespread)})
        if stats.widespread:
            for name, share in stats.widespread:
                if name not in self._widespread_told:  # once per colour and profile
                    self._widespread_told.add(name)
                    log.warning("marker colour %r covers %.0f%% of the face: %s, so it gives no markers; sample a "
                                "sticker's colour or choose another profile", name, 100.0 * share, WIDESPREAD_TEXT)
            det.problem = "; ".join(f"colour {name!r} covers {share:.0%} of the face: {WIDESPREAD_TEXT}"
                                    for name, share in stats.widespread)
        self._last_box = tuple(float(v) for v in face_box)  # type: ignore[assignment]
        if not blobs:
            self._last_xy = []
            self.last_stickers = []
            self._last_named = {}
            return det
        frame = self._face_frame(face_box, pupils, roll)
        xy = np.array([(b.x, b.y) for b in blobs], dtype=np.float64)
        uv = frame.to_face(xy)
        assign = self._namer.assign(xy, uv, [b.role for b in blobs], frame)
        self._fill(det, blobs, assign)
        if pupils and constrain:
            det.pupils = self.pupil_prior.update(pupils, det.points)
            self._prior_ran = True
        self._last_brows = {n: (p.x, p.y) for n, p in det.points.items() if n.startswith("brow_")}
        # only the blobs named as brow markers: an unnamed marker-coloured blob at the eye may be
        # the eye itself (a blue iris, a blue light on the face), and keeping the pupil detector off
        # it put the pupils 0.1 IPD off on such a face
        self.last_stickers = [(blobs[j].x, blobs[j].y, blobs[j].diameter) for n, j in assign.items()
                              if n.startswith("brow_")]
        self._last_xy = [(p.x, p.y) for p in det.points.values()]
        self._last_named = {n: (p.x, p.y) for n, p in det.points.items()}
        return det

    def follow(self, frame_bgr: np.ndarray, predicted_box: Box) -> Box | None:
        """The face box carried by the markers' rigid motion since last frame, or None.

        For frames where the face detector misses (fast move, blur) while the markers are still
        in view: the markers are detected around ``predicted_box`` (and last frame's markers),
        named, and a similarity transform (scale, rotation, shift; least squares) is fitted from
        last frame's named markers to this frame's.  It is accepted only for a face-like rigid
        motion: at least ``FOLLOW_MIN_POINTS`` common markers spread over ``FOLLOW_MIN_SPREAD``
        face widths, scale change within ``FOLLOW_MAX_SCALE``, rotation below
        ``FOLLOW_MAX_ROT_DEG``, and an RMS residual (expression change) below ``FOLLOW_MAX_RMS``
        face widths.  Then last frame's face box is moved by it.  Without such markers there is
        no box: a face is never invented from colour alone.
        """
        prev, prev_box = dict(self._last_named), self._last_box
        if prev_box is None or len(prev) < FOLLOW_MIN_POINTS:
            return None
        det = self.detect(frame_bgr, predicted_box)
        common = [n for n in det.points if n in prev]
        if len(common) < FOLLOW_MIN_POINTS:
            return None
        src = np.array([prev[n] for n in common], dtype=np.float64)
        dst = np.array([(det.points[n].x, det.points[n].y) for n in common], dtype=np.float64)
        w = prev_box[2]
        if float(np.ptp(src, axis=0).max()) < FOLLOW_MIN_SPREAD * w:
            return None
        fit = similarity_fit(src, dst)
        if fit is None:
            return None
        scale, rot, rms = fit.scale, fit.rotation, fit.rms
        if (abs(math.log(scale)) > math.log(FOLLOW_MAX_SCALE) or abs(rot) > math.radians(FOLLOW_MAX_ROT_DEG)
                or rms > FOLLOW_MAX_RMS * w):
            return None
        cx, cy = prev_box[0] + prev_box[2] / 2, prev_box[1] + prev_box[3] / 2
        ncx, ncy = fit.apply(np.array([[cx, cy]]))[0]
        nw, nh = prev_box[2] * scale, prev_box[3] * scale
        self.follows += 1
        return (float(ncx - nw / 2), float(ncy - nh / 2), float(nw), float(nh))

    def _roi(self, shape: tuple[int, ...], face_box: Box | None) -> tuple[int, int, int, int] | None:
        if face_box is None:
            return None
        try:
            x, y, w, h = (float(v) for v in face_box)
        except (TypeError, ValueError):
            return None
        if not all(math.isfinite(v) for v in (x, y, w, h)) or w < 8 or h < 8:
            return None
        m = self.profile.roi_margin
        H, W = shape[:2]
        bx0, by0, bx1, by1 = x - m * w, y - m * h, x + w + m * w, y + h + m * h
        if self._last_xy:
            # a face box that lags a fast head must not cut off last frame's markers
            xs, ys = [p[0] for p in self._last_xy], [p[1] for p in self._last_xy]
            pad = 0.15 * w
            bx0, by0 = min(bx0, min(xs) - pad), min(by0, min(ys) - pad)
            bx1, by1 = max(bx1, max(xs) + pad), max(by1, max(ys) + pad)
        x0, y0 = max(0, int(bx0)), max(0, int(by0))
        x1, y1 = min(W, int(math.ceil(bx1))), min(H, int(math.ceil(by1)))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        return x0, y0, x1 - x0, y1 - y0

    def _face_frame(self, face_box: Box, pupils: dict[str, PointObs] | None, roll: float = 0.0) -> FaceFrame:
        if pupils:
            pl, pr = pupils.get("pupil_l"), pupils.get("pupil_r")
            if pl is not None and pr is not None:
                f = FaceFrame.from_pupils_xy((pl.x, pl.y), (pr.x, pr.y))
                if f is not None and _plausible_eyes(f, face_box, roll):
                    return f
                self.dropped["implausible_pupils"] += 1
        brow = self._brow_roll()
        return FaceFrame.from_box(face_box, roll if brow is None else brow)

    def _brow_roll(self) -> float | None:
        """Eye-line roll from last frame's brows: the line between matching left/right points
        (None without such a pair, or beyond 45 degrees)."""
        angles = []
        for ln, rn in zip(BROW_L, BROW_R):
            a, b = self._last_brows.get(ln), self._last_brows.get(rn)
            if a is not None and b is not None and a[0] > b[0]:
                angles.append(math.atan2(a[1] - b[1], a[0] - b[0]))
        if not angles:
            return None
        roll = float(np.median(angles))
        return roll if abs(roll) < math.radians(45) else None

    def _fill(self, det: MarkerDetection, blobs: list[Blob], assign: dict[str, int]) -> None:
        by_blob = {j: n for n, j in assign.items()}
        named = sorted(assign.items(), key=lambda kv: self._ids[kv[0]])
        for n, j in named:
            b = blobs[j]
            det.markers.append(Marker(self._ids[n], b.x, b.y, n))
            det.points[n] = PointObs(b.x, b.y, 1.0, True)
        rest = sorted((j for j in range(len(blobs)) if j not in by_blob), key=lambda j: blobs[j].x)
        nid = len(self.layout.points)
        for k, j in enumerate(rest):
            det.markers.append(Marker(nid + k, blobs[j].x, blobs[j].y, None))
        if not det.points:
            det.state = "no_markers"
        elif len(det.points) == len(self.layout.points):
            det.state = "ok"
        else:
            det.state = "partial"


#: follow(): a face-like rigid motion of the named markers from one frame to the next
FOLLOW_MIN_POINTS = 3       # a similarity has 4 dof: 3 points leave a residual to check
FOLLOW_MIN_SPREAD = 0.25    # face widths: brows-to-mouth is ~0.5, one brow alone ~0.25
FOLLOW_MAX_SCALE = 1.2      # per frame; a head does not approach the camera by 20 % in 1/25 s
FOLLOW_MAX_ROT_DEG = 15.0   # per frame
FOLLOW_MAX_RMS = 0.03       # face widths (~0.08 IPD): expression change within one frame


@dataclass(frozen=True)
class Similarity:
    """x' = scale * R(rotation) x + shift, with the fit's RMS residual (px)."""

    scale: float
    rotation: float
    shift: tuple[float, float]
    rms: float

    def apply(self, pts: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        r = self.scale * np.array([[c, -s], [s, c]])
        return pts @ r.T + np.asarray(self.shift)


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> Similarity | None:
    """Least-squares similarity src -> dst (Umeyama 1991), or None for degenerate input."""
    if len(src) < 2 or src.shape != dst.shape:
        return None
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    var = float((a * a).sum())
    if var < 1e-9:
        return None
    # complex-number form of the 2-D Procrustes problem: dst ~ z * src
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    z = complex((np.conj(za) * zb).sum()) / var
    scale, rot = abs(z), math.atan2(z.imag, z.real)
    if scale < 1e-9:
        return None
    fit = Similarity(scale, rot, (0.0, 0.0), 0.0)
    shift = md - fit.apply(ms[None, :])[0]
    fit = Similarity(scale, rot, (float(shift[0]), float(shift[1])), 0.0)
    rms = float(np.sqrt(np.mean(np.sum((fit.apply(src) - dst) ** 2, axis=1))))
    return Similarity(scale, rot, fit.shift, rms)


def _plausible_eyes(f: FaceFrame, box: Box, roll: float = 0.0) -> bool:
    """Pupils that can be this face's: IPD 0.22-0.6 of the box width, their line within 40
    degrees of the head's known ``roll``, the eye-line centre near the box's expected eye
    position (turned by ``roll`` about the box centre).  A pupil detector's miss (a brow or a
    glasses rim taken for a pupil) must not rotate or shift the face frame."""
    box_frame = FaceFrame.from_box(box, roll)
    d_roll = math.remainder(f.roll - roll, 2.0 * math.pi)
    return (0.22 * box[2] <= f.ipd <= 0.6 * box[2] and abs(d_roll) < math.radians(40)
            and abs(f.ox - box_frame.ox) < 0.2 * box[2] and abs(f.oy - box_frame.oy) < 0.2 * box[3])


def _is_bgr(frame: object) -> bool:
    return (isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[2] == 3
            and frame.dtype == np.uint8 and frame.shape[0] >= 8 and frame.shape[1] >= 8)
