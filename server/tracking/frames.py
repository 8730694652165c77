"""Input frame checks: what the tracker accepts, and why it rejects the rest."""

from __future__ import annotations

import numpy as np


def frame_problem(frame: object, min_px: int) -> str | None:
    """None when ``frame`` is a usable BGR image, else a short reason it is not."""
    if frame is None:
        return "no frame"
    if not isinstance(frame, np.ndarray):
        return f"frame is a {type(frame).__name__}, not a numpy array"
    if frame.dtype != np.uint8:
        return f"frame dtype {frame.dtype} (need uint8)"
    if frame.ndim != 3 or frame.shape[2] != 3:
        return f"frame shape {frame.shape} (need H x W x 3 BGR)"
    h, w = frame.shape[:2]
    if h < min_px or w < min_px:
        return f"frame {w}x{h} smaller than {min_px} px"
    return None
