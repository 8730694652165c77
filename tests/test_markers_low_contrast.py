"""Marker colours measured above the frame's lifted black level (low contrast, flare)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.frames import black_level
from server.tracking.markers import MarkerTracker, load_profile, profile_from_sample
from server.tracking.markers import colour
from server.tracking.markers.colour import NOMINAL_BLACK, lifted_black, roi_hsv


def _low_contrast(frame: np.ndarray, k: float = 0.5) -> np.ndarray:
    """Contrast scaled by ``k`` about mid-grey (the robustness bench's ``contrast0.5``)."""
    return cv2.convertScaleAbs(frame, alpha=k, beta=128.0 * (1.0 - k))


#: the synthetic stickers (BGR 210, 100, 20) are more saturated than the real clips' painted ones,
#: which contrast0.5 already loses: at 0.35 the preset loses the synthetic ones too
SYNTH_K = 0.35


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(markers="blue", seed=3)


def test_black_level_is_the_darkest_sampled_value() -> None:
    f = np.full((64, 64, 3), 200, np.uint8)
    f[8, 16] = (90, 40, 120)          # on the sampling lattice (every 8th row and column)
    f[9, 17] = (0, 0, 0)              # off it: not seen
    assert black_level(f) == 40
    assert black_level(_low_contrast(np.zeros((16, 16, 3), np.uint8))) == 64


def test_normal_black_changes_nothing() -> None:
    rng = np.random.default_rng(1)
    roi = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for black in (0, 5, NOMINAL_BLACK):
        assert lifted_black(black) == 0
        assert np.array_equal(roi_hsv(roi, black), cv2.cvtColor(roi, cv2.COLOR_BGR2HSV))


def test_lifted_black_restores_a_stickers_saturation() -> None:
    sticker = np.array([[[200, 90, 40]]], np.uint8)        # a blue sticker, BGR
    s0 = int(cv2.cvtColor(sticker, cv2.COLOR_BGR2HSV)[0, 0, 1])
    low = _low_contrast(sticker)
    s_plain = int(cv2.cvtColor(low, cv2.COLOR_BGR2HSV)[0, 0, 1])
    s_above = int(roi_hsv(low, 64)[0, 0, 1])
    blue = load_profile("blue").colors[0]
    assert s_plain < blue.lo[1] <= s_above                  # lost without the correction, kept with it
    assert abs(s_above - s0) < 0.35 * s0                     # most of the saturation is back


def test_preset_finds_every_marker_at_low_contrast(actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("blue"))
    n = 0
    for i in range(0, len(actor), 15):
        frame, truth = actor.render(i)
        det = tracker.detect(_low_contrast(frame, SYNTH_K), truth.face_box)
        assert set(det.points) == set(truth.markers), (i, sorted(det.points))
        for name, (x, y) in truth.markers.items():
            assert math.hypot(det.points[name].x - x, det.points[name].y - y) < 1.0, (i, name)
        n += 1
    assert n >= 5


def test_without_the_correction_low_contrast_loses_markers(actor: SyntheticActor,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The case above does not pass by accident: with the black left in, the preset loses stickers."""
    monkeypatch.setattr(colour, "lifted_black", lambda black: 0)
    tracker = MarkerTracker(load_profile("blue"))
    frame, truth = actor.render(0)
    det = tracker.detect(_low_contrast(frame, SYNTH_K), truth.face_box)
    assert len(det.points) < len(truth.markers)


def test_sample_on_a_low_contrast_frame_tracks_it(actor: SyntheticActor) -> None:
    frame, truth = actor.render(0)
    low = _low_contrast(frame, SYNTH_K)
    x, y = truth.markers["brow_r_mid"]
    prof = profile_from_sample(low, int(round(x)), int(round(y)))
    tracker = MarkerTracker(prof)
    for i in range(0, len(actor), 30):
        frame, truth = actor.render(i)
        det = tracker.detect(_low_contrast(frame, SYNTH_K), truth.face_box)
        assert set(det.points) == set(truth.markers), (i, sorted(det.points))
