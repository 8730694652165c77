"""Frame drawer: annotates a BGR frame in place with what tracking found (paper 3.3.6, "Frame Drawer").

Draws, with cheap cv2 primitives only: the face box, the ROIs (named), every point (a
filled dot when measured this frame, a hollow ring when held by fixation), colour markers
(numbered) and the channel values as small bars in a panel at the top-left.  Sizes follow
the frame (readable from 320x240 to 1080p).  Used by the preview page and ``track --annotate``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from protocol.names import CHANNELS, ChannelSpec
from server.tracking.result import TrackResult

# BGR colours
FACE_COLOUR = (0, 200, 0)
ROI_COLOUR = (200, 160, 0)
MARKER_COLOUR = (0, 255, 255)
TEXT_COLOUR = (255, 255, 255)
LOST_COLOUR = (0, 0, 255)
GROUP_COLOURS = {
    "pupil": (0, 0, 255),
    "brow": (0, 165, 255),
    "mouth": (255, 0, 255),
    "eye": (255, 255, 0),
}
BAR_POS = (0, 200, 0)
BAR_NEG = (0, 120, 255)
_SHORT = {"mouth_open": "m.open", "mouth_wide": "m.wide", "brow_l_raise": "brow L", "brow_r_raise": "brow R",
          "gaze_x": "gaze", "gaze_x_l": "gaze L", "gaze_x_r": "gaze R", "head_roll": "roll",
          "head_x": "head x", "head_y": "head y", "head_scale": "scale"}
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _colour(name: str) -> tuple[int, int, int]:
    return GROUP_COLOURS.get(name.split("_", 1)[0], (255, 255, 255))


def _ok(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _bar_fraction(spec: ChannelSpec, value: float) -> tuple[float, float]:
    """(neutral position, value position) along the bar, both 0..1."""
    if spec.name == "head_scale":  # ratio: log scale, 1 in the middle
        lo, hi = math.log(spec.lo), math.log(spec.hi)
        f = lambda v: (math.log(max(v, 1e-6)) - lo) / (hi - lo)  # noqa: E731
    else:
        lo, hi = spec.lo, spec.hi
        if spec.name == "head_roll":  # +-90 would make a real roll invisible
            lo, hi = -45.0, 45.0
        f = lambda v: (v - lo) / (hi - lo)  # noqa: E731
    return min(1.0, max(0.0, f(spec.neutral))), min(1.0, max(0.0, f(value)))


def _rect(image: np.ndarray, r: tuple[float, ...], turn: float, colour: tuple[int, int, int], thick: int,
          line: int) -> tuple[int, int]:
    """The rectangle ``r`` (x, y, w, h), turned about its centre by ``turn`` radians (a tilted
    head's upright frame, drawn the way the head leans); returns its top-left corner as drawn."""
    x, y, w, h = (float(v) for v in r)
    if not turn:
        x0, y0 = int(round(x)), int(round(y))
        cv2.rectangle(image, (x0, y0), (int(round(x + w)), int(round(y + h))), colour, thick, line)
        return x0, y0
    pts = cv2.boxPoints(((x + 0.5 * w, y + 0.5 * h), (w, h), math.degrees(turn)))
    # boxPoints starts at the bottom-left corner and goes clockwise: [1] is the top-left one
    poly = np.round(pts).astype(np.int32)
    cv2.polylines(image, [poly], True, colour, thick, line)
    return int(poly[1][0]), int(poly[1][1])


def draw_annotations(image: np.ndarray, result: TrackResult, *, rois: bool = True, points: bool = True,
                     channels: bool = True, markers: bool = True) -> None:
    """Draw ``result`` onto ``image`` (H x W x 3 uint8 BGR) in place.  Bad image -> ValueError."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        desc = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"draw_annotations needs an HxWx3 uint8 BGR image, got {desc}")
    h, w = image.shape[:2]
    if h < 8 or w < 8:
        return
    unit = max(min(h, w) / 480.0, 0.5)  # 1 at 640x480, 0.5 at 320x240
    thick = max(1, int(round(unit)))
    radius = max(2, int(round(3 * unit)))
    font = 0.35 * unit + 0.05

    turn = result.turn if isinstance(result.turn, float) and math.isfinite(result.turn) else 0.0
    face = result.face
    if face is not None and _ok(*face):
        _rect(image, face, turn, FACE_COLOUR, thick, cv2.LINE_AA)
    if rois:
        for name, roi in result.rois.items():
            if roi is None or len(roi) != 4 or not _ok(*roi):
                continue
            corner = _rect(image, roi, turn, ROI_COLOUR, 1, cv2.LINE_4)
            if unit >= 0.75:
                x, y = corner
                cv2.putText(image, name, (x + 2, y + int(10 * unit)), _FONT, font * 0.8, ROI_COLOUR, 1, cv2.LINE_AA)
    if points:
        for name, p in result.points.items():
            if p is None or not _ok(p.x, p.y):
                continue
            c = (int(round(p.x)), int(round(p.y)))
            colour = _colour(name)
            if p.valid:
                cv2.circle(image, c, radius, colour, -1, cv2.LINE_AA)
            else:  # held by fixation: hollow ring
                cv2.circle(image, c, radius + 1, colour, 1, cv2.LINE_AA)
    if markers:
        for m in result.markers:
            if not _ok(m.x, m.y):
                continue
            c = (int(round(m.x)), int(round(m.y)))
            cv2.circle(image, c, radius + 2, MARKER_COLOUR, thick, cv2.LINE_AA)
            cv2.putText(image, str(m.id), (c[0] + radius + 3, c[1] - radius - 1), _FONT, font, MARKER_COLOUR, 1,
                        cv2.LINE_AA)
    if channels:
        _draw_channels(image, result, unit, font)
    if result.state != "tracking":
        text = result.state.replace("_", " ")
        (tw, th), _ = cv2.getTextSize(text, _FONT, font * 1.2, thick)
        org = (max(0, w - tw - int(6 * unit)), th + int(6 * unit))
        cv2.putText(image, text, org, _FONT, font * 1.2, LOST_COLOUR, thick, cv2.LINE_AA)


def _draw_channels(image: np.ndarray, result: TrackResult, unit: float, font: float) -> None:
    row = max(8, int(round(12 * unit)))
    label_w = int(round(44 * unit))
    bar_w = int(round(60 * unit))
    value_w = int(round(34 * unit)) if unit >= 0.9 else 0  # numbers only where they are readable
    x0, y0 = int(round(4 * unit)), int(round(4 * unit))
    n = len(CHANNELS)
    panel = image[y0:y0 + n * row + 2, x0:x0 + label_w + bar_w + value_w + 4]
    panel //= 2  # darken the panel so labels stay readable on any background (in place, a view)
    for k, spec in enumerate(CHANNELS):
        top = y0 + k * row + 1
        cv2.putText(image, _SHORT.get(spec.name, spec.name), (x0 + 2, top + row - 3), _FONT, font * 0.85,
                    TEXT_COLOUR, 1, cv2.LINE_AA)
        bx, by, bh = x0 + label_w, top + 2, max(3, row - 5)
        cv2.rectangle(image, (bx, by), (bx + bar_w, by + bh), (90, 90, 90), 1, cv2.LINE_4)
        value = result.channels.get(spec.name)
        if value is None or not _ok(value):
            continue
        f0, f1 = _bar_fraction(spec, float(value))
        a, b = bx + int(round(f0 * bar_w)), bx + int(round(f1 * bar_w))
        colour = BAR_POS if b >= a else BAR_NEG
        cv2.rectangle(image, (min(a, b), by + 1), (max(a, b), by + bh - 1), colour, -1, cv2.LINE_4)
        cv2.line(image, (a, by), (a, by + bh), (200, 200, 200), 1, cv2.LINE_4)
        if value_w:
            cv2.putText(image, f"{value:+.2f}" if abs(value) < 10 else f"{value:+.0f}", (bx + bar_w + 3, top + row - 3),
                        _FONT, font * 0.8, TEXT_COLOUR, 1, cv2.LINE_AA)
