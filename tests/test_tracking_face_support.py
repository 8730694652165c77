"""FaceTracker.update(support=...): an external observation (the colour markers) keeps the face over Haar misses."""

from __future__ import annotations

import cv2
import numpy as np

from server.sources.synthetic import SyntheticActor
from server.tracking.face import FaceTracker

FPS = 30.0


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _tracked() -> tuple[FaceTracker, np.ndarray]:
    actor = SyntheticActor(640, 480, FPS, seed=2)
    ft = FaceTracker()
    img = None
    for i in range(10):
        img, _ = actor.render_params({}, i)
        assert ft.update(_gray(img), i / FPS) is not None
    assert img is not None
    return ft, np.full_like(_gray(img), 120)  # a blank frame: Haar misses


def test_support_keeps_the_face_beyond_the_hold_and_moves_the_box() -> None:
    ft, blank = _tracked()
    seen: list[tuple[float, float, float, float]] = []

    def support(pred: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        seen.append(pred)
        x, y, w, h = pred
        return (x + 3.0, y, w, h)  # the markers moved 3 px right per frame

    x_start = ft._stab.box[0]
    frames = int(3 * ft.cfg.hold_s * FPS) + 5  # far beyond the hold
    for k in range(frames):
        obs = ft.update(blank, (10 + k) / FPS, support)
        assert obs is not None and obs.supported and not obs.detected
    assert len(seen) == frames and ft.supported == frames
    assert ft._stab.box[0] > x_start + 1.5 * frames  # the box follows (behind only by its filter)
    # the support stops (markers gone): the usual hold, then the face is lost
    lost_at = None
    for k in range(frames, frames + 30):
        if ft.update(blank, (10 + k) / FPS, lambda pred: None) is None:
            lost_at = k - frames
            break
    assert lost_at is not None and lost_at <= ft.cfg.hold_s * FPS + 1


def test_without_support_a_miss_is_held_then_lost() -> None:
    ft, blank = _tracked()
    results = [ft.update(blank, (10 + k) / FPS) for k in range(20)]
    assert results[0] is not None and not results[0].supported
    assert results[-1] is None
    assert ft.supported == 0


def test_support_is_not_asked_while_haar_finds_the_face() -> None:
    actor = SyntheticActor(640, 480, FPS, seed=2)
    ft = FaceTracker()
    calls = []
    for i in range(8):
        img, _ = actor.render_params({}, i)
        obs = ft.update(_gray(img), i / FPS, lambda pred: calls.append(pred))
        assert obs is not None and obs.detected
    assert calls == []
