"""The tracking core under bad calls (QA, fifteenth session): timestamps, frame-size changes,
marker-profile calls.  Each must give a clear result or error and leave the tracker working."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.markers import ProfileError, load_profile
from server.tracking.pipeline import Tracker
from server.tracking.result import HELD_MESSAGE


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    actor = SyntheticActor(640, 480, 30.0, seed=0)
    return [actor.render(i)[0] for i in range(12)]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1.5", None, True])
def test_a_bad_timestamp_is_face_lost_and_leaves_no_damage(frames: list[np.ndarray], bad: object) -> None:
    """Before: a NaN t raised mid-stream, and a NaN on the first frame made every later call raise."""
    tracker = Tracker()
    first = tracker.process(frames[0], bad)  # type: ignore[arg-type]
    assert first.state == "face_lost" and "bad timestamp" in first.message and math.isfinite(first.t)
    results = [tracker.process(f, (i + 1) / 30.0) for i, f in enumerate(frames[1:])]
    assert sum(r.face is not None for r in results) >= len(results) - 1
    mid = tracker.process(frames[0], bad)  # type: ignore[arg-type]
    assert mid.state == "face_lost" and tracker.dropped["bad_timestamps"] == 2
    assert tracker.process(frames[1], 1.0).face is not None


def test_numpy_scalar_timestamps_are_times(frames: list[np.ndarray]) -> None:
    """Before: np.float32 / np.int64 t became 0.0 (every frame a duplicate time)."""
    tracker = Tracker()
    ts = [np.float32(0.5), np.int64(1), np.float32(1.25)]
    assert [tracker.process(f, t).t for f, t in zip(frames, ts)] == [0.5, 1.0, 1.25]
    assert tracker.post is not None and tracker.post.stats["duplicate_t"] == 0


@pytest.mark.parametrize("times", ["constant", "backwards"])
def test_a_face_that_leaves_is_let_go_even_when_time_does_not_advance(frames: list[np.ndarray], times: str) -> None:
    """Before: with t = 0 on every frame, or after t jumped back, a face that had left was held as
    'tracking' for ever (the hold compared times that never grew)."""
    tracker = Tracker()
    for i, f in enumerate(frames[:6]):
        assert tracker.process(f, 0.0 if times == "constant" else 100.0 + i / 30.0).face is not None or i == 0
    blank = np.full_like(frames[0], 90)
    states = [tracker.process(blank, 0.0 if times == "constant" else i / 30.0).state for i in range(40)]
    assert states[-1] == "face_lost" and states.count("tracking") < 15
    assert tracker.process(frames[6], 0.0 if times == "constant" else 2.0).face is not None or \
        tracker.process(frames[7], 0.0 if times == "constant" else 2.1).face is not None


def test_a_new_frame_size_resets_the_tracking_state(frames: list[np.ndarray]) -> None:
    """Before: after 512 -> 64 px the old box (all points outside the new frame) was held as tracking."""
    import cv2

    tracker = Tracker()
    for i, f in enumerate(frames[:6]):
        tracker.process(f, i / 30.0)
    small = cv2.resize(frames[6], (160, 120), interpolation=cv2.INTER_AREA)
    for i in range(4):
        r = tracker.process(small, (6 + i) / 30.0)
        if r.face is not None:
            x, y, w, h = r.face
            assert 0 <= x and 0 <= y and x + w <= 160 + 1 and y + h <= 120 + 1
        assert all(-1 <= p.x <= 161 and -1 <= p.y <= 121 for p in r.points.values())
    big = tracker.process(frames[7], 10 / 30.0)
    assert big.width == 640 and big.height == 480


def test_set_marker_profile_refuses_what_is_not_a_profile(frames: list[np.ndarray]) -> None:
    """Before: a str (in marker mode), None, 42 or a dict raised AttributeError and broke every
    later process()."""
    tracker = Tracker(TrackerConfig(mode="markers"))
    tracker.process(frames[0], 0.0)
    for bad in (None, 42, {"colors": []}):
        with pytest.raises(ValueError):
            tracker.set_marker_profile(bad)
    with pytest.raises(ProfileError):
        tracker.set_marker_profile("no_such_preset")
    tracker.set_marker_profile("green")  # a preset name is loaded
    assert tracker._markers is not None and tracker._markers.tracker.profile.name == load_profile("green").name
    assert tracker.process(frames[1], 1 / 30.0).face is not None


def test_a_failed_set_mode_keeps_the_configuration(frames: list[np.ndarray]) -> None:
    """Before: set_mode('markers', 'bleu') raised but left config.markers = 'bleu', so a later
    plain set_mode('markers') failed too."""
    tracker = Tracker()
    with pytest.raises(ProfileError):
        tracker.set_mode("markers", "bleu")
    assert tracker.config.markers == "blue" and tracker.config.mode == "markerless"
    tracker.set_mode("markers")
    assert tracker.config.mode == "markers"


def test_stats_are_plain_ints(frames: list[np.ndarray]) -> None:
    tracker = Tracker()
    for i, f in enumerate(frames[:4]):
        tracker.process(f, i / 30.0)
    blank = np.full_like(frames[0], 90)
    for i in range(4, 10):
        tracker.process(blank, i / 30.0)
    assert tracker.post is not None
    stats = tracker.post.stats
    assert all(type(v) is int for v in stats.values())
    json.dumps(stats)


def test_a_box_the_face_left_is_held_without_measuring(frames: list[np.ndarray]) -> None:
    """A face that vanishes from its box (a head whip, a cut): nothing observes it, so the box is
    held for ``hold_s``.  Before (twenty-fifth session), the detectors still ran on the held box
    and reported whatever was there as the face's points (on a tilted copy of lp_d12, a fast turn
    gave 6 frames of pupils 0.5-1.2 IPD off, taken for measurements).  Now a held frame measures
    nothing: the box is kept, with no raw points, the counted reason and a message; the
    post-processor holds the last points, marked not valid."""
    tracker = Tracker()
    t = 0.0
    for i, f in enumerate(frames[:8]):
        t = i / 30.0
        last = tracker.process(f, t)
    assert last.face is not None and last.points["pupil_l"].valid
    # the face gone, a textured room in its place (dark blobs a detector could take)
    rng = np.random.default_rng(1)
    room = (rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    room = np.repeat(np.repeat(room, 8, axis=0), 8, axis=1)
    held, lost = [], []
    for k in range(1, 20):
        d = tracker.detect(room, t + k / 30.0)
        raw = tracker.finish_raw(d)
        out = tracker.post_process(raw)
        if d.held:
            held.append((k, d, raw, out))
        elif out.state == "face_lost":
            lost.append(k)
    assert held, "the last box was never held"
    assert lost, "the face was never let go"
    assert tracker.dropped["held_box"] == len(held)
    for _, d, raw, out in held:
        assert d.points == {} and raw.points == {}
        assert raw.face is not None and raw.message == HELD_MESSAGE and raw.state == "tracking"
        assert out.face is not None
        assert all(not p.valid for p in out.points.values())
    # held frames come first, then the face is lost, and it is found again when it comes back
    assert [k for k, *_ in held] == list(range(1, len(held) + 1)) and min(lost) == len(held) + 1
    assert tracker.process(frames[8], t + 1.0).face is not None or tracker.process(frames[9], t + 1.1).face is not None
