"""The mouth without lip colour (a monochrome camera, lips as pale as the skin): the corners
from the dark mouth line alone, against the synthetic actor's exact truth."""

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


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)


def _ipd(truth) -> float:
    return float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))


def _detect(img: np.ndarray) -> dict:
    r = Tracker(TrackerConfig(postprocess=False)).process(img, 0.0)
    assert r.face is not None
    return MouthDetector().detect(img, r.rois["mouth"], r.face)


@pytest.mark.parametrize("params", [{}, {"mouth_open": 0.4}, {"mouth_wide": 1.0}])
def test_grey_mouth_gives_the_corners_only(actor: SyntheticActor, params: dict) -> None:
    img, truth = actor.render_params(params, 0)
    pts = _detect(_grey(img))
    ipd = _ipd(truth)
    assert set(pts) == {"mouth_l", "mouth_r"}  # top / bottom need the lip colour: not invented
    for name in ("mouth_l", "mouth_r"):
        p, t = pts[name], truth.points[name]
        assert np.hypot(p.x - t[0], p.y - t[1]) / ipd < 0.08, (name, params)
    # less sure than a colour mouth of the same face
    colour = _detect(img)
    assert 0.0 < pts["mouth_l"].conf < colour["mouth_l"].conf


def test_grey_corners_follow_the_width(actor: SyntheticActor) -> None:
    widths = []
    for k, w in enumerate((0.0, 0.5, 1.0)):
        img, truth = actor.render_params({"mouth_wide": w}, k)
        pts = _detect(_grey(img))
        widths.append((pts["mouth_l"].x - pts["mouth_r"].x) / _ipd(truth))
    assert widths[0] < widths[1] < widths[2]


def test_colour_mouth_keeps_all_four_points(actor: SyntheticActor) -> None:
    img, _ = actor.render_params({}, 0)
    assert {"mouth_l", "mouth_r", "mouth_top", "mouth_bottom"} <= set(_detect(img))


def test_no_mouth_line_gives_no_mouth(actor: SyntheticActor) -> None:
    """A grey face whose mouth is painted over with skin: no line, so no corners (not a guess)."""
    img, truth = actor.render_params({}, 0)
    ipd = _ipd(truth)
    t = truth.points
    cx = int(round(0.5 * (t["mouth_l"][0] + t["mouth_r"][0])))
    cy = int(round(0.5 * (t["mouth_top"][1] + t["mouth_bottom"][1])))
    skin = img[int(cy - 0.5 * ipd), cx].tolist()
    cv2.ellipse(img, (cx, cy), (int(0.45 * ipd), int(0.3 * ipd)), 0, 0, 360, skin, -1)
    assert _detect(_grey(img)) == {}


def test_a_grey_stream_gives_mouth_wide_but_no_mouth_open(actor: SyntheticActor) -> None:
    img, _ = actor.render_params({}, 0)
    grey = _grey(img)
    tracker = Tracker(TrackerConfig())
    for i in range(5):
        res = tracker.process(grey, i / 30.0)
    assert res.channels["mouth_wide"] is not None
    assert res.channels["mouth_open"] is None  # no top / bottom: reported missing
    assert res.points.get("mouth_top") is None and res.points.get("mouth_bottom") is None
    assert res.points["mouth_l"].valid and res.points["mouth_r"].valid
