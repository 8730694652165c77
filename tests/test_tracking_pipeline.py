"""Tracker against the synthetic actor's exact truth; bad frames; box stability; modes."""

from __future__ import annotations

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.face import BoxStabilizer
from server.tracking.pipeline import Tracker


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(640, 480, 30.0, seed=0)


def _raw_tracker() -> Tracker:
    return Tracker(TrackerConfig(postprocess=False))


@pytest.mark.parametrize("frame", [
    None,
    np.zeros((0, 0, 3), np.uint8),
    np.zeros((480, 640, 3), np.float32),
    np.zeros((480, 640), np.uint8),
    np.zeros((10, 10, 3), np.uint8),
    np.zeros((480, 640, 3), np.uint8),
    np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8),
    "not an image",
])
def test_bad_frames_give_face_lost(frame) -> None:
    tracker = Tracker()
    r = tracker.process(frame, 0.0)
    assert r.state == "face_lost" and r.face is None and not any(
        p.valid for p in r.points.values())
    assert r.message


def test_no_false_faces_on_non_faces() -> None:
    tracker = _raw_tracker()
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    smooth = np.ascontiguousarray(np.kron(base, np.ones((10, 10, 1), np.uint8)))  # blocky texture
    for i in range(20):
        frame = np.roll(smooth, i * 3, axis=1)
        assert tracker.process(frame, i / 30).face is None


def _errors(actor: SyntheticActor, frames: range) -> tuple[int, dict[str, list[float]]]:
    tracker = _raw_tracker()
    errs: dict[str, list[float]] = {}
    found = 0
    for i in frames:
        img, truth = actor.render(i)
        r = tracker.process(img, i / actor.fps)
        if r.face is None:
            continue
        found += 1
        ipd = float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))
        for name, p in r.points.items():
            if name in truth.points:
                tx, ty = truth.points[name]
                errs.setdefault(name, []).append(float(np.hypot(p.x - tx, p.y - ty)) / ipd)
    return found, errs


def test_detectors_against_synthetic_truth(actor: SyntheticActor) -> None:
    frames = range(0, len(actor), 6)
    found, errs = _errors(actor, frames)
    assert found == len(frames)
    group = lambda prefix: float(np.mean([e for n, v in errs.items() if n.startswith(prefix) for e in v]))  # noqa: E731
    # measured (NME, truth IPD): pupils 0.10, brows 0.15, mouth 0.05, eye corners 0.09;
    # the floors catch regressions, they are not the targets (see docs/tracking.md)
    assert group("pupil_") < 0.14
    assert group("brow_") < 0.22
    assert group("mouth_") < 0.09
    assert group("eye_") < 0.14
    # actor's left is on the image right, for every pair the detectors give
    img, truth = actor.render(0)
    r = _raw_tracker().process(img, 0.0)
    for a, b in (("pupil_l", "pupil_r"), ("mouth_l", "mouth_r"), ("brow_l_mid", "brow_r_mid")):
        assert r.points[a].x > r.points[b].x


def test_box_still_when_head_still(actor: SyntheticActor) -> None:
    tracker = _raw_tracker()
    boxes = []
    for i in range(30):
        img, _ = actor.render_params({}, i)  # neutral, still head; only the sensor noise changes
        boxes.append(tracker.process(img, i / 30).face)
    assert all(b is not None for b in boxes)
    b = np.array(boxes)
    w = b[0, 2]
    d = np.abs(np.diff(b, axis=0)).max(axis=1)
    assert float(np.ptp(b, axis=0).max()) < 0.03 * w  # never drifts more than 3 % of its width
    assert float(d.max()) < 0.015 * w                 # no frame-to-frame jumps
    assert float(np.mean(d == 0.0)) >= 0.6            # and most frames it does not move at all


def test_box_follows_real_motion(actor: SyntheticActor) -> None:
    tracker = _raw_tracker()
    xs, truth_x = [], []
    for i in range(60):
        hx = 320.0 + 2.0 * i  # 60 px/s
        img, truth = actor.render_params({"head_x": hx}, i)
        r = tracker.process(img, i / 30)
        assert r.face is not None
        xs.append(r.face[0] + r.face[2] / 2)
        truth_x.append(truth.face_box[0] + truth.face_box[2] / 2)
    moved = xs[-1] - xs[10]
    assert moved == pytest.approx(truth_x[-1] - truth_x[10], rel=0.15)
    assert np.all(np.diff(xs) >= -1.0)  # monotone: no jumping back


def test_stabilizer_dead_band_and_follow() -> None:
    s = BoxStabilizer(1.0, 8.0, 0.5, 0.01, 0.02)
    first = s.update((100.0, 100.0, 200.0, 200.0), 0.0)
    for k in range(1, 10):  # +-1 px wobble stays inside the dead band
        assert s.update((100.0 + (-1) ** k, 100.0, 200.0, 200.0), k / 30) == first
    for k in range(10, 40):  # a real 50 px move is followed
        out = s.update((150.0, 100.0, 200.0, 200.0), k / 30)
    assert out[0] == pytest.approx(150.0, abs=200 * 0.01 + 1.0)


def test_reset_mode_and_postprocessing(actor: SyntheticActor) -> None:
    tracker = Tracker()
    img, _ = actor.render(0)
    r = tracker.process(img, 0.0)
    assert r.state == "tracking" and r.face is not None
    assert "mouth_open" in r.channels  # post-processor wired in
    assert {"face", "pupils", "brows", "mouth"} <= set(r.timings)
    with pytest.raises(ValueError):
        tracker.set_mode("bogus")
    tracker.set_mode("markers")
    r = tracker.process(img, 1 / 30)
    assert r.mode == "markers" and "markers" in r.timings and "pupil_l" in r.points
    tracker.set_mode("markerless")
    tracker.reset()
    assert tracker.process(img, 2 / 30).face is not None
    tracker.calibrate_neutral(2)


def test_set_option_reaches_the_post_processor_and_validates() -> None:
    from server.tracking.pipeline import Tracker

    tracker = Tracker()
    assert tracker.set_option("smoothing", "buffer") == "buffer"
    assert tracker.post is not None and tracker.post.config.smoothing == "buffer"
    assert tracker.set_option("min_cutoff", 1.5) == 1.5
    with pytest.raises(ValueError, match="unknown processing option"):
        tracker.set_option("warp", 1)
    with pytest.raises(ValueError, match="invalid value"):
        tracker.set_option("smoothing", "sideways")


@pytest.mark.parametrize("mode", ["markerless", "markers"])
def test_an_eye_the_detector_does_not_vouch_for_is_held(actor: SyntheticActor, mode: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A pupil the detector does not vouch for (``EyeObs.valid`` False: a closed eye, the weaker
    eye of an inconsistent pair) reaches the post-processor as not valid, which holds the last
    pupil instead of following the detection; marker mode's pupils go to the brow-marker prior
    as they are (holding them there cost r brow and mouth_wide on the robustness bench)."""
    from server.tracking.pupils import EyeObs, PupilDetector

    real = PupilDetector.detect_pair
    wild = {"on": False}

    def detect_pair(self, gray, rois, box, avoid=None, roll_hint=None):  # type: ignore[no-untyped-def]
        out = real(self, gray, rois, box, avoid, roll_hint)
        e = out["l"]
        if wild["on"] and e.pupil is not None:  # 30 px off, not vouched for
            out["l"] = EyeObs((e.pupil[0], e.pupil[1] - 30.0), e.conf, valid=False)
        return out

    monkeypatch.setattr(PupilDetector, "detect_pair", detect_pair)
    raw, post = Tracker(TrackerConfig(mode=mode, postprocess=False)), Tracker(TrackerConfig(mode=mode))
    for i in range(12):
        img, truth = actor.render(i)
        wild["on"] = i >= 10
        r, p = raw.process(img, i / actor.fps), post.process(img, i / actor.fps)
        if i == 9:
            before = (p.points["pupil_l"].x, p.points["pupil_l"].y)
    rl, pl = r.points["pupil_l"], p.points["pupil_l"]
    if mode == "markerless":
        assert not rl.valid
        assert not pl.valid and abs(pl.y - before[1]) < 2.0, (pl, before)  # held, not 30 px up
    else:
        assert rl.valid  # the prior, not the fixation, judges marker mode's pupils

