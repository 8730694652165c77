"""Brow point placement along the eye line: the mid point does not wander with one end's
pick or with gaze, the ends are pulled toward the population positions, roll is followed;
the outer point lies on the band's lower edge (0.05 IPD below the centre of a 0.1 IPD band)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from server.tracking.brows import BROW_HALF, INNER_AT, MID_LIFT, OUTER_AT, BrowDetector
from server.tracking.result import PointObs

W = H = 400
IPD = 120.0
FACE = (80.0, 100.0, 240.0, 240.0)
EYE_Y = 220.0


def _pupils(dx: float = 0.0) -> dict[str, PointObs]:
    return {"pupil_l": PointObs(260.0 + dx, EYE_Y, 1.0), "pupil_r": PointObs(140.0 + dx, EYE_Y, 1.0)}


def _corners() -> dict[str, PointObs]:
    """Head-fixed eye-model corners centred on the resting pupils (0.44 IPD wide)."""
    h = 0.22 * IPD
    return {"eye_l_inner": PointObs(260.0 - h, EYE_Y, 0.5), "eye_l_outer": PointObs(260.0 + h, EYE_Y, 0.5),
            "eye_r_inner": PointObs(140.0 + h, EYE_Y, 0.5), "eye_r_outer": PointObs(140.0 - h, EYE_Y, 0.5)}


def _face(inner: float = 0.28, outer: float = 0.38, up: float = 0.30, roll_deg: float = 0.0) -> np.ndarray:
    """Skin with one dark brow band per side from ``inner`` IPD nose-side to ``outer`` IPD
    outward of the eye centre, ``up`` IPD above it; the image rotated by ``roll_deg`` about
    the point between the eyes."""
    k = 8
    big = np.full((H * k, W * k), 180, np.uint8)
    for cx, osg in ((140.0, -1.0), (260.0, 1.0)):
        xa, xb = cx - osg * inner * IPD, cx + osg * outer * IPD
        cy = EYE_Y - up * IPD
        cv2.rectangle(big, (int(min(xa, xb) * k), int((cy - 0.05 * IPD) * k)),
                      (int(max(xa, xb) * k), int((cy + 0.05 * IPD) * k)), 70, -1)
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    if roll_deg:
        m = cv2.getRotationMatrix2D((200.0, EYE_Y), roll_deg, 1.0)
        img = cv2.warpAffine(img, m, (W, H), borderMode=cv2.BORDER_REPLICATE)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def _along(out: dict[str, PointObs], name: str, cx: float) -> float:
    """Outward distance (IPD) of a brow point from the eye centre at ``cx`` (no roll)."""
    osg = 1.0 if "_l_" in name else -1.0
    return osg * (out[name].x - cx) / IPD


def test_ends_are_pulled_half_way_to_the_population_positions() -> None:
    pts = {**_pupils(), **_corners()}
    out = BrowDetector().detect(_face(inner=0.18, outer=0.48), {}, pts, FACE)
    for side, cx in (("l", 260.0), ("r", 140.0)):
        d_in = _along(out, f"brow_{side}_inner", cx)
        d_out = _along(out, f"brow_{side}_outer", cx)
        # measured -0.18 / 0.48 -> half-way to -0.28 / 0.38, within a few pixels
        assert abs(d_in - 0.5 * (-0.18 + INNER_AT)) < 0.04, (side, d_in)
        assert abs(d_out - 0.5 * (0.48 + OUTER_AT)) < 0.04, (side, d_out)
        assert d_in < _along(out, f"brow_{side}_mid", cx) < d_out
        # centre line; mid lifted MID_LIFT half thicknesses above it; tail's lower edge
        for k, up in (("inner", 0.30), ("mid", 0.30 + MID_LIFT * BROW_HALF), ("outer", 0.25)):
            assert abs((EYE_Y - out[f"brow_{side}_{k}"].y) / IPD - up) < 0.03, (k, out)


def test_mid_moves_less_than_a_shortened_tail() -> None:
    pts = {**_pupils(), **_corners()}
    full = BrowDetector().detect(_face(outer=0.40), {}, pts, FACE)
    short = BrowDetector().detect(_face(outer=0.28), {}, pts, FACE)  # sparse tail not seen
    for side, cx in (("l", 260.0), ("r", 140.0)):
        shift = _along(full, f"brow_{side}_mid", cx) - _along(short, f"brow_{side}_mid", cx)
        assert 0.0 <= shift < 0.5 * 0.12, (side, shift)


def test_gaze_moves_the_brow_points_half_as_much_as_the_pupils() -> None:
    img = _face()
    rest = BrowDetector().detect(img, {}, {**_pupils(), **_corners()}, FACE)
    aside = BrowDetector().detect(img, {}, {**_pupils(0.12 * IPD), **_corners()}, FACE)
    for name in ("brow_l_mid", "brow_r_mid", "brow_l_inner", "brow_r_outer"):
        dx = (aside[name].x - rest[name].x) / IPD
        assert abs(dx) < 0.5 * 0.12 + 0.02, (name, dx)
        assert abs(aside[name].y - rest[name].y) < 0.02 * IPD


def test_roll_follows_the_eye_line() -> None:
    roll = 12.0
    img = _face(roll_deg=roll)
    # rotate the pupils / corners with the image (cv2 positive angle = counter-clockwise)
    m = cv2.getRotationMatrix2D((200.0, EYE_Y), roll, 1.0)
    pts = {k: PointObs(*(m @ np.array([p.x, p.y, 1.0])), p.conf) for k, p in {**_pupils(), **_corners()}.items()}
    out = BrowDetector().detect(img, {}, pts, FACE)
    inv = cv2.invertAffineTransform(m)
    for side, cx in (("l", 260.0), ("r", 140.0)):
        for k, up in (("inner", 0.30), ("mid", 0.30), ("outer", 0.25)):
            p = out[f"brow_{side}_{k}"]
            x, y = inv @ np.array([p.x, p.y, 1.0])
            assert abs((EYE_Y - y) / IPD - up) < 0.04, (side, k, y)
        # the mid's upright x as without roll (not shifted by height x sin(roll) ~ 0.06 IPD)
        x, _ = inv @ np.array([out[f"brow_{side}_mid"].x, out[f"brow_{side}_mid"].y, 1.0])
        d_mid = (1.0 if side == "l" else -1.0) * (x - cx) / IPD
        expect = INNER_AT + 0.64 * (OUTER_AT - INNER_AT)
        assert abs(d_mid - expect) < 0.04, (side, d_mid, expect, math.sin(math.radians(roll)) * 0.3)
