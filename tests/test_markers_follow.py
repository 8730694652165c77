"""MarkerTracker.follow: the markers' rigid motion carries the face box (synthetic actor, exact truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.markers import MarkerTracker, load_profile
from server.tracking.markers.tracker import similarity_fit


@pytest.fixture(scope="module")
def blue_actor() -> SyntheticActor:
    return SyntheticActor(markers="blue", seed=5)


def _centre(b: tuple[float, float, float, float]) -> np.ndarray:
    return np.array([b[0] + b[2] / 2, b[1] + b[3] / 2])


def test_similarity_fit_recovers_a_known_motion() -> None:
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 200, (7, 2))
    a = math.radians(9.0)
    r = 1.07 * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = src @ r.T + np.array([12.0, -5.0])
    fit = similarity_fit(src, dst)
    assert fit is not None
    assert fit.scale == pytest.approx(1.07) and fit.rotation == pytest.approx(a)
    assert fit.shift == pytest.approx((12.0, -5.0)) and fit.rms < 1e-9
    assert np.allclose(fit.apply(src), dst)
    assert similarity_fit(src[:1], dst[:1]) is None               # one point: no fit
    assert similarity_fit(np.zeros((3, 2)), dst[:3]) is None       # degenerate


def test_follow_moves_the_box_with_the_head(blue_actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("blue"))
    errs = []
    for i in range(0, len(blue_actor) - 1, 3):
        frame, truth = blue_actor.render(i)
        tracker.detect(frame, truth.face_box)
        nxt, truth2 = blue_actor.render(i + 1)
        # Haar missed: the prediction is last frame's box (a lagging guess)
        box = tracker.follow(nxt, truth.face_box)
        assert box is not None, i
        w = truth2.face_box[2]
        errs.append(float(np.hypot(*(_centre(box) - _centre(truth2.face_box)))) / w)
        assert box[2] / w == pytest.approx(1.0, abs=0.05)
    assert max(errs) < 0.03
    assert tracker.follows == len(errs)


def test_follow_never_invents_a_face(blue_actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("blue"))
    frame, truth = blue_actor.render(0)
    assert tracker.follow(frame, truth.face_box) is None           # no markers known yet
    tracker.detect(frame, truth.face_box)
    blank = np.full_like(frame, 128)
    assert tracker.follow(blank, truth.face_box) is None           # no markers this frame
    tracker.detect(frame, truth.face_box)
    # last frame's markers in a different arrangement: not a rigid face motion
    tracker._last_named = {n: (x + (40.0 if n.startswith("mouth") else 0.0), y)
                           for n, (x, y) in tracker._last_named.items()}
    assert tracker.follow(frame, truth.face_box) is None
