"""Smoothing: One-Euro vs the paper's memory buffer (lag, jitter), real timestamps, scale invariance."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from server.tracking.processing import BufferFilter, NoFilter, OneEuroFilter, ProcessingConfig, make_filter

# the lag/jitter measurement lives in bench/_smoothing.py (bench_filters.py prints it without pytest)
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
from _smoothing import FACE_W, FPS, _run, _signal, lag_and_jitter  # noqa: E402,F401


def test_buffer_lags_n_minus_1_over_2_frames():
    lag, jitter = lag_and_jitter(lambda: BufferFilter(1, 5))
    assert lag == pytest.approx(2.0 / FPS, rel=0.1)  # (N - 1) / 2 frames
    assert jitter == pytest.approx(1.0 / np.sqrt(5.0), rel=0.15)


@pytest.mark.parametrize("speed_fw", [0.25, 0.5, 1.0])
def test_one_euro_lags_less_than_buffer_at_comparable_jitter(speed_fw):
    cfg = ProcessingConfig()  # the defaults are what is compared
    buf_lag, buf_jit = lag_and_jitter(lambda: BufferFilter(1, cfg.buffer_size), speed_fw=speed_fw)
    oe_lag, oe_jit = lag_and_jitter(lambda: OneEuroFilter(1, cfg.min_cutoff, cfg.beta, cfg.d_cutoff),
                                    speed_fw=speed_fw)
    assert oe_jit <= buf_jit * 1.05, (oe_jit, buf_jit)  # at least as quiet at rest
    assert oe_lag < 0.8 * buf_lag, (oe_lag, buf_lag)  # and clearly less lag while moving
    assert oe_jit < 0.7  # and it does smooth


def test_none_filter_passes_through():
    t, _, obs, _ = _signal(1)
    np.testing.assert_array_equal(_run(NoFilter(1), t, obs), obs)


def test_one_euro_follows_time_not_frames():
    """Sampled at 30 or 60 fps, the same motion gives about the same lag in SECONDS."""
    lags = []
    for fps in (30.0, 60.0):
        t, truth, obs, speed = _signal(3, fps=fps, sigma_fw=0.0, jitter=0.3)
        out = _run(OneEuroFilter(1, 1.0, 5.0, 1.0), t, obs)
        ramp = (t > 2.7) & (t < 4.0)
        lags.append(np.mean(truth[ramp] - out[ramp]) / speed)
    assert lags[0] == pytest.approx(lags[1], rel=0.2), lags
    # a frame-counting filter would lag half as much time at 60 fps
    assert abs(lags[0] - 2 * lags[1]) > 0.3 * lags[0]


def test_one_euro_is_face_size_invariant():
    """Scaling the signal and the face width by the same factor scales the output exactly."""
    t, _, obs, _ = _signal(4)
    a = _run(OneEuroFilter(1, 1.0, 5.0, 1.0), t, obs, scale=FACE_W)
    b = _run(OneEuroFilter(1, 1.0, 5.0, 1.0), t, 3.0 * obs, scale=3.0 * FACE_W)
    np.testing.assert_allclose(b, 3.0 * a, rtol=1e-9, atol=1e-9)


def test_duplicate_zero_and_backwards_timestamps():
    f = OneEuroFilter(1, 1.0, 5.0, 1.0)
    mask = np.array([True])
    f.update(0.0, np.array([[0.0, 0.0]]), mask, FACE_W)
    f.update(1 / 30, np.array([[1.0, 0.0]]), mask, FACE_W)
    out = f.update(1 / 30, np.array([[2.0, 0.0]]), mask, FACE_W)  # duplicate timestamp
    assert np.isfinite(out).all() and 1.0 > out[0, 0] > 0.0  # moved towards the sample, no blow-up
    assert f.events.duplicate_t == 1
    out = f.update(0.0, np.array([[50.0, 0.0]]), mask, FACE_W)  # clock went backwards: restart
    assert out[0, 0] == 50.0 and f.events.backwards_t == 1
    out = f.update(10.0, np.array([[-50.0, 0.0]]), mask, FACE_W)  # long gap: restart
    assert out[0, 0] == -50.0 and f.events.gaps == 1


def test_constant_signal_is_unchanged_under_any_timestamps():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.0, 0.1, 200))  # includes near-zero dt
    for f in (OneEuroFilter(3), BufferFilter(3, 4)):
        for ti in t:
            out = f.update(float(ti), np.full((3, 2), 7.5), np.ones(3, bool), FACE_W)
        np.testing.assert_allclose(out, 7.5)


def test_rows_are_independent_and_masked_rows_pass_through():
    f = OneEuroFilter(2)
    vals = np.array([[0.0, 0.0], [100.0, 100.0]])
    f.update(0.0, vals, np.array([True, True]), FACE_W)
    out = f.update(0.04, np.array([[10.0, 0.0], [np.nan, np.nan]]), np.array([True, False]), FACE_W)
    assert 0.0 < out[0, 0] < 10.0 and np.isnan(out[1]).all()
    # row 1 resumes with its own dt (0.08 s since its last sample), from its own state
    out = f.update(0.08, np.array([[10.0, 0.0], [100.0, 100.0]]), np.array([True, True]), FACE_W)
    np.testing.assert_allclose(out[1], [100.0, 100.0])


def test_buffer_is_the_moving_average():
    f = BufferFilter(1, 3)
    xs = [1.0, 2.0, 6.0, 10.0]
    outs = [f.update(i / 30, np.array([[x, 0.0]]), np.array([True]))[0, 0] for i, x in enumerate(xs)]
    assert outs == pytest.approx([1.0, 1.5, 3.0, 6.0])
    f.reset()
    assert f.update(1.0, np.array([[4.0, 0.0]]), np.array([True]))[0, 0] == 4.0


def test_make_filter_rejects_unknown_kind():
    with pytest.raises(ValueError, match="unknown smoothing"):
        make_filter("kalman", 3)


def test_linked_rows_share_the_cutoff():
    """Linked rows are filtered with the group's largest cut-off: a point moving only with the
    head (a pupil on a nod) follows that motion with less lag while a linked point also makes
    its own move (the brow), and equal inputs give equal outputs (equal lag: a common motion
    cancels in their difference)."""
    t = np.arange(60) / FPS
    common = 0.05 * FACE_W * np.clip((t - 0.5) / 0.5, 0.0, 1.0)  # both rows: a half-second move
    own = np.where(t > 0.6, 0.03 * FACE_W, 0.0)  # row 0 only: its own step
    obs = np.zeros((len(t), 2, 2))
    obs[:, 0, 1] = common + own
    obs[:, 1, 1] = common

    def run(groups):
        f = OneEuroFilter(2, 0.5, 7.0, 1.0, groups=groups)
        return np.array([f.update(ti, o, np.ones(2, bool), FACE_W) for ti, o in zip(t, obs)])

    linked, unlinked = run(np.array([0, 0])), run(None)
    lag = lambda out: float(np.abs(out[:, 1, 1] - common).max())  # noqa: E731
    assert lag(linked) < lag(unlinked)
    assert np.allclose(linked[t <= 0.6, 0, 1], linked[t <= 0.6, 1, 1])
    with pytest.raises(ValueError):
        OneEuroFilter(2, groups=np.array([0, 0, 0]))


def test_pupil_rows_follow_a_saccade_within_two_frames_and_stay_still_at_rest():
    """The pupils' own speed term (fast speed estimate, larger beta, conjugate speed = the mean
    velocity of both pupils): a 0.15 face-width saccade is followed within two frames, far
    faster than with the shared parameters, while still noisy pupils keep well under half the
    raw frame-to-frame jitter (more than with the shared parameters: the price of no lag)."""
    cfg = ProcessingConfig()
    rng = np.random.default_rng(3)
    t = np.arange(40) / FPS
    step = np.where(t >= 20 / FPS, 0.15 * FACE_W, 0.0)
    noise = rng.normal(0.0, 0.004 * FACE_W, (len(t), 2, 2))
    obs = noise.copy()
    obs[:, :, 0] += step[:, None]

    def run(pupil: bool):
        kw = dict(row_beta=np.full(2, cfg.pupil_beta), row_d_cutoff=np.full(2, cfg.pupil_d_cutoff),
                  conjugate=np.ones(2, bool)) if pupil else {}
        f = OneEuroFilter(2, cfg.min_cutoff, cfg.beta, cfg.d_cutoff, **kw)
        return np.array([f.update(ti, o, np.ones(2, bool), FACE_W) for ti, o in zip(t, obs)])

    fast, slow = run(True), run(False)
    after = lambda out, k: float(np.abs(out[20 + k, :, 0] - step[20 + k]).max())  # noqa: E731
    assert after(fast, 0) < 0.1 * 0.15 * FACE_W < after(slow, 1)
    still = lambda out: float(np.abs(np.diff(out[1:20], axis=0)).mean())  # noqa: E731
    assert still(fast) < 0.4 * still(obs)
    with pytest.raises(ValueError):
        OneEuroFilter(2, row_beta=np.ones(3))
