"""Expression channels from face-frame features and a neutral, exactly as protocol/names.py defines them.

Two steps, each pure: :func:`measure_features` turns points (pixels) into scale- and
roll-free features (IPD units, see ``neutral.py``), :func:`channels_from_features` compares them
with the neutral and applies the protocol's scalings:

- mouth_open  = (gap - gap0) / 0.5, clamped 0..1 (1 = outer-lip gap grown by 0.5 IPD)
- mouth_wide  = (width / width0 - 1) / 0.3, clamped -1..1 (+1 = 30 % wider)
- brow_X_raise= (height - height0) / 0.15, clamped -1..1 (+1 = raised by 0.15 IPD)
- gaze_x_X    = raw gaze - neutral gaze, clamped -1..1; gaze_x = mean of the eyes that have one
- head_roll   = roll - neutral roll, degrees (positive = actor's left pupil lower in the image)
- head_x/y    = face centre offset from neutral in image half-widths / half-heights, clamped -1..1
- head_scale  = face width / neutral face width, clamped 0.25..4
- mouth_smile_X = (corner height above the mouth's centre - neutral) / 0.15, clamped -1..1
"""

from __future__ import annotations

import math
from typing import Mapping

from protocol.names import CHANNEL_BY_NAME, CHANNEL_NAMES
from server.tracking.processing.face_frame import FaceFrame
from server.tracking.processing.gaze import raw_gaze
from server.tracking.processing.neutral import FEATURES, Neutral

MOUTH_OPEN_FULL = 0.5  # IPD of extra outer-lip gap that reads 1
MOUTH_WIDE_FULL = 0.3  # relative width change that reads +-1
BROW_FULL = 0.15  # IPD of brow travel that reads +-1
#: IPD of mouth-corner travel (above the mouth's vertical centre) that reads +-1: a broad smile
#: raises the corners 0.15-0.2 IPD above their neutral (reference clips: 95th percentiles 0.12-0.24
#: IPD against neutrals of 0.02-0.05), a frown lowers them by up to ~0.09 (5th percentiles)
SMILE_FULL = 0.15


_RANGE: dict[str, tuple[float, float]] = {name: (spec.lo, spec.hi) for name, spec in CHANNEL_BY_NAME.items()}


def _clamp(name: str, value: float) -> float:
    lo, hi = _RANGE[name]
    return min(hi, max(lo, value))


def measure_features(points: Mapping[str, tuple[float, float]], frame: FaceFrame | None,
                     rois: Mapping[str, tuple[int, int, int, int]],
                     face: tuple[float, float, float, float] | None,
                     width: int, height: int) -> dict[str, float | None]:
    """Features of one frame (None where an input is missing); ``points`` are image pixels."""
    f: dict[str, float | None] = dict.fromkeys(FEATURES)
    if face is not None and width > 0 and height > 0:
        x, y, w, h = face
        f["head_cx"] = (x + w / 2.0) / width
        f["head_cy"] = (y + h / 2.0) / height
        f["head_size"] = w / width
    if frame is None:
        return f
    ox, oy, ax, ay, ipd = frame.ox, frame.oy, frame.ax, frame.ay, frame.ipd

    def v(p: tuple[float, float]) -> float:  # FaceFrame.to_face(*p)[1]
        return (-(p[0] - ox) * ay + (p[1] - oy) * ax) / ipd

    get = points.get
    f["roll_deg"] = frame.roll_deg
    top, bottom = get("mouth_top"), get("mouth_bottom")
    if top is not None and bottom is not None:
        vt, vb = v(top), v(bottom)
        f["mouth_gap"] = vb - vt
        for side in ("l", "r"):
            corner = get("mouth_" + side)
            if corner is not None:
                f["smile_" + side] = 0.5 * (vt + vb) - v(corner)  # above the mouth's centre, up the face
    ml, mr = get("mouth_l"), get("mouth_r")
    if ml is not None and mr is not None:
        f["mouth_width"] = math.dist(ml, mr) / ipd
    f.update(eye_features(points, rois, frame))
    return f


def eye_features(points: Mapping[str, tuple[float, float]], rois: Mapping[str, tuple[int, int, int, int]],
                 frame: FaceFrame) -> dict[str, float | None]:
    """The features measured from each pupil: ``brow_l`` / ``brow_r`` (the brow's height above it, up
    the face; absent without both points) and ``gaze_l`` / ``gaze_r``; the closed-eye channels measure
    them again from a closing eye's effective pupil (``closed_eyes.py``)."""
    ox, oy, ax, ay, ipd = frame.ox, frame.oy, frame.ax, frame.ay, frame.ipd

    def v(p: tuple[float, float]) -> float:  # FaceFrame.to_face(*p)[1]
        return (-(p[0] - ox) * ay + (p[1] - oy) * ax) / ipd

    get = points.get
    f: dict[str, float | None] = {}
    for side, brow_name, pupil_name, key in (("l", "brow_l_mid", "pupil_l", "brow_l"),
                                             ("r", "brow_r_mid", "pupil_r", "brow_r")):
        brow, pupil = get(brow_name), get(pupil_name)
        if brow is not None and pupil is not None:
            f[key] = v(pupil) - v(brow)  # height above the pupil, up the face
        f["gaze_" + side] = raw_gaze(side, points, rois, frame)
    return f


def channels_from_features(f: Mapping[str, float | None], neutral: Neutral) -> dict[str, float | None]:
    """Channel values for every name in protocol CHANNELS (None when not computable)."""
    out: dict[str, float | None] = dict.fromkeys(CHANNEL_NAMES)
    get = f.get
    gap, width = get("mouth_gap"), get("mouth_width")
    if gap is not None:
        out["mouth_open"] = _clamp("mouth_open", (gap - neutral.mouth_gap) / MOUTH_OPEN_FULL)
    if width is not None and neutral.mouth_width > 1e-6:
        out["mouth_wide"] = _clamp("mouth_wide", (width / neutral.mouth_width - 1.0) / MOUTH_WIDE_FULL)
    b = get("brow_l")
    if b is not None:
        out["brow_l_raise"] = _clamp("brow_l_raise", (b - neutral.brow_l) / BROW_FULL)
    b = get("brow_r")
    if b is not None:
        out["brow_r_raise"] = _clamp("brow_r_raise", (b - neutral.brow_r) / BROW_FULL)
    g = get("gaze_l")
    gl = None if g is None else _clamp("gaze_x_l", g - neutral.gaze_l)
    g = get("gaze_r")
    gr = None if g is None else _clamp("gaze_x_r", g - neutral.gaze_r)
    out["gaze_x_l"], out["gaze_x_r"] = gl, gr
    eyes = [v for v in (gl, gr) if v is not None]
    if eyes:
        out["gaze_x"] = sum(eyes) / len(eyes)
    roll = get("roll_deg")
    if roll is not None:
        d = (roll - neutral.roll_deg + 180.0) % 360.0 - 180.0
        out["head_roll"] = _clamp("head_roll", d)
    cx, cy, size = get("head_cx"), get("head_cy"), get("head_size")
    if cx is not None and cy is not None:
        out["head_x"] = _clamp("head_x", 2.0 * (cx - neutral.head_cx))
        out["head_y"] = _clamp("head_y", 2.0 * (cy - neutral.head_cy))
    if size is not None and neutral.head_size:
        out["head_scale"] = _clamp("head_scale", size / neutral.head_size)
    for side, n0 in (("l", neutral.smile_l), ("r", neutral.smile_r)):
        sm = get("smile_" + side)
        if sm is not None:
            out["mouth_smile_" + side] = _clamp("mouth_smile_" + side, (sm - n0) / SMILE_FULL)
    return out
