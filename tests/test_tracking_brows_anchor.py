"""Brow detector: the coarse anchor (the brow's upper edge) places the candidate across the
brow, the anchor's rows get their own band threshold, and the mid point's height is measured
at the source resolution."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.tracking.brows import BROW_HALF, MID_LIFT, BrowDetector, _refine_y
from server.tracking.result import PointObs

W = H = 400
IPD = 120.0
EYE_Y = 220.0
PUPILS = {"pupil_l": PointObs(260.0, EYE_Y, 1.0), "pupil_r": PointObs(140.0, EYE_Y, 1.0)}
FACE = (80.0, 100.0, 240.0, 240.0)


def _face(bands: list[tuple[float, ...]]) -> np.ndarray:
    """Skin (180) with, above both eyes, bands of (centre height above the eye in IPD, grey
    value, thickness in IPD[, from, to: the band's extent across the face in IPD from the
    eye, outward +; default -0.32..0.32]), drawn at 8x and area-averaged (sub-pixel
    positions)."""
    k = 8
    big = np.full((H * k, W * k), 180, np.uint8)
    for cx in (140.0, 260.0):
        out = 1.0 if cx > W / 2 else -1.0  # outward: away from the nose
        for up, val, thick, *extent in bands:
            a, b = extent if extent else (-0.32, 0.32)
            xa, xb = cx + out * a * IPD, cx + out * b * IPD
            cy = EYE_Y - up * IPD
            cv2.rectangle(big, (int(min(xa, xb) * k), int((cy - 0.5 * thick * IPD) * k)),
                          (int(max(xa, xb) * k), int((cy + 0.5 * thick * IPD) * k)), int(val), -1)
    return cv2.GaussianBlur(cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA), (0, 0), 1.0)


def _up(out: dict[str, PointObs], side: str) -> float:
    """The band centre's height above the eye (IPD) under the mid point (which lies MID_LIFT
    half thicknesses above it)."""
    return (EYE_Y - out[f"brow_{side}_mid"].y) / IPD - MID_LIFT * BROW_HALF


@pytest.mark.parametrize("crease", [(0.15, 50), (0.17, 60)])
def test_pale_brow_above_a_darker_crease_is_kept(crease: tuple[float, int]) -> None:
    # on both sides (so the two-brow symmetry cannot decide): a pale brow at 0.33 IPD and a
    # darker band between it and the eye (upper-lid crease / lid shadow, over the eye: shorter
    # than the brow).  The darker band has the stronger band response, but the brow's upper
    # edge is the coarse anchor's main blob (the lower band's upper edge is weakened by the
    # brow's blurred lower edge above it), and a candidate's centre must lie half a brow
    # thickness below its anchor.  (A band as long as the brow and twice as dark makes the
    # coarse blobs nearly equal, 55 / 45: since the twenty-sixth session the anchor is a
    # mixture of them, and the darker band wins that near-tie.)
    img = _face([(0.33, 110, 0.10), (crease[0], crease[1], 0.10, -0.27, 0.27)])
    out = BrowDetector().detect(img, {}, PUPILS, FACE)
    for side in ("l", "r"):
        assert abs(_up(out, side) - 0.33) < 0.03, (side, out)


@pytest.mark.parametrize("fragment", [(-0.25, -0.05), (-0.2, 0.0), (-0.15, 0.05)])
@pytest.mark.parametrize("fold", [(0.55, 140, 0.06), (0.50, 120, 0.08)])
def test_a_brow_broken_to_a_fragment_beats_a_long_forehead_fold(fragment: tuple[float, float],
                                                                fold: tuple[float, int, float]) -> None:
    # a frown / squint breaks the brow into a piece 0.2 IPD long (lp_d3 frames 240-257), while a
    # long, fainter forehead fold lies 0.2-0.25 IPD above it.  The last frame's brow (the whole
    # band at 0.30) is the prior and the brow piece is the anchor; the fold's only merit is its
    # length.  Blobs shorter than MIN_SPAN were dropped whenever a longer one existed, so the fold
    # won (0.50-0.55 here); now a short blob is weighted by its share of MIN_SPAN, squared
    det = BrowDetector()
    det.detect(_face([(0.30, 90, 0.10, -0.3, 0.35)]), {}, PUPILS, FACE)
    out = det.detect(_face([(0.30, 90, 0.10, *fragment), (*fold, -0.3, 0.35)]), {}, PUPILS, FACE)
    for side in ("l", "r"):
        assert abs(_up(out, side) - 0.30) < 0.07, (side, out)


@pytest.mark.parametrize("bands", [[(0.52, 70, 0.10), (0.12, 40, 0.05)],
                                   [(0.53, 70, 0.10), (0.12, 40, 0.06)],
                                   [(0.54, 80, 0.10), (0.13, 50, 0.05)]])
def test_fully_raised_brow_beats_the_lash_line(bands: list[tuple[float, int, float]]) -> None:
    # a raised brow near the ROI's top (0.60 IPD): its upper edge lies above the ROI, in the
    # crop's pad; the anchor must be looked for there, or the dark lash line's upper edge
    # (bright lid above it) becomes the anchor
    out = BrowDetector().detect(_face(bands), {}, PUPILS, FACE)
    for side in ("l", "r"):
        assert abs(_up(out, side) - bands[0][0]) < 0.03, (side, out)


@pytest.mark.parametrize("up", [0.16, 0.19])
def test_low_brow_above_the_lash_line_is_found(up: float) -> None:
    # a squinting / furrowed brow just above the ROI's bottom (0.13 IPD), the dark lash line
    # and lid crease below it (0.06 IPD, outside the band-centre rows)
    out = BrowDetector().detect(_face([(up, 80, 0.09), (0.06, 30, 0.05)]), {}, PUPILS, FACE)
    for side in ("l", "r"):
        assert abs(_up(out, side) - up) < 0.03, (side, out)


def test_the_brow_alone_is_found_at_its_height() -> None:
    out = BrowDetector().detect(_face([(0.30, 90, 0.10)]), {}, PUPILS, FACE)
    for side in ("l", "r"):
        assert abs(_up(out, side) - 0.30) < 0.02, (side, out)


def test_mid_height_follows_quarter_pixel_steps_at_source_resolution() -> None:
    # the work scale is 0.4 here (48 px per 120 px IPD): a work-scale measurement quantises
    # to ~0.06 source px RMS, the source-resolution refinement follows to a few hundredths
    ups = 0.30 + np.arange(12) * (0.25 / IPD)
    got = np.array([[_up(BrowDetector().detect(_face([(float(u), 70, 0.10)]), {}, PUPILS, FACE), s)
                     for s in ("l", "r")] for u in ups])
    for k in range(2):
        slope, icpt = np.polyfit(ups, got[:, k], 1)
        assert 0.95 < slope < 1.05, slope
        resid_px = (got[:, k] - (slope * ups + icpt)) * IPD
        assert float(np.sqrt(np.mean(resid_px ** 2))) < 0.04, resid_px


@pytest.mark.parametrize("centre", [30.0, 30.25, 30.5, 31.8])
def test_refine_y_finds_a_band_centre_to_sub_pixel(centre: float) -> None:
    # a 12 px thick dark band (IPD 120 -> BROW_HALF 5.4 px, band 2 x 5 px matched) on skin,
    # drawn at 8x and area-averaged; the start guess is 3 px off
    k = 8
    big = np.full((64 * k, 40 * k), 180, np.uint8)
    big[int((centre + 0.5 - 6.0) * k):int((centre + 0.5 + 6.0) * k), :] = 80
    crop = cv2.resize(big, (40, 64), interpolation=cv2.INTER_AREA)
    y = _refine_y(crop, 20.0, centre + 3.0, IPD)
    assert abs(y - centre) < 0.15, y


def test_refine_y_keeps_the_guess_when_the_window_does_not_fit() -> None:
    crop = np.full((6, 40), 128, np.uint8)  # too few rows for the matched filter
    assert _refine_y(crop, 20.0, 3.0, IPD) == 3.0
    flat = np.full((80, 40), 128, np.uint8)  # no band: any row, but inside the search window
    y = _refine_y(flat, 20.0, 40.0, IPD)
    assert abs(y - 40.0) <= BROW_HALF * IPD + 1.0
