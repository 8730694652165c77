"""The mouth's top / bottom x: the lips' midline from the lower lip's lowest point (exact truth).

A head turn moves no point up or down, so the lowest point of a symmetric lower lip stays on the
face's midline while the corners' midpoint lags it. ``MouthDetector._lower_lip_midline`` finds
that point on the lip mask; the detector reports the top and bottom half way between it and the
corners' midpoint.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.mouth import MouthDetector
from server.tracking.pipeline import Tracker

_midline = MouthDetector._lower_lip_midline


def midline(sel, wx0, wy0, left, right, face_w: float = 50.0):
    """The helper for a face 50 work pixels wide (a tolerance of one pixel)."""
    return _midline(sel, wx0, wy0, left, right, face_w)


def _lip_mask(h: int, w: int, top: float, bottom_of_x) -> np.ndarray:
    """A window mask: lip pixels from row ``top`` down to ``bottom_of_x(x)`` in each column."""
    xs = np.arange(w, dtype=np.float64)
    bottom = bottom_of_x(xs)
    rows = np.arange(h, dtype=np.float64)[:, None]
    return (rows >= top) & (rows <= bottom[None, :]) & np.isfinite(bottom)[None, :]


def test_an_asymmetric_lower_lip_gives_its_lowest_point_not_the_corners_midpoint() -> None:
    """A lower lip turned aside (its near half wider than its far half): the lowest point is at
    x 52, the corners' midpoint at 40. The estimate is the middle of the columns within a pixel
    of the lowest, which the turn squeezes on the far side (here 38-58 for a 9 px deep lip whose
    halves are 42 and 18 px wide): it lies within 0.4 of the way to the corners' midpoint."""
    x_low = 52.0

    def bottom(x):
        half = np.where(x < x_low, x_low - 10.0, 70.0 - x_low)   # the two halves' widths
        b = 30.0 + 9.0 * (1.0 - ((x - x_low) / half) ** 2)
        return np.where((x >= 10) & (x <= 70), b, np.nan)

    sel = _lip_mask(50, 80, 22.0, bottom)
    got = midline(sel, 0, 0, np.array([10.0, 30.0]), np.array([70.0, 30.0]))
    assert got is not None and abs(got - x_low) <= 0.4 * abs(40.0 - x_low), got
    assert got > 40.0


def test_a_flat_lip_bottom_gives_the_middle_of_its_flat_part() -> None:
    def bottom(x):
        b = np.where(x < 35, 30 + (x - 10) * 0.3, np.where(x > 55, 30 + (70 - x) * 0.3, 37.5))
        return np.where((x >= 10) & (x <= 70), b, np.nan)

    sel = _lip_mask(50, 80, 22.0, bottom)
    got = midline(sel, 0, 0, np.array([10.0, 30.0]), np.array([70.0, 30.0]))
    assert got is not None and abs(got - 45.0) <= 1.5, got


def test_the_depth_is_measured_below_the_corners_line_and_in_window_coordinates() -> None:
    """Corners at different heights (a slight roll) and a window origin off (0, 0): the lowest
    point below the corners' line, in the caller's coordinates. The lip's lowest image row lies at
    the lower corner's side (x 70); below the line the deepest point is the parabola's vertex
    (x 44), found within 2.5 px (the mask's rows step along the sloped line)."""
    x_low, wx0, wy0 = 44.0, 100, 200

    def bottom(x):
        line = 26.0 + (x - 10.0) * (8.0 / 60.0)            # 26 at x 10 -> 34 at x 70
        b = line + 9.0 * (1.0 - ((x - x_low) / 34.0) ** 2)
        return np.where((x >= 10) & (x <= 70), b, np.nan)

    sel = _lip_mask(50, 80, 18.0, bottom)
    got = midline(sel, wx0, wy0, np.array([10.0 + wx0, 26.0 + wy0]), np.array([70.0 + wx0, 34.0 + wy0]))
    assert got is not None and abs(got - (x_low + wx0)) <= 2.5, got


def test_no_lip_or_a_too_narrow_span_gives_none() -> None:
    empty = np.zeros((40, 80), bool)
    assert midline(empty, 0, 0, np.array([10.0, 30.0]), np.array([70.0, 30.0])) is None
    full = np.ones((40, 80), bool)
    assert midline(full, 0, 0, np.array([10.0, 30.0]), np.array([15.0, 30.0])) is None


def test_corners_beyond_the_window_are_cut_to_it() -> None:
    """A corner a few pixels outside the window's columns (the dark line carried it there) does
    not wrap the column slice around: the lowest point is still found inside."""
    def bottom(x):
        b = 30.0 + 9.0 * (1.0 - ((x - 40.0) / 40.0) ** 2)
        return np.where((x >= 0) & (x <= 79), b, np.nan)

    sel = _lip_mask(50, 80, 22.0, bottom)
    got = midline(sel, 0, 0, np.array([-4.0, 30.0]), np.array([84.0, 30.0]))
    assert got is not None and abs(got - 40.0) <= 1.5, got


def test_a_corner_drooping_into_a_crease_is_not_the_midline() -> None:
    """The lowest lip pixels at one corner (a drooping corner, a crease joined to the blob) lie
    outside the middle of the corners' span and are not taken."""
    def bottom(x):
        b = 30.0 + 5.0 * (1.0 - ((x - 40.0) / 30.0) ** 2)
        b = np.where(x > 64, 45.0, b)                       # the droop: far below the lip
        return np.where((x >= 10) & (x <= 70), b, np.nan)

    sel = _lip_mask(50, 80, 22.0, bottom)
    got = midline(sel, 0, 0, np.array([10.0, 30.0]), np.array([70.0, 30.0]))
    assert got is not None and abs(got - 40.0) <= 1.5, got


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(640, 480, seed=3)


def _turned(img: np.ndarray, cx: float, left_scale: float, right_scale: float) -> np.ndarray:
    """The image stretched sideways about the column ``cx`` by a different factor on each side:
    the mouth's near half wider than its far half, as on a turned head, with the midline and
    every row kept."""
    h, w = img.shape[:2]
    xs = np.arange(w, dtype=np.float32)
    src = np.where(xs < cx, cx + (xs - cx) / left_scale, cx + (xs - cx) / right_scale).astype(np.float32)
    mx = np.ascontiguousarray(np.broadcast_to(src, (h, w)))
    my = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR)


def test_on_a_turned_mouth_the_top_and_bottom_lie_nearer_the_midline_than_the_corners_midpoint(
        actor: SyntheticActor) -> None:
    """Closed and open, with and without a smile, turned either way: the top and bottom x are
    on average nearer the actor's midline than the corners' midpoint is (by a fifth at least;
    the centroid rule before gave 0.97 of the corners' error here)."""
    top_err, mid_err = [], []
    for params in ({}, {"mouth_open": 0.5}, {"mouth_smile": 0.6}, {"mouth_open": 0.5, "mouth_smile": 0.6}):
        img, truth = actor.render_params(params, 0)
        p = truth.points
        cx = p["mouth_top"][0]
        ipd = float(np.hypot(*np.subtract(p["pupil_l"], p["pupil_r"])))
        for ls, rs in ((1.1, 0.9), (0.9, 1.1)):
            turned = _turned(img, cx, ls, rs)
            r = Tracker(TrackerConfig(postprocess=False)).process(turned, 0.0)
            assert r.face is not None
            pts = MouthDetector().detect(turned, r.rois["mouth"], r.face)
            assert {"mouth_l", "mouth_r", "mouth_top", "mouth_bottom"} <= set(pts), (params, ls, rs)
            assert pts["mouth_top"].x == pts["mouth_bottom"].x
            top_err.append(abs(pts["mouth_top"].x - cx) / ipd)
            mid_err.append(abs(0.5 * (pts["mouth_l"].x + pts["mouth_r"].x) - cx) / ipd)
    assert np.mean(top_err) <= 0.8 * np.mean(mid_err), (np.round(top_err, 3), np.round(mid_err, 3))
