"""Names and order of points and channels in protocol v1 (v1.1: the blink and smile channels appended).

This module is the single source of truth for what a frame carries.  It has no
dependencies so that every consumer (server, SDK, tests, code generators) can read it.

Conventions (see PROTOCOL.md):
- points are in source-frame pixels, origin top-left, x right, y down;
- ``_l`` / ``_r`` are the ACTOR's own left/right: for an unmirrored camera the actor's
  left eye is on the image's right (larger x).
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 1
PROTOCOL_VERSION = (PROTOCOL_MAJOR, PROTOCOL_MINOR)

#: Named 2D points, in wire order.  A frame's ``points`` array follows this order.
POINT_NAMES: tuple[str, ...] = (
    "pupil_l",
    "pupil_r",
    "brow_l_inner",
    "brow_l_mid",
    "brow_l_outer",
    "brow_r_inner",
    "brow_r_mid",
    "brow_r_outer",
    "mouth_l",
    "mouth_r",
    "mouth_top",
    "mouth_bottom",
    "mouth_inner_top",
    "mouth_inner_bottom",
    "eye_l_inner",
    "eye_l_outer",
    "eye_r_inner",
    "eye_r_outer",
)

BROW_POINTS = tuple(n for n in POINT_NAMES if n.startswith("brow_"))
MOUTH_POINTS = ("mouth_l", "mouth_r", "mouth_top", "mouth_bottom", "mouth_inner_top", "mouth_inner_bottom")
PUPIL_POINTS = ("pupil_l", "pupil_r")
EYE_CORNER_POINTS = ("eye_l_inner", "eye_l_outer", "eye_r_inner", "eye_r_outer")


@dataclass(frozen=True)
class ChannelSpec:
    """One expression channel: its name, unit, range and value at the neutral face."""

    name: str
    lo: float
    hi: float
    neutral: float
    unit: str
    doc: str


#: Expression channels, in wire order.  A frame's ``channels`` array follows this order.
CHANNELS: tuple[ChannelSpec, ...] = (
    ChannelSpec("mouth_open", 0.0, 1.0, 0.0, "norm",
                "lip opening beyond neutral; 1 = outer-lip gap grown by 0.5 inter-pupil distance"),
    ChannelSpec("mouth_wide", -1.0, 1.0, 0.0, "norm",
                "mouth width change; +1 = corners 30% wider than neutral, -1 = 30% narrower (pucker)"),
    ChannelSpec("brow_l_raise", -1.0, 1.0, 0.0, "norm",
                "actor's left brow height above the pupil; +1 = raised by 0.15 IPD, -1 = lowered by 0.15 IPD"),
    ChannelSpec("brow_r_raise", -1.0, 1.0, 0.0, "norm",
                "actor's right brow, as brow_l_raise"),
    ChannelSpec("gaze_x", -1.0, 1.0, 0.0, "norm",
                "horizontal gaze of both eyes; +1 = pupils at the corner on the actor's left side"),
    ChannelSpec("gaze_x_l", -1.0, 1.0, 0.0, "norm", "horizontal gaze of the actor's left eye"),
    ChannelSpec("gaze_x_r", -1.0, 1.0, 0.0, "norm", "horizontal gaze of the actor's right eye"),
    ChannelSpec("head_roll", -90.0, 90.0, 0.0, "deg",
                "head roll from the pupil line; positive = actor's left pupil lower in the image"),
    ChannelSpec("head_x", -1.0, 1.0, 0.0, "norm",
                "face centre horizontal offset from neutral, in image half-widths; + = image right"),
    ChannelSpec("head_y", -1.0, 1.0, 0.0, "norm",
                "face centre vertical offset from neutral, in image half-heights; + = image down"),
    ChannelSpec("head_scale", 0.25, 4.0, 1.0, "ratio",
                "face size relative to neutral; > 1 = closer to the camera"),
    # v1.1
    ChannelSpec("eye_blink_l", 0.0, 1.0, 0.0, "norm",
                "actor's left eye closing; 0 = open (85 % or more of the eye's running open aperture), "
                "1 = closed (35 % or less)"),
    ChannelSpec("eye_blink_r", 0.0, 1.0, 0.0, "norm", "actor's right eye closing, as eye_blink_l"),
    ChannelSpec("mouth_smile_l", -1.0, 1.0, 0.0, "norm",
                "actor's left mouth corner height above the mouth's centre, beyond neutral; +1 = raised by "
                "0.15 IPD (a broad smile), -1 = lowered by 0.15 IPD (a frown)"),
    ChannelSpec("mouth_smile_r", -1.0, 1.0, 0.0, "norm", "actor's right mouth corner, as mouth_smile_l"),
)

CHANNEL_NAMES: tuple[str, ...] = tuple(c.name for c in CHANNELS)
CHANNEL_BY_NAME: dict[str, ChannelSpec] = {c.name: c for c in CHANNELS}

#: ARKit blendshape names that map onto channels:
#: ``arkit_value = clamp(gain * channel_value, 0, 1)``.  "Left"/"Right" are the actor's own.
ARKIT_MAP: tuple[tuple[str, str, float], ...] = (
    ("jawOpen", "mouth_open", 1.0),
    ("mouthClose", "mouth_open", -1.0),
    ("mouthStretchLeft", "mouth_wide", 1.0),
    ("mouthStretchRight", "mouth_wide", 1.0),
    ("mouthPucker", "mouth_wide", -1.0),
    ("mouthFunnel", "mouth_wide", -0.5),
    ("browInnerUp", "brow_l_raise", 0.5),
    ("browOuterUpLeft", "brow_l_raise", 1.0),
    ("browOuterUpRight", "brow_r_raise", 1.0),
    ("browDownLeft", "brow_l_raise", -1.0),
    ("browDownRight", "brow_r_raise", -1.0),
    ("eyeLookOutLeft", "gaze_x_l", 1.0),
    ("eyeLookInLeft", "gaze_x_l", -1.0),
    ("eyeLookInRight", "gaze_x_r", 1.0),
    ("eyeLookOutRight", "gaze_x_r", -1.0),
    # v1.1
    ("eyeBlinkLeft", "eye_blink_l", 1.0),
    ("eyeBlinkRight", "eye_blink_r", 1.0),
    ("mouthSmileLeft", "mouth_smile_l", 1.0),
    ("mouthSmileRight", "mouth_smile_r", 1.0),
    ("mouthFrownLeft", "mouth_smile_l", -1.0),
    ("mouthFrownRight", "mouth_smile_r", -1.0),
)

ARKIT_NAMES: tuple[str, ...] = tuple(a for a, _, _ in ARKIT_MAP)


def arkit_values(channels: dict[str, float | None]) -> dict[str, float]:
    """ARKit-named values (0..1) derived from channel values.

    ``browInnerUp`` is the mean of both brows' raise (positive part).
    Channels that are missing (None) give no ARKit value.
    """
    out: dict[str, float] = {}
    for name, channel, gain in ARKIT_MAP:
        value = channels.get(channel)
        if name == "browInnerUp":
            left, right = channels.get("brow_l_raise"), channels.get("brow_r_raise")
            if left is None or right is None:
                continue
            value = left + right
        if value is None:
            continue
        out[name] = min(1.0, max(0.0, gain * value))
    return out


#: Tracking states a frame or state message can carry.
STATES: tuple[str, ...] = (
    "tracking",     # a face is in view and tracked
    "face_lost",    # the source delivers frames but no face is found
    "searching",    # the source is being (re-)opened
    "source_lost",  # the source failed; the server retries with back-off
    "source_ended", # a file source reached its end (no --loop)
    "error",        # tracking raised; see the state message's text
    "closing",      # the server is shutting down
)

MODES: tuple[str, ...] = ("markerless", "markers")
