"""Mouth detector against the synthetic actor's exact truth: opening, width, nose shadow, bad ROIs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.mouth import MouthDetector
from server.tracking.pipeline import Tracker


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(640, 480, seed=3)


def _detect(img: np.ndarray, draw=None) -> tuple[dict, tuple]:
    r = Tracker(TrackerConfig(postprocess=False)).process(img, 0.0)
    assert r.face is not None
    if draw is not None:
        draw(img, r.face)
    return MouthDetector().detect(img, r.rois["mouth"], r.face), r.face


def _ipd(truth) -> float:
    return float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))


@pytest.mark.parametrize("mouth_open", [0.0, 0.4, 0.8])
def test_outer_points_follow_the_truth(actor: SyntheticActor, mouth_open: float) -> None:
    img, truth = actor.render_params({"mouth_open": mouth_open}, 0)
    pts, _ = _detect(img)
    ipd = _ipd(truth)
    for name in ("mouth_l", "mouth_r", "mouth_top", "mouth_bottom"):
        p, t = pts[name], truth.points[name]
        assert np.hypot(p.x - t[0], p.y - t[1]) / ipd < 0.12, (name, mouth_open)
    # the detector reports no inner points (unreliable on real lips, see mouth.py)
    assert "mouth_inner_top" not in pts


def test_opening_and_width_are_monotonic(actor: SyntheticActor) -> None:
    gaps, widths = [], []
    for k, (o, w) in enumerate([(0.0, 0.0), (0.3, 0.0), (0.6, 0.0), (0.9, 0.0), (0.0, 0.5), (0.0, 1.0)]):
        img, truth = actor.render_params({"mouth_open": o, "mouth_wide": w}, k)
        pts, _ = _detect(img)
        ipd = _ipd(truth)
        gaps.append((pts["mouth_bottom"].y - pts["mouth_top"].y) / ipd)
        widths.append((pts["mouth_l"].x - pts["mouth_r"].x) / ipd)
    assert gaps[0] < gaps[1] < gaps[2] < gaps[3]
    assert widths[0] < widths[4] < widths[5]
    # the truth's outer gap grows by 0.5 IPD per unit of mouth_open
    assert gaps[3] - gaps[0] == pytest.approx(0.45, abs=0.12)


def test_nose_shadow_above_the_lips_is_rejected(actor: SyntheticActor) -> None:
    """Reddish-dark nostrils (narrow, above the mouth) must not pull the top point up."""
    img, truth = actor.render_params({}, 0)
    ipd = _ipd(truth)
    tx, ty = truth.points["mouth_top"]

    def nostrils(frame: np.ndarray, face: tuple) -> None:
        y = int(ty - 0.35 * ipd)
        for dx in (-0.18, 0.18):
            cv2.ellipse(frame, (int(tx + dx * ipd), y), (int(0.07 * ipd), int(0.04 * ipd)), 0, 0, 360,
                        (40, 45, 110), -1)

    pts, _ = _detect(img.copy(), nostrils)
    assert abs(pts["mouth_top"].y - ty) / ipd < 0.12


def test_a_whole_nose_base_shadow_above_the_lips_is_rejected(actor: SyntheticActor) -> None:
    """The nose base's shadow (both nostrils and the shade between them, ~0.22 of the face
    box wide) just above the upper lip must not join the lips and pull the top point up."""
    img, truth = actor.render_params({}, 0)
    ipd = _ipd(truth)
    tx, ty = truth.points["mouth_top"]

    def nose_base(frame: np.ndarray, face: tuple) -> None:
        hw = int(0.11 * face[2])
        y = int(ty - 0.3 * ipd)
        cv2.ellipse(frame, (int(tx), y), (hw, int(0.05 * ipd)), 0, 0, 360, (45, 50, 120), -1)

    pts, _ = _detect(img.copy(), nose_base)
    assert abs(pts["mouth_top"].y - ty) / ipd < 0.12


def test_a_tracked_mouth_narrowing_into_a_pucker_is_not_taken_for_a_nostril() -> None:
    """The synthetic actor's mouth sits high in the face box, as some real ones do (lp_d0's 0.03-0.045
    box widths above the proportions' centre); narrowed to a pucker, its lip blob is both narrower
    than NOSTRIL_W and higher than NOSTRIL_UP, i.e. nostril-like.  A fresh detector rejects it (the
    nostril rule is right not to know better); one that tracked the mouth there keeps it."""
    actor = SyntheticActor(640, 480, 30.0, seed=0)
    fresh = Tracker(TrackerConfig(postprocess=False))
    img, _ = actor.render_params({"mouth_wide": -0.4}, 0)
    assert "mouth_l" not in fresh.process(img, 0.0).points  # (the premise: nostril-like when untracked)
    tracker = Tracker(TrackerConfig(postprocess=False))
    widths = []
    for i, w in enumerate([0.0] * 5 + [-0.1, -0.2, -0.3, -0.4, -0.5] + [-0.5] * 5):
        img, truth = actor.render_params({"mouth_wide": w}, i)
        r = tracker.process(img, i / 30.0)
        assert "mouth_l" in r.points and "mouth_bottom" in r.points, (i, w)
        widths.append((r.points["mouth_l"].x - r.points["mouth_r"].x) / _ipd(truth))
    assert widths[-1] < widths[0] - 0.05  # it does narrow


def test_bad_rois_give_nothing(actor: SyntheticActor) -> None:
    img, _ = actor.render_params({}, 0)
    det = MouthDetector()
    assert det.detect(img, (10, 10, 5, 5), (0.0, 0.0, 20.0, 20.0)) == {}
    flat = np.full((200, 200, 3), 128, np.uint8)  # no colour contrast at all
    assert det.detect(flat, (20, 100, 160, 100), (20.0, 30.0, 160.0, 160.0)) == {}
    # a face box far from the ROI: the window is empty, not an exception
    assert det.detect(img, (0, 0, 40, 40), (600.0, 400.0, 300.0, 300.0)) == {}
    # a ROI reaching beyond the image (a caller's, not select_rois'): cut to it, not an exception
    assert det.detect(img, (590, 328, 215, 289), (464.4, 311.5, 289.6, 322.3)) == {}
    h, w = img.shape[:2]
    for box in ((w - 150.0, h - 150.0, 300.0, 300.0), (-100.0, -100.0, 300.0, 300.0)):
        assert isinstance(det.detect(img, (int(box[0]), int(box[1]), 400, 400), box), dict)


@pytest.mark.parametrize("mouth_open", [0.6, 1.0])
def test_teeth_and_tongue_are_mouth_interior(actor: SyntheticActor, mouth_open: float) -> None:
    """A wide-open mouth with upper teeth under the upper lip and a red tongue filling the middle.

    The teeth (bright, low chroma) split the upper lip off the lip blob and lie far from the
    middle line; the top must still be the upper lip's outer edge, not the teeth or the
    teeth->tongue edge (0.2 IPD too low before the teeth counted as interior).
    """
    img, truth = actor.render_params({"mouth_open": mouth_open}, 0)
    p = truth.points
    ipd = _ipd(truth)
    it, ib = p["mouth_inner_top"], p["mouth_inner_bottom"]
    cx = 0.5 * (p["mouth_l"][0] + p["mouth_r"][0])
    hw = 0.3 * (p["mouth_l"][0] - p["mouth_r"][0])
    gap = ib[1] - it[1]

    def teeth_and_tongue(frame: np.ndarray, face: tuple) -> None:
        cv2.ellipse(frame, (int(cx), int(0.5 * (it[1] + ib[1]))), (int(hw), int(0.45 * gap)), 0, 0, 360,
                    (95, 90, 200), -1)
        cv2.rectangle(frame, (int(cx - hw), int(it[1])), (int(cx + hw), int(it[1] + 0.25 * gap)),
                      (225, 232, 235), -1)

    pts, _ = _detect(img.copy(), teeth_and_tongue)
    for name in ("mouth_top", "mouth_bottom"):
        assert abs(pts[name].y - p[name][1]) / ipd < 0.08, name


def _contrast(img: np.ndarray, factor: float, pivot: float = 128.0) -> np.ndarray:
    """``pivot + factor * (img - pivot)``: a washed-out (flared, low contrast) camera image."""
    lut = np.clip(np.round(pivot + factor * (np.arange(256.0) - pivot)), 0, 255).astype(np.uint8)
    return cv2.LUT(img, lut)


@pytest.mark.parametrize("factor", [0.5, 0.35])
@pytest.mark.parametrize("mouth_open", [0.0, 0.4, 0.8])
def test_reduced_contrast_still_finds_the_lips(actor: SyntheticActor, factor: float, mouth_open: float) -> None:
    """A lifted black level (contrast reduced about mid-grey) is no lip colour and no shading:
    the outer points stay near the truth (the face box from the untransformed frame, so only
    the mouth detector is judged).  With eq. 9 on the raw levels (before the black level was
    subtracted) the open mouth's top / bottom went 0.14 IPD off at factor 0.5."""
    img, truth = actor.render_params({"mouth_open": mouth_open}, 0)
    r = Tracker(TrackerConfig(postprocess=False)).process(img, 0.0)
    assert r.face is not None
    pts = MouthDetector().detect(_contrast(img, factor), r.rois["mouth"], r.face)
    ipd = _ipd(truth)
    for name in ("mouth_l", "mouth_r", "mouth_top", "mouth_bottom"):
        p, t = pts[name], truth.points[name]
        assert np.hypot(p.x - t[0], p.y - t[1]) / ipd < 0.12, (name, factor, mouth_open)
