"""Scripted performances for the synthetic actor: expression parameters as smooth functions of time.

A script maps time (seconds) to a parameter dict (see ``NEUTRAL_PARAMS``).  Head position is
given here as an offset in *nominal face units* (``head_dx``/``head_dy``, 1 unit = 1 pixel of a
480-pixel-high frame); the renderer turns it into pixels of the face centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

#: Parameters of a neutral face under neutral light.  Renderer-level keys:
#: ``head_dx``/``head_dy`` (face-centre offset in nominal units), ``light_gain`` (global
#: brightness factor), ``light_grad_x`` / ``light_grad_y`` (relative brightness change from the
#: image's left/top edge to its right/bottom edge, e.g. 0.4 = right edge 40% brighter than left).
NEUTRAL_PARAMS: dict[str, float] = {
    "mouth_open": 0.0,
    "mouth_wide": 0.0,
    "brow_l_raise": 0.0,
    "brow_r_raise": 0.0,
    "gaze_x_l": 0.0,
    "gaze_x_r": 0.0,
    "blink_l": 0.0,
    "blink_r": 0.0,
    # corner raise above the mouth's centre, channel units (+1 = 0.15 IPD: a broad smile; -1 a frown);
    # not in the default script (its frames stay as they were), set it with render_params
    "mouth_smile": 0.0,
    "head_roll": 0.0,
    "head_dx": 0.0,
    "head_dy": 0.0,
    "head_scale": 1.0,
    "light_gain": 1.0,
    "light_grad_x": 0.0,
    "light_grad_y": 0.0,
}

ScriptFn = Callable[[float], dict[str, float]]


def _smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3.0 - 2.0 * x)


def plateau(t: float, t0: float, t1: float, ramp: float = 0.25) -> float:
    """0 outside [t0, t1], 1 inside with smooth ramps of ``ramp`` seconds at both ends."""
    if t <= t0 or t >= t1:
        return 0.0
    ramp = min(ramp, 0.5 * (t1 - t0))
    return min(_smoothstep((t - t0) / ramp), _smoothstep((t1 - t) / ramp))


@dataclass(frozen=True)
class _Event:
    param: str
    t0: float
    t1: float
    value: float
    ramp: float = 0.25


#: The default performance, 16 s: (parameter, start, end, peak value[, ramp]).
_DEFAULT_EVENTS: tuple[_Event, ...] = (
    # brows: both, actor's left only, actor's right only, both lowered
    _Event("brow_l_raise", 1.0, 2.0, 1.0), _Event("brow_r_raise", 1.0, 2.0, 1.0),
    _Event("brow_l_raise", 2.2, 3.2, 1.0),
    _Event("brow_r_raise", 3.4, 4.4, 1.0),
    _Event("brow_l_raise", 4.6, 5.4, -0.8), _Event("brow_r_raise", 4.6, 5.4, -0.8),
    # mouth: open, wide, pucker
    _Event("mouth_open", 5.6, 6.8, 0.8),
    _Event("mouth_wide", 7.0, 8.0, 1.0),
    _Event("mouth_wide", 8.2, 9.2, -1.0),
    # gaze: towards the actor's left (image right), then right
    _Event("gaze_x_l", 9.4, 10.3, 0.6), _Event("gaze_x_r", 9.4, 10.3, 0.6),
    _Event("gaze_x_l", 10.5, 11.4, -0.6), _Event("gaze_x_r", 10.5, 11.4, -0.6),
    # combined: surprise (brows up + mouth open), smile-ish (wide + small open)
    _Event("brow_l_raise", 11.6, 12.6, 0.9), _Event("brow_r_raise", 11.6, 12.6, 0.9),
    _Event("mouth_open", 11.6, 12.6, 0.6),
    _Event("mouth_wide", 12.8, 13.6, 0.8), _Event("mouth_open", 12.8, 13.6, 0.25),
    # blinks (0.3 s), one single-eye wink
    _Event("blink_l", 0.5, 0.8, 1.0, 0.12), _Event("blink_r", 0.5, 0.8, 1.0, 0.12),
    _Event("blink_l", 4.45, 4.75, 1.0, 0.12), _Event("blink_r", 4.45, 4.75, 1.0, 0.12),
    _Event("blink_l", 8.9, 9.2, 1.0, 0.12), _Event("blink_r", 8.9, 9.2, 1.0, 0.12),
    _Event("blink_l", 14.0, 14.4, 1.0, 0.15),
    # head roll both ways
    _Event("head_roll", 13.7, 14.8, 14.0, 0.4),
    _Event("head_roll", 14.9, 15.9, -14.0, 0.4),
)
DEFAULT_DURATION = 16.0


def default_script(seed: int) -> tuple[ScriptFn, float]:
    """The default looping performance; the seed jitters amplitudes and the slow head/light motion."""
    rng = np.random.default_rng([seed, 0x5C121])
    amp = {e: float(rng.uniform(0.9, 1.0)) for e in range(len(_DEFAULT_EVENTS))}
    ph = rng.uniform(0.0, 2.0 * math.pi, size=6)
    period = DEFAULT_DURATION
    events = _DEFAULT_EVENTS

    def fn(t: float) -> dict[str, float]:
        p = dict(NEUTRAL_PARAMS)
        for k, e in enumerate(events):
            w = plateau(t, e.t0, e.t1, e.ramp)
            if w:
                p[e.param] += w * e.value * (amp[k] if e.param != "head_roll" else 1.0)
        w = 2.0 * math.pi / period
        # slow head wander: integer number of cycles per loop so the loop is seamless
        p["head_dx"] = 45.0 * math.sin(w * t + ph[0]) + 15.0 * math.sin(3 * w * t + ph[1])
        p["head_dy"] = 18.0 * math.sin(2 * w * t + ph[2])
        p["head_scale"] = 1.0 + 0.13 * math.sin(w * t + ph[3])
        # small roll wander, faded out during the scripted rolls so that |roll| stays <= 15 deg
        calm = 1.0 - max(plateau(t, e.t0, e.t1, e.ramp) for e in events if e.param == "head_roll")
        p["head_roll"] += 3.0 * calm * math.sin(2 * w * t + ph[4])
        p["light_gain"] = 0.92 + 0.2 * math.sin(w * t + ph[5])
        p["light_grad_x"] = 0.45 * math.sin(2 * w * t + ph[0] + 1.0)
        p["light_grad_y"] = 0.15 * math.sin(w * t + ph[1] + 2.0)
        return p

    return fn, period


def neutral_script(seed: int) -> tuple[ScriptFn, float]:
    """A constant neutral face (only camera noise varies), 4 s long."""
    del seed

    def fn(t: float) -> dict[str, float]:
        del t
        return dict(NEUTRAL_PARAMS)

    return fn, 4.0


SCRIPTS: dict[str, Callable[[int], tuple[ScriptFn, float]]] = {
    "default": default_script,
    "neutral": neutral_script,
}
