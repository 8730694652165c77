"""Control requests (PROTOCOL.md 4.5): argument building and checking, shared by both clients."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from .protocol.names import MODES

Request = tuple[str, dict[str, Any]]


def calibrate_neutral(frames: int | None = None) -> Request:
    if frames is None:
        return "calibrate_neutral", {}
    if not isinstance(frames, int) or isinstance(frames, bool) or not 1 <= frames <= 0xFFFFFFFF:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    return "calibrate_neutral", {"frames": frames}


def start_recording(name: str | None = None) -> Request:
    if name is None:
        return "record_start", {}
    if not isinstance(name, str) or not name or len(name.encode()) > 64:
        raise ValueError(f"take name must be a non-empty string of at most 64 bytes, got {name!r}")
    return "record_start", {"name": name}


def stop_recording() -> Request:
    return "record_stop", {}


def set_option(name: str, value: str | int | float | bool | None) -> Request:
    if not isinstance(name, str) or not name:
        raise ValueError(f"option name must be a non-empty string, got {name!r}")
    if value is not None and not isinstance(value, (str, int, float, bool)):
        raise ValueError(f"option value must be a scalar (str, int, float, bool), got {type(value).__name__}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"option value must be finite, got {value!r}")
    return "set_option", {"name": name, "value": value}


def _hsv(v: Any, what: str) -> list[int]:
    if not isinstance(v, Sequence) or isinstance(v, str) or len(v) != 3:
        raise ValueError(f"{what} must be [h, s, v], got {v!r}")
    out = [int(x) for x in v]
    if not (0 <= out[0] <= 179 and 0 <= out[1] <= 255 and 0 <= out[2] <= 255):
        raise ValueError(f"{what} {out} out of range (OpenCV HSV: h 0..179, s and v 0..255)")
    return out


def set_markers(colors: Sequence[dict[str, Any]]) -> Request:
    """``colors``: maps ``{name, lo: [h,s,v], hi: [h,s,v], role: "all"|"brows"|"mouth"}``."""
    if isinstance(colors, dict) or not isinstance(colors, Sequence):
        raise ValueError("colors must be a list of {name, lo, hi, role} maps")
    out = []
    for i, c in enumerate(colors):
        if not isinstance(c, dict):
            raise ValueError(f"colors[{i}] must be a map, got {type(c).__name__}")
        role = c.get("role", "all")
        if role not in ("all", "brows", "mouth"):
            raise ValueError(f"colors[{i}].role must be 'all', 'brows' or 'mouth', got {role!r}")
        out.append({"name": str(c.get("name", f"color{i}")), "lo": _hsv(c.get("lo"), f"colors[{i}].lo"),
                    "hi": _hsv(c.get("hi"), f"colors[{i}].hi"), "role": role})
    return "set_markers", {"colors": out}


def set_mode(mode: str) -> Request:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return "set_mode", {"mode": mode}


def get_status() -> Request:
    return "get_status", {}
