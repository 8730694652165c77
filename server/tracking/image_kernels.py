"""Compiled image steps shared by the detectors (:mod:`server.tracking.jit`)."""

from __future__ import annotations

import numpy as np

from .jit import njit


@njit
def area_cells(integ: np.ndarray, h: int, w: int, dh: int, dw: int, inv: float) -> np.ndarray:
    """``face.area_resize``'s cell means from the image's integral ``integ`` ((h + 1) x (w + 1)):
    output pixel (y, x) is the mean of the source over the cell [x, x + 1) x [y, y + 1) scaled by
    ``inv``, from the integral sampled bilinearly at the cell's corners, rounded half to even.
    The arithmetic is the numpy version's, in the same order (float64), so the result is the same
    bit for bit."""
    ux = np.empty(dw + 1, np.float64)
    ix = np.empty(dw + 1, np.int64)
    for i in range(dw + 1):
        u = min(i * inv, float(w))
        ux[i] = u
        ix[i] = min(int(u), w - 1)
    corner = np.empty((dh + 1, dw + 1), np.float64)
    for j in range(dh + 1):
        v = min(j * inv, float(h))
        iy = min(int(v), h - 1)
        ay = v - iy
        for i in range(dw + 1):
            a = ix[i]
            ax = ux[i] - a
            t0 = integ[iy, a]
            top = t0 + (integ[iy, a + 1] - t0) * ax
            b0 = integ[iy + 1, a]
            bot = b0 + (integ[iy + 1, a + 1] - b0) * ax
            corner[j, i] = top + (bot - top) * ay
    out = np.empty((dh, dw), np.uint8)
    for j in range(dh):
        dv = min((j + 1) * inv, float(h)) - min(j * inv, float(h))
        for i in range(dw):
            du = ux[i + 1] - ux[i]
            cell = corner[j + 1, i + 1] - corner[j, i + 1] - corner[j + 1, i] + corner[j, i]
            out[j, i] = np.uint8(np.rint(cell / (dv * du)))
    return out


@njit
def fixed_point_u8(acc: np.ndarray) -> np.ndarray:
    """A separable integer-tap filter's float32 sums (taps summing to 256 per axis) to 8 bits,
    rounding half up as OpenCV's fixed-point path does: ``uint8((acc + 32768) / 65536)``."""
    h, w = acc.shape
    out = np.empty((h, w), np.uint8)
    half = np.float32(32768.0)
    scale = np.float32(1.0 / 65536.0)
    for y in range(h):
        for x in range(w):
            out[y, x] = np.uint8((acc[y, x] + half) * scale)
    return out


@njit
def strided_min(img: np.ndarray, step: int) -> int:
    """The smallest value of ``img`` (H x W x C, uint8) on every ``step``-th row and column."""
    h, w, c = img.shape
    m = 255
    for y in range(0, h, step):
        for x in range(0, w, step):
            for k in range(c):
                v = img[y, x, k]
                if v < m:
                    m = v
    return m


def warm_up() -> None:
    """Compile every kernel on a tiny input."""
    integ = np.zeros((12, 12), np.int32)
    area_cells(integ[:9, :9], 8, 8, 3, 3, 8 / 3)  # (a view: face._integral's reused buffer is one)
    fixed_point_u8(np.zeros((4, 4), np.float32))
    strided_min(np.zeros((4, 4, 3), np.uint8), 2)
