"""LookaheadTracker (the live server's ``--lookahead N``): results N frames late, smoothed both ways.

The lag itself is measured on hand-built raw results (exact geometry, no pixels) through the
same fixed-lag smoother (``TwoWaySmoother(chunk=1, margin=N)``); the tracker's mechanics (order,
delay, flush, the tracker's own options and neutral) on the synthetic actor's frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.lookahead import MAX_LOOKAHEAD, LookaheadTracker
from server.tracking.offline import TwoWaySmoother
from server.tracking.pipeline import Tracker
from _scoring import ScoredClip
from test_offline_smoother import _causal, _raws, _truth_bottom, _two_way

FRAMES = 40


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    actor = SyntheticActor(seed=5)
    return [actor.render(i)[0] for i in range(FRAMES)]


def _fixed_lag(raws, lag: int):
    sm = TwoWaySmoother(TrackerConfig(), chunk=1, margin=lag)
    out = []
    for i, r in enumerate(raws):
        ready = sm.push(i, r)
        # nothing for the first `lag` frames, then exactly the frame `lag` back
        assert [tag for tag, _ in ready] == ([] if i < lag else [i - lag])
        out += ready
    return out + sm.flush()


def test_three_frames_of_look_ahead_remove_the_causal_lag() -> None:
    raws, truth = _raws(), _truth_bottom()
    s = slice(30, -30)
    causal = np.array([r.points["mouth_bottom"].y for r in _causal(raws)])
    three = _fixed_lag(raws, 3)
    assert [tag for tag, _ in three] == list(range(len(raws)))
    ahead = np.array([r.points["mouth_bottom"].y for _, r in three])
    offline = np.array([r.points["mouth_bottom"].y for _, r in _two_way(raws)])
    err_causal = float(np.mean(np.abs(causal[s] - truth[s])))
    err_ahead = float(np.mean(np.abs(ahead[s] - truth[s])))
    err_offline = float(np.mean(np.abs(offline[s] - truth[s])))
    assert err_ahead < 0.4 * err_causal, (err_causal, err_ahead)       # measured 0.98 -> 0.24 px (offline 0.29)
    assert err_ahead < err_offline + 0.05, (err_ahead, err_offline)     # as good as offline


def test_results_come_late_in_order_and_the_flush_returns_the_rest(frames) -> None:
    ahead = LookaheadTracker(Tracker(TrackerConfig()), 3)
    got = []
    for i, f in enumerate(frames):
        ready = ahead.push(("frame", i), f, i / 30.0)
        assert len(ready) == (0 if i < 3 else 1)
        got += ready
    assert ahead.pending == 3
    got += ahead.flush()
    assert ahead.pending == 0
    assert [tag for tag, _ in got] == [("frame", i) for i in range(FRAMES)]   # none lost, none twice
    assert [r.t for _, r in got] == pytest.approx([i / 30.0 for i in range(FRAMES)])
    assert sum(r.state == "tracking" for _, r in got) >= FRAMES - 2
    assert all(r.channels for _, r in got if r.state == "tracking")
    again = LookaheadTracker(Tracker(TrackerConfig()), 3).run((("frame", i), f, i / 30.0) for i, f in enumerate(frames))
    assert [(tag, r.points) for tag, r in again] == [(tag, r.points) for tag, r in got]   # run = push + flush


def test_the_trackers_own_options_drive_both_runs(frames) -> None:
    # smoothing off on the tracker: the forward run is its post-processor, and the backward runs
    # start from its options, so the look-ahead gives exactly the causal unsmoothed points (the
    # measured ones: a point fixation holds is held from the past forwards, from the future backwards)
    causal = Tracker(TrackerConfig())
    causal.set_option("smoothing", "none")
    want = [causal.process(f, i / 30.0) for i, f in enumerate(frames)]
    tracker = Tracker(TrackerConfig())
    ahead = LookaheadTracker(tracker, 2)
    assert tracker.set_option("smoothing", "none") == "none"
    got = list(ahead.run((i, f, i / 30.0) for i, f in enumerate(frames)))
    assert len(got) == len(want)
    compared = 0
    for (_, r), w in zip(got, want):
        assert set(r.points) == set(w.points)
        for name, p in r.points.items():
            if w.points[name].valid:
                compared += 1
                assert (p.x, p.y) == pytest.approx((w.points[name].x, w.points[name].y), abs=1e-6)
    assert compared > 0.9 * sum(len(w.points) for w in want)


def _channels(frames, calibrate: bool, lookahead: int) -> list[dict]:
    tracker = Tracker(TrackerConfig())
    ahead = LookaheadTracker(tracker, lookahead) if lookahead else None
    if calibrate:
        tracker.calibrate_neutral(10)
    if ahead is None:
        return [tracker.process(f, i / 30.0).channels for i, f in enumerate(frames)]
    got = list(ahead.run((i, f, i / 30.0) for i, f in enumerate(frames)))
    return [r.channels for _, r in got]


def test_a_neutral_calibrated_on_the_tracker_holds_in_the_look_ahead(frames) -> None:
    # channels are measured from the neutral: calibrating moves every later value by the actor's
    # offset from the population neutral.  The backward runs take the tracker's calibrated
    # neutral, so the look-ahead moves by the same offset as the causal tracker (a population
    # neutral in the backward runs would move it by half)
    for name in ("brow_l_raise", "brow_r_raise"):
        shift = {}
        for lookahead in (0, 3):
            cal, raw = _channels(frames, True, lookahead), _channels(frames, False, lookahead)
            d = [c[name] - u[name] for c, u in zip(cal[20:], raw[20:])
                 if c.get(name) is not None and u.get(name) is not None]
            assert len(d) >= 15
            shift[lookahead] = float(np.median(d))
        assert abs(shift[0]) > 0.01, shift                          # calibration moved it
        assert shift[3] == pytest.approx(shift[0], rel=0.1), (name, shift)


def test_head_scale_is_relative_to_the_streams_first_face_in_both_runs() -> None:
    # the neutral's head size is set on the first face frame the forward run sees; a backward run
    # with a fresh neutral took its own (its first frame, the newest), so the averaged head_scale
    # showed only half of a head's move towards the camera (the actor's grows by ~20 % here)
    actor = SyntheticActor(seed=5)
    frames = [actor.render(i)[0] for i in range(150)]
    causal = Tracker(TrackerConfig())
    want = [causal.process(f, i / 30.0).channels.get("head_scale") for i, f in enumerate(frames)]
    ahead = LookaheadTracker(Tracker(TrackerConfig()), 3)
    got = list(ahead.run((i, f, i / 30.0) for i, f in enumerate(frames)))
    got = [r.channels.get("head_scale") for _, r in got]
    assert got[0] == pytest.approx(1.0, abs=1e-6)
    late = [(g, w) for g, w in zip(got[120:], want[120:]) if g is not None and w is not None]
    assert len(late) >= 20 and min(w for _, w in late) > 1.1              # the head came closer
    assert max(abs(g - w) for g, w in late) < 0.02, late


@pytest.mark.parametrize("n", [0, -1, MAX_LOOKAHEAD + 1])
def test_out_of_range_look_ahead_is_refused(n: int) -> None:
    with pytest.raises(ValueError, match="look-ahead"):
        LookaheadTracker(Tracker(TrackerConfig()), n)


def test_a_tracker_without_post_processing_is_refused() -> None:
    with pytest.raises(ValueError, match="post-processor"):
        LookaheadTracker(Tracker(TrackerConfig(postprocess=False)), 3)


@pytest.mark.data
def test_lp_d0_with_three_frames_of_look_ahead_reads_as_offline(shared_data: Path, shared_eval: Path) -> None:
    """Marker-less lp_d0 (78 frames): live with a 3-frame look-ahead reads r mouth_open 0.989 and
    r brow 0.871 (measured; offline ``track`` the same), the causal live tracking 0.975 and 0.836."""
    clip = ScoredClip(shared_data, shared_eval, "lp_d0")
    frames, fps = clip.frames, clip.fps
    causal = Tracker(TrackerConfig())
    live = clip.r((i, causal.process(f, i / fps)) for i, f in enumerate(frames))
    ahead = LookaheadTracker(Tracker(TrackerConfig()), 3)
    got = list(ahead.run((i, f, i / fps) for i, f in enumerate(frames)))
    late = clip.r(got)
    assert late["mouth_open"] >= 0.98 and late["brow"] >= 0.85, (live, late)
    assert late["mouth_open"] > live["mouth_open"] and late["brow"] > live["brow"], (live, late)
