"""Relative positions (face-aligned frame) and the gaze sign convention."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.tracking.processing import face_frame, relative_positions
from server.tracking.processing.gaze import gaze_from_corners, raw_gaze
from server.tracking.processing.testing import make_face
from server.tracking.result import PointObs


def _rel(raw):
    return relative_positions(raw.points)


@settings(max_examples=60, deadline=None)
@given(cx=st.floats(100, 540), cy=st.floats(100, 380), ipd=st.floats(20, 200), roll=st.floats(-40, 40))
def test_relative_positions_invariant_to_translation_scale_and_roll(cx, cy, ipd, roll):
    ref = _rel(make_face(mouth_open=0.3, brow_l=0.5, gaze=-0.2))
    got = _rel(make_face(cx=cx, cy=cy, ipd=ipd, roll_deg=roll, mouth_open=0.3, brow_l=0.5, gaze=-0.2))
    assert set(got) == set(ref)
    for name in ref:
        np.testing.assert_allclose(got[name], ref[name], atol=1e-9)


def test_face_frame_axes_and_roll_sign():
    raw = make_face(roll_deg=10.0)
    f = face_frame(raw.points)
    assert f.source == "pupils" and f.roll_deg == pytest.approx(10.0)
    # positive roll = actor's left pupil lower in the image
    assert raw.points["pupil_l"].y > raw.points["pupil_r"].y
    assert f.to_face(raw.points["pupil_l"].x, raw.points["pupil_l"].y) == pytest.approx((0.5, 0.0))
    # v points down the face: the mouth has v > 0, the brows v < 0
    rel = _rel(raw)
    assert rel["mouth_top"][1] > 0 > rel["brow_l_mid"][1]
    x, y = f.to_image(*rel["mouth_l"])
    assert (x, y) == pytest.approx((raw.points["mouth_l"].x, raw.points["mouth_l"].y))


def test_face_frame_falls_back_to_eye_corners():
    raw = make_face(roll_deg=-5.0, drop=("pupil_l",))
    f = face_frame(raw.points)
    assert f is not None and f.source == "eye_corners" and f.roll_deg == pytest.approx(-5.0, abs=1e-6)
    assert face_frame({"pupil_l": PointObs(1.0, 1.0)}) is None
    assert face_frame({"pupil_l": PointObs(5.0, 5.0), "pupil_r": PointObs(5.0, 5.0)}) is None  # zero IPD


def test_gaze_sign_convention():
    # +1 = towards the actor's left = image right (unmirrored): pupil at the image-right corner
    assert gaze_from_corners((10.0, 0.0), (0.0, 0.0), (10.0, 0.0)) == pytest.approx(1.0)
    assert gaze_from_corners((0.0, 0.0), (0.0, 0.0), (10.0, 0.0)) == pytest.approx(-1.0)
    assert gaze_from_corners((5.0, 3.0), (0.0, 0.0), (10.0, 0.0)) == pytest.approx(0.0)
    raw = make_face(gaze=0.4)
    pts = {k: (p.x, p.y) for k, p in raw.points.items()}
    f = face_frame(raw.points)
    neutral = {k: (p.x, p.y) for k, p in make_face().points.items()}
    for side in ("l", "r"):
        # looking towards image right moves both pupils to larger x and raises the gaze value
        assert pts[f"pupil_{side}"][0] > neutral[f"pupil_{side}"][0]
        assert raw_gaze(side, pts, {}, f) > raw_gaze(side, neutral, {}, face_frame(make_face().points))


def test_gaze_from_eye_roi_when_corners_are_missing():
    raw = make_face(drop=("eye_l_inner", "eye_l_outer"))
    p = raw.points["pupil_l"]
    f = face_frame(raw.points)
    pts = {k: (q.x, q.y) for k, q in raw.points.items()}
    roi_centred = {"eye_l": (int(p.x) - 30, int(p.y) - 20, 60, 40)}
    g = raw_gaze("l", pts, roi_centred, f)
    assert g == pytest.approx((p.x - (int(p.x) - 30 + 30)) / (0.437 / 2 * f.ipd), abs=1e-9)
    roi_left = {"eye_l": (int(p.x) - 40, int(p.y) - 20, 60, 40)}  # eye centre left of the pupil
    assert raw_gaze("l", pts, roi_left, f) > 0.3
    assert raw_gaze("l", pts, {}, f) is None
    assert math.isfinite(raw_gaze("r", pts, {}, f))  # the other eye still has corners
