"""The pupil detector does not depend on the camera's exposure (``EXPOSURE_LEVEL`` in pupils.py).

The rating's darkness (255 - grey, squared in the vertical refinement) and the eye's contrast
(its confidence) used to change with a plain gain: the same synthetic face at x 0.45 read at
confidence 0.78 instead of 1.0, and its pupils moved by 0.05 px.  The eye ROI is now brought to
a fixed bright level first, through a level low-passed over frames.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from server.tracking import pupils as P
from server.tracking.pupils import PupilDetector
from server.tracking.rois import select_rois
from test_tracking_pupils_pair import BOX, _face, _truth


def _moving(k: int) -> dict[str, tuple[float, float]]:
    return {s: (x + 0.7 * math.sin(k), y + 0.5 * math.cos(k)) for s, (x, y) in _truth().items()}


def _track(gain: float, frames: int = 20) -> tuple[dict, PupilDetector]:
    det, rois = PupilDetector(), select_rois(BOX, 440, 440)
    out: dict = {}
    for k in range(frames):
        out = det.detect_pair(cv2.convertScaleAbs(_face(_moving(k)), alpha=gain), rois, BOX)
    return out, det


@pytest.mark.parametrize("gain", [0.45, 0.6, 1.3])
def test_a_dimmer_or_brighter_camera_gives_the_same_pupils_and_confidence(gain: float) -> None:
    ref, _ = _track(1.0)
    out, _ = _track(gain)
    for side in ("r", "l"):
        assert ref[side].pupil is not None and out[side].pupil is not None
        assert math.dist(out[side].pupil, ref[side].pupil) < 0.03
        assert out[side].conf == pytest.approx(ref[side].conf, abs=0.02)
        assert out[side].valid == ref[side].valid
    truth = _moving(19)
    assert all(math.dist(out[s].pupil, truth[s]) < 0.15 for s in ("r", "l"))


def test_the_level_follows_an_exposure_change_over_frames_not_within_one() -> None:
    rois = select_rois(BOX, 440, 440)
    _, det = _track(1.0, frames=30)
    settled = dict(det._level)
    assert all(v > 0 for v in settled.values()) and len(settled) == 2
    dim = cv2.convertScaleAbs(_face(_moving(30)), alpha=0.6)
    det.detect_pair(dim, rois, BOX)
    for key, v in det._level.items():  # one frame moves the level by EXPOSURE_ALPHA of the step
        assert v == pytest.approx(settled[key] + P.EXPOSURE_ALPHA * (0.6 * settled[key] - settled[key]), rel=0.03)
    for k in range(31, 90):
        det.detect_pair(cv2.convertScaleAbs(_face(_moving(k)), alpha=0.6), rois, BOX)
    for key, v in det._level.items():  # ... and 60 frames all of it
        assert v == pytest.approx(0.6 * settled[key], rel=0.03)
    det.reset()
    assert det._level == {}


def test_percentile_u8_is_numpys() -> None:
    rng = np.random.default_rng(3)
    for shape in ((1, 1), (1, 2), (7, 5), (40, 48), (37, 51)):
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        for q in (0.0, 10.0, 50.0, 75.0, 90.0, 100.0):
            assert P.percentile_u8(img, q) == float(np.percentile(img, q))


def test_the_gain_is_capped_and_the_frame_is_not_written() -> None:
    det = PupilDetector()
    black = np.zeros((40, 48), np.uint8)
    assert det._exposure_gain(black, True) == P.EXPOSURE_GAIN_MAX
    white = np.full((40, 48), 255, np.uint8)
    assert det._exposure_gain(white, False) == pytest.approx(P.EXPOSURE_LEVEL / 255.0)
    frame = cv2.convertScaleAbs(_face(_truth()), alpha=0.5)
    before = frame.copy()
    det.detect_pair(frame, select_rois(BOX, 440, 440), BOX)
    np.testing.assert_array_equal(frame, before)
