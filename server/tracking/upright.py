"""The detectors' upright frame for a tilted head.

The paper's ROIs (equations 1-7) and every detector assume an upright face: the eye ROIs are
axis-aligned bands, the brow detector looks for a horizontal band, the mouth's corners are its
leftmost and rightmost lip pixels.  Beyond about 12 deg of roll the eyes leave their ROIs' sweet
spot and the frontal Haar cascade starts to miss the face (about 15-20 deg).  So when the head is
tilted (its pupil line, :class:`RollTracker`), the face region of the frame is turned about the
face box's centre until the head is upright (one ``warpAffine`` of a region about 1.2 x 1.45 face
widths, written into a reused full-frame canvas so that the coordinates stay the image's), the
detectors run on that, and their points are turned back.  A point of the face and its image
move alike (the turn is about the face's own centre, which moves with the head), so the
detectors' temporal priors carry over from frame to frame as they do on the image itself.

Only the pixels within :data:`REGION` of the face box are written; the detectors never read
outside it (their ROIs, search windows and refinement patches lie within it: the mouth's widest
follow window reaches 0.92 box widths across and 1.02 down, a brow ROI 0.6 IPD beside and above
its pupil; the mouth's black level, a whole-frame statistic, is measured on the image).  A face
whose roll stays under :data:`ROLL_ON` never uses the canvas: its results are bit for bit those
of the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .result import PointObs

Box = tuple[float, float, float, float]
Rect = tuple[int, int, int, int]

#: the upright frame is used from this roll on (radians) and dropped below ROLL_OFF (hysteresis:
#: it does not switch on and off around one angle); the dev clips' heads stay within +-10.4 deg
ROLL_ON = math.radians(12.0)
ROLL_OFF = math.radians(7.0)
#: ... and only when the mouth corners' line leans the same way by at least this much
MOUTH_ON = math.radians(9.0)
#: the region written, in face-box widths from the box's top-left corner: x0, y0, x1, y1 (the
#: tilt rows' outputs are byte for byte those of -0.3, -0.25, 1.3, 1.45, and of -0.05, -0.05,
#: 1.05, 1.3; this one keeps a margin for faces whose features sit wider in the box)
REGION = (-0.1, -0.1, 1.1, 1.35)
#: the roll estimate follows each accepted pupil pair by this fraction (one wild pair moves it
#: by half its error; the pair check already rejects pupil lines far from the last one)
ROLL_GAIN = 0.5
#: a face gone this long (seconds) takes its roll with it: the next one is searched upright first
FORGET_S = 1.0
#: the mouth corners' line as a second opinion on the pupil line (``RollTracker.hint``): its
#: scatter about the head's roll (degrees; the dev clips' corners' line against the reference
#: pupil line: sd 1.4-3.2 deg, after the clip's own constant offset), the time constant of that
#: learnt offset (seconds), and the accepted pairs it needs first.  0 = no hint.
MOUTH_HINT_SIGMA_DEG = 6.0
MOUTH_OFFSET_TAU_S = 2.0
MOUTH_OFFSET_MIN = 10
#: a mouth line older than this (seconds: a few frames) gives no hint (a hand over the mouth
#: while the head rolls would leave a stale line)
MOUTH_HINT_MAX_AGE_S = 0.2


def wrap_angle(a: float) -> float:
    """``a`` (radians) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def face_centre(box: Box) -> tuple[float, float]:
    """The face box's centre in pixel-centre coordinates: the point every turn is made about."""
    return (box[0] + 0.5 * box[2] - 0.5, box[1] + 0.5 * box[3] - 0.5)


def turn_point(x: float, y: float, angle: float, centre: tuple[float, float]) -> tuple[float, float]:
    """Where the point (x, y) is once the image is turned by ``angle`` radians (counter-clockwise
    on screen, as :class:`Turn`) about ``centre``: for a detector's position prior when the
    detection frame turns between frames."""
    ca, sa = math.cos(angle), math.sin(angle)
    dx, dy = x - centre[0], y - centre[1]
    return (centre[0] + ca * dx + sa * dy, centre[1] - sa * dx + ca * dy)


class RollTracker:
    """The head's roll in the image (radians: the pupil line's angle, image axes, + = the actor's
    left pupil lower) from the pupil pairs the pupil detector accepts, and whether the detectors
    should run in the upright frame (hysteresis between :data:`ROLL_OFF` and :data:`ROLL_ON`)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.roll = 0.0
        self.upright = False
        self.mouth: float | None = None  # the mouth corners' line (radians, image axes)
        self._seen: float | None = None
        self._mouth_t: float | None = None  # when the mouth line was last seen
        # the pupil line's angle minus the mouth corners' (radians; a face's own, learnt), the
        # accepted pairs it was learnt from, and when it was last updated
        self._offset = 0.0
        self._offset_n = 0
        self._offset_t: float | None = None

    def hint(self, turned: float, t: float) -> tuple[float, float] | None:
        """The pupil line's angle that the mouth corners' line predicts, in the detection frame
        (turned by ``turned`` radians) at time ``t``, and its sigma (radians); None before the
        offset between the two lines is learnt, without a mouth line in the last
        MOUTH_HINT_MAX_AGE_S, or with the hint off.  The pupil detector's two-eye check combines
        it with its own reference (the last accepted pair's line), which alone lets a pupil that
        slides onto a shadowed lid over several frames turn the line with it (lp_d3 frames
        257-270: the pupil line at -14 deg, the mouth's and the head's at -5)."""
        if (MOUTH_HINT_SIGMA_DEG <= 0 or self.mouth is None or self._offset_n < MOUTH_OFFSET_MIN
                or self._mouth_t is None or t - self._mouth_t > MOUTH_HINT_MAX_AGE_S):
            return None
        return (wrap_angle(self.mouth + self._offset - turned), math.radians(MOUTH_HINT_SIGMA_DEG))

    @property
    def detect_roll(self) -> float:
        """The roll the detectors' frame is turned by (0: the image itself).  (Holding the turn
        until the estimate moved by 4 deg instead: the 8 rotated rows' mean r roll 0.848 -> 0.807,
        NME pupils 0.035 -> 0.038.)"""
        return self.roll if self.upright else 0.0

    def found_at(self, roll: float, t: float) -> None:
        """The face tracker found the face searching at ``roll`` (a whole-range search at another
        angle than asked: that angle is the estimate now)."""
        self.roll = roll
        self.upright = abs(roll) >= ROLL_ON
        self._seen = t

    def lost(self, t: float) -> None:
        if self._seen is not None and t - self._seen > FORGET_S:
            self.reset()

    def update(self, pupil_line: float | None, mouth_line: float | None, t: float) -> None:
        """After a frame: the accepted pupil pair's line (None: no pair accepted) and the mouth
        corners' line (None: not both corners), radians in image axes.

        The roll follows the pupil line.  The upright frame is entered only when the mouth
        corners' line leans the same way by at least :data:`MOUTH_ON`: a wrong pupil on a
        shadowed eye (lp_d3 frames 257-270: the pupil line at -14 deg, the mouth's and the head's
        at -5) does not turn the detectors' frame, a tilted head tilts both.  (The brows are
        found from the pupils, so their line is no second opinion.)  Once entered, the pupils
        alone steer it (the mouth's line is the less reliable one: lp_d12's pale, open mouth)."""
        self._seen = t
        if mouth_line is not None:
            self.mouth = mouth_line if self.mouth is None else self.mouth + ROLL_GAIN * wrap_angle(mouth_line - self.mouth)
            self._mouth_t = t
        if pupil_line is None:
            return
        if mouth_line is not None:
            self._learn_offset(wrap_angle(pupil_line - mouth_line), t)
        self.roll += ROLL_GAIN * wrap_angle(pupil_line - self.roll)
        if self.upright and abs(self.roll) < ROLL_OFF:
            self.upright = False
        elif (not self.upright and abs(self.roll) >= ROLL_ON and self.mouth is not None
              and self.mouth * self.roll > 0 and abs(self.mouth) >= MOUTH_ON):
            self.upright = True

    def _learn_offset(self, diff: float, t: float) -> None:
        """The pupil line minus the mouth corners' line of an accepted pair: a running mean
        (time constant MOUTH_OFFSET_TAU_S; the first MOUTH_OFFSET_MIN a plain mean), which
        skips a difference beyond 3 sigma of the hint once it is learnt (a lopsided smile, a
        wrong corner)."""
        if self._offset_n >= MOUTH_OFFSET_MIN:
            if abs(wrap_angle(diff - self._offset)) > 3.0 * math.radians(MOUTH_HINT_SIGMA_DEG):
                return
            dt = 0.0 if self._offset_t is None else max(0.0, t - self._offset_t)
            a = 1.0 - math.exp(-dt / MOUTH_OFFSET_TAU_S) if dt > 0 else 1.0 / (self._offset_n + 1)
        else:
            a = 1.0 / (self._offset_n + 1)
        self._offset += a * wrap_angle(diff - self._offset)
        self._offset_n += 1
        self._offset_t = t


@dataclass(slots=True)
class Turn:
    """Image <-> upright frame for one frame: a turn by ``roll`` about the face centre."""

    roll: float
    m: np.ndarray     # 2x3, image -> upright (pixel-centre coordinates)
    inv: np.ndarray   # 2x3, upright -> image

    @classmethod
    def about(cls, box: Box, roll: float) -> "Turn":
        m = cv2.getRotationMatrix2D(face_centre(box), math.degrees(roll), 1.0)
        return cls(roll, m, cv2.invertAffineTransform(m))

    def to_image(self, x: float, y: float) -> tuple[float, float]:
        a = self.inv
        return (float(a[0, 0] * x + a[0, 1] * y + a[0, 2]), float(a[1, 0] * x + a[1, 1] * y + a[1, 2]))

    def to_upright(self, x: float, y: float) -> tuple[float, float]:
        """An image point in the upright frame (the inverse of :meth:`to_image`)."""
        a = self.m
        return (float(a[0, 0] * x + a[0, 1] * y + a[0, 2]), float(a[1, 0] * x + a[1, 1] * y + a[1, 2]))

    def point_to_image(self, p: PointObs) -> PointObs:
        x, y = self.to_image(p.x, p.y)
        return PointObs(x, y, p.conf, p.valid)

    def rect_to_image(self, r: Rect) -> Rect:
        """A rectangle of the upright frame as the same-size rectangle around its turned centre
        (for drawing and reporting: the detectors have used it upright)."""
        x, y = self.to_image(r[0] + 0.5 * r[2] - 0.5, r[1] + 0.5 * r[3] - 0.5)
        return (int(round(x + 0.5 - 0.5 * r[2])), int(round(y + 0.5 - 0.5 * r[3])), r[2], r[3])


class UprightCanvas:
    """Reused full-frame canvases (BGR and grey) that hold the face region turned upright."""

    def __init__(self) -> None:
        self._bgr: np.ndarray | None = None
        self._gray: np.ndarray | None = None

    def warp(self, frame: np.ndarray, box: Box, turn: Turn) -> tuple[np.ndarray, np.ndarray]:
        """The canvases with :data:`REGION` of ``box`` written from ``frame`` turned by ``turn``
        (outside the region: whatever an earlier frame left, never read)."""
        h, w = frame.shape[:2]
        if self._bgr is None or self._bgr.shape != frame.shape:
            self._bgr = np.zeros_like(frame)
            self._gray = np.zeros((h, w), np.uint8)
        assert self._gray is not None
        bx, by, bw, _ = box
        x0 = min(max(int(math.floor(bx + REGION[0] * bw)), 0), w)
        y0 = min(max(int(math.floor(by + REGION[1] * bw)), 0), h)
        x1 = min(max(int(math.ceil(bx + REGION[2] * bw)), 0), w)
        y1 = min(max(int(math.ceil(by + REGION[3] * bw)), 0), h)
        if x1 - x0 < 1 or y1 - y0 < 1:
            return self._bgr, self._gray
        m = turn.m.copy()
        m[0, 2] -= x0
        m[1, 2] -= y0
        view = self._bgr[y0:y1, x0:x1]
        cv2.warpAffine(frame, m, (x1 - x0, y1 - y0), dst=view, flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
        cv2.cvtColor(view, cv2.COLOR_BGR2GRAY, dst=self._gray[y0:y1, x0:x1])
        return self._bgr, self._gray
