"""Input frame checks: what the tracker accepts, and why it rejects the rest."""

from __future__ import annotations

import numpy as np

from .image_kernels import strided_min

#: the black level is measured on every BLACK_STEP-th pixel of every BLACK_STEP-th row
BLACK_STEP = 8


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


def black_level(frame: np.ndarray) -> int:
    """The frame's black level: its darkest channel value, on every ``BLACK_STEP``-th pixel and
    row (~1/64 of the pixels).  A normal frame has black somewhere (hair, pupils, nostrils,
    shadows), so this is ~0-10; a camera's flare or low contrast lifts it, and colour measured
    above it (saturation, colour ratios) is then the scene's again: halving the contrast about
    mid-grey adds 64 to every channel, which halves a sticker's HSV saturation but not the
    saturation of the frame minus its black level."""
    if frame.ndim == 3 and frame.dtype == np.uint8 and frame.shape[0] and frame.shape[1] and frame.shape[2]:
        return int(strided_min(frame, BLACK_STEP))  # (compiled: numpy's strided reduction costs ~20 us)
    return int(frame[::BLACK_STEP, ::BLACK_STEP].min())
