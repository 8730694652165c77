"""Mouth detector state over frames (synthetic truth): the search window follows the mouth when the face
box lags a fast head turn; the top / bottom are rate limited against one-frame wrong edges."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.mouth import MouthDetector
from server.tracking.pipeline import Tracker
from server.tracking.rois import select_rois


@pytest.fixture(scope="module")
def scene() -> tuple[np.ndarray, dict, tuple, float]:
    img, truth = SyntheticActor(640, 480, seed=3).render_params({}, 0)
    box = Tracker(TrackerConfig(postprocess=False)).process(img, 0.0).face
    assert box is not None
    ipd = float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))
    return img, truth.points, box, ipd


def _corner_err(det: MouthDetector, scene, lag: float) -> float:
    """mouth_r's x error (IPD) with the face box lagging ``lag`` box widths to the image right."""
    img, truth, box, ipd = scene
    b = (box[0] + lag * box[2], box[1], box[2], box[3])
    pts = det.detect(img, select_rois(b, img.shape[1], img.shape[0])["mouth"], b)
    return (pts["mouth_r"].x - truth["mouth_r"][0]) / ipd


def test_a_lagging_box_cuts_the_mouth_without_history(scene) -> None:
    assert _corner_err(MouthDetector(), scene, 0.0) == pytest.approx(0.0, abs=0.05)
    assert _corner_err(MouthDetector(), scene, 0.16) > 0.07  # the window's border cuts the corner


def test_the_window_follows_the_mouth_while_the_box_lags(scene) -> None:
    det = MouthDetector()
    for lag in (0.0, 0.04, 0.08, 0.12, 0.16):
        _corner_err(det, scene, lag)
    # the last mouth was at the window's border: the window is centred on it now
    assert abs(_corner_err(det, scene, 0.16)) < 0.04


def _shifted(img: np.ndarray, dx: float) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, 0]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REPLICATE)


def test_the_following_window_still_covers_the_box_expectation(scene) -> None:
    """The face moved left ahead of the box (the window followed the lagging mouth), then fast
    right again with the box in sync: the window spans both the last mouth and the box's
    expectation, so the far corner is not cut (as a fresh detector finds it)."""
    img, truth, box, ipd = scene
    w = box[2]
    det = MouthDetector()
    a = _shifted(img, -0.15 * w)       # the face 0.15 W left of the (lagging) box
    det.detect(a, select_rois(box, 640, 480)["mouth"], box)
    assert det._last is not None
    b = _shifted(img, 0.01 * w)        # and back right, the box in sync
    bb = (box[0] + 0.01 * w, box[1], box[2], box[3])
    roi = select_rois(bb, 640, 480)["mouth"]
    followed = det.detect(b, roi, bb)["mouth_l"].x
    fresh = MouthDetector().detect(b, roi, bb)["mouth_l"].x
    assert abs(followed - fresh) / ipd < 0.03


def test_follow_is_bounded_and_resettable(scene) -> None:
    det = MouthDetector()
    _corner_err(det, scene, 0.0)
    # a box far from the last mouth (another face, a re-detection): the proportions win
    img, truth, box, ipd = scene
    far = (box[0] + 0.5 * box[2], box[1], box[2], box[3])
    fresh = MouthDetector().detect(img, select_rois(far, 640, 480)["mouth"], far)
    assert det.detect(img, select_rois(far, 640, 480)["mouth"], far) == fresh
    det.reset()
    assert det._last is None


def _bottom_err(det: MouthDetector, img: np.ndarray, truth: dict, box: tuple, ipd: float) -> float:
    pts = det.detect(img, select_rois(box, img.shape[1], img.shape[0])["mouth"], box)
    return (pts["mouth_bottom"].y - truth["mouth_bottom"][1]) / ipd


def test_a_red_chin_patch_joined_to_the_lips_is_not_the_lower_lip(scene) -> None:
    """A red chin patch joined to the lip blob: the lower lip is at most LOWER_LIP_MAX thick below
    the line between the lips, so the bottom stays on the lip even without history (0.68 IPD low
    before the interior rows needed lip below them, 0.355 before the bound)."""
    img, truth, box, ipd = scene
    bx, by = truth["mouth_bottom"]
    chin = img.copy()
    cv2.ellipse(chin, (int(bx), int(by + 0.25 * ipd)), (int(0.2 * ipd), int(0.22 * ipd)), 0, 0, 360,
                (80, 62, 178), -1)
    assert abs(_bottom_err(MouthDetector(), chin, truth, box, ipd)) < 0.1


def test_a_one_frame_jump_of_the_bottom_is_rate_limited(scene) -> None:
    """After a good frame the bottom (and top) move by at most MAX_STEP (W) against the corners'
    line, however far this frame's edge jumped."""
    from server.tracking.mouth import MAX_STEP, PointObs
    img, truth, box, ipd = scene
    det = MouthDetector()
    good = det.detect(img, select_rois(box, 640, 480)["mouth"], box)
    assert abs(good["mouth_bottom"].y - truth["mouth_bottom"][1]) / ipd < 0.05
    fw = box[2]
    jumped = dict(good)
    b, t = good["mouth_bottom"], good["mouth_top"]
    jumped["mouth_bottom"] = PointObs(b.x, b.y + 0.4 * fw, b.conf)
    jumped["mouth_top"] = PointObs(t.x, t.y - 0.3 * fw, t.conf)
    out = det._rate_limit(jumped, fw)
    assert out["mouth_bottom"].y - b.y == pytest.approx(MAX_STEP * fw, abs=1e-6 * fw)
    assert t.y - out["mouth_top"].y == pytest.approx(MAX_STEP * fw, abs=1e-6 * fw)


def test_a_real_opening_is_followed_frame_by_frame() -> None:
    """The synthetic jaw opening 0.1 IPD per frame stays within the step limit: tracked as is."""
    actor = SyntheticActor(640, 480, seed=3)
    det = MouthDetector()
    tracker = Tracker(TrackerConfig(postprocess=False))
    for k, o in enumerate((0.0, 0.2, 0.4, 0.6, 0.8)):
        img, truth = actor.render_params({"mouth_open": o}, k)
        r = tracker.process(img, k / 25.0)
        assert r.face is not None
        pts = det.detect(img, r.rois["mouth"], r.face)
        ipd = float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))
        for name in ("mouth_top", "mouth_bottom"):
            assert abs(pts[name].y - truth.points[name][1]) / ipd < 0.12, (o, name)
