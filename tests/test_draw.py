"""The drawer changes pixels where the annotations are, and copes with empty or partial results."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.tracking.draw import draw_annotations
from server.tracking.processing import PostProcessor, ProcessingConfig
from server.tracking.processing.testing import make_face
from server.tracking.result import Marker, PointObs, TrackResult


def _result(w=640, h=480) -> TrackResult:
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    r = pp.process(make_face(width=w, height=h, ipd=w / 8, mouth_open=0.4))
    r.rois = {"eye_l": (int(w * 0.55), int(h * 0.4), int(w * 0.1), int(h * 0.06))}
    r.markers = [Marker(3, w * 0.8, h * 0.9)]
    return r


@pytest.mark.parametrize("size", [(640, 480), (320, 240)])
def test_draws_face_box_points_rois_markers_and_bars(size):
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    r = _result(w, h)
    draw_annotations(img, r)
    x, y, fw, fh = (int(round(v)) for v in r.face)
    assert img[y + fh // 2, x].any() and img[y, x + fw // 2].any()  # box edges
    for p in r.points.values():  # every point drawn at its position
        assert img[int(round(p.y)), int(round(p.x))].any()
    rx, ry, rw, rh = r.rois["eye_l"]
    assert img[ry + rh // 2, rx].any()
    m = r.markers[0]
    assert img[int(m.y) - 8:int(m.y) + 8, int(m.x) - 8:int(m.x) + 8].any()
    # the channel panel sits in the top-left corner, away from the face
    assert img[: h // 4, : w // 4].any()
    # and nothing far from any annotation is touched
    assert not img[h - 3:, :3].any()


def test_valid_and_held_points_look_different():
    a = np.zeros((100, 100, 3), np.uint8)
    b = a.copy()
    base = dict(t=0.0, width=100, height=100, state="tracking")
    draw_annotations(a, TrackResult(points={"pupil_l": PointObs(60, 60, 1.0, True)}, **base), channels=False)
    draw_annotations(b, TrackResult(points={"pupil_l": PointObs(60, 60, 0.3, False)}, **base), channels=False)
    assert a[60, 60].any() and not b[60, 60].any()  # valid: filled dot; held: hollow ring
    assert b[55:66, 55:66].any()


def test_flags_turn_layers_off():
    img = np.zeros((480, 640, 3), np.uint8)
    r = _result()
    draw_annotations(img, r, rois=False, points=False, channels=False, markers=False)
    p = r.points["mouth_l"]
    assert not img[int(round(p.y)), int(round(p.x))].any()
    assert not img[: 100, : 100].any()
    assert img.any()  # the face box is always drawn


def test_no_face_and_missing_points_do_not_crash():
    img = np.full((240, 320, 3), 50, np.uint8)
    lost = TrackResult(t=0.0, width=320, height=240)  # state face_lost, no channels
    draw_annotations(img, lost)
    assert (img != 50).any()  # panel + state text
    odd = TrackResult(t=0.0, width=320, height=240, face=(10, 10, 50, 50), state="tracking",
                      points={"pupil_l": PointObs(math.nan, 3.0), "mouth_l": PointObs(1e6, -1e6)},
                      channels={"mouth_open": None, "head_roll": math.inf, "gaze_x": 0.5},
                      markers=[Marker(1, math.nan, 0.0)])
    draw_annotations(img, odd)
    draw_annotations(np.zeros((4, 4, 3), np.uint8), odd)  # too small to annotate: no-op


def test_bad_image_is_a_clear_error():
    r = _result()
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        draw_annotations(np.zeros((480, 640), np.uint8), r)
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        draw_annotations(np.zeros((480, 640, 3), np.float32), r)


def test_a_tilted_heads_box_is_drawn_turned_with_the_head():
    img = np.zeros((480, 640, 3), np.uint8)
    box = (220.0, 140.0, 200.0, 200.0)
    turn = math.radians(30.0)  # the actor's left pupil lower: the head leans clockwise on screen
    draw_annotations(img, TrackResult(t=0.0, width=640, height=480, face=box, state="tracking", turn=turn),
                     channels=False)
    cx, cy = 320.0, 240.0
    # the midpoints of the turned box's edges are drawn; the upright box's corners are not
    half = 100.0
    for ex, ey in ((half, 0.0), (-half, 0.0), (0.0, half), (0.0, -half)):
        x = cx + ex * math.cos(turn) - ey * math.sin(turn)
        y = cy + ex * math.sin(turn) + ey * math.cos(turn)
        assert img[int(round(y)) - 1:int(round(y)) + 2, int(round(x)) - 1:int(round(x)) + 2].any(), (ex, ey)
    for x, y in ((220, 140), (419, 140), (220, 339), (419, 339)):
        assert not img[y - 2:y + 3, x - 2:x + 3].any()
    # the right edge's midpoint lies lower than the centre: turned clockwise, as the head is
    right = (cx + half * math.cos(turn), cy + half * math.sin(turn))
    assert right[1] > cy + 40
