"""The mouth group's own smoothing: rest cut-off / beta of the mouth rows, jitter vs lag."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.names import POINT_NAMES
from server.tracking.processing import PostProcessor, ProcessingConfig
from server.tracking.processing.testing import make_face

DT = 1 / 25
IPD = 80.0


def _gap(r) -> float:
    return (r.points["mouth_bottom"].y - r.points["mouth_top"].y) / IPD


def _open_step(pp: PostProcessor, frames_before: int = 10, frames_after: int = 6) -> list[float]:
    """Mouth gap (IPD) per frame after the mouth opens from 0 to 1 in one frame."""
    for k in range(frames_before):
        pp.process(make_face(t=k * DT, ipd=IPD))
    return [_gap(pp.process(make_face(t=(frames_before + k) * DT, ipd=IPD, mouth_open=1.0)))
            for k in range(frames_after)]


def test_mouth_follows_an_opening_faster_than_the_common_rest_cutoff():
    truth = _open_step(PostProcessor(ProcessingConfig(smoothing="none")))[-1]
    closed = _gap(PostProcessor(ProcessingConfig(smoothing="none")).process(make_face(ipd=IPD)))
    mouth = _open_step(PostProcessor(ProcessingConfig()))  # defaults: the mouth top/bottom's own 5 Hz
    frac = [(g - closed) / (truth - closed) for g in mouth]
    # a first-order low-pass at 5 Hz, 25 fps (beta 0): alpha = 1 / (1 + 25 / (2 pi 5)) ~ 0.56 per frame
    alpha = 1.0 / (1.0 + 25.0 / (2.0 * np.pi * 5.0))
    assert frac == pytest.approx([1.0 - (1.0 - alpha) ** (k + 1) for k in range(len(frac))], abs=0.02)


def _ramp_lag(cfg: ProcessingConfig) -> float:
    """Mean lag (s) of the mouth gap on a slow opening (speech-like speed, 0.3 IPD/s)."""
    ref, pp = PostProcessor(ProcessingConfig(smoothing="none")), PostProcessor(cfg)
    lags = []
    for k in range(40):
        amount = min(1.0, max(0.0, (k - 10) / 25.0))  # opens over 1 s
        raw = make_face(t=k * DT, ipd=IPD, mouth_open=amount)
        truth, out = _gap(ref.process(raw)), _gap(pp.process(raw))
        if 18 <= k <= 34:
            lags.append(truth - out)
    speed = (_gap(ref.process(make_face(t=41 * DT, ipd=IPD, mouth_open=1.0)))
             - _gap(ref.process(make_face(t=42 * DT, ipd=IPD)))) / 1.0  # gap change per second
    return float(np.mean(lags)) / speed


def test_slow_mouth_motion_lags_far_less_than_with_the_common_rest_cutoff():
    lag = _ramp_lag(ProcessingConfig())
    common = _ramp_lag(ProcessingConfig(mouth_min_cutoff=None, mouth_open_min_cutoff=None, mouth_beta=None))
    assert lag == pytest.approx(1.0 / (2.0 * np.pi * 5.0), rel=0.35)  # a 5 Hz low-pass: ~32 ms
    assert lag < 0.5 * common, (lag, common)


def _alpha(cutoff_hz: float) -> float:
    return 1.0 / (1.0 + 1.0 / (2.0 * np.pi * cutoff_hz * DT))


def _wide_step(cfg: ProcessingConfig, frames_after: int = 4) -> tuple[list[float], list[float]]:
    """Fractions of a one-frame step that the mouth width and the mouth gap show, per frame after it
    (the mouth widens 0 -> 1 and opens 0 -> 1 in the same frame).  Such a step is far faster than a
    mouth corner moves, so the corners' own jump threshold is off here (this is about the filters)."""
    cfg = cfg.model_copy(update={"mouth_corner_jump_max": None})
    ref = PostProcessor(ProcessingConfig(smoothing="none", mouth_corner_jump_max=None))
    pp = PostProcessor(cfg)
    for k in range(10):
        ref.process(make_face(t=k * DT, ipd=IPD)), pp.process(make_face(t=k * DT, ipd=IPD))
    w0 = [ref.process(make_face(t=9 * DT, ipd=IPD)).points[n].x for n in ("mouth_l", "mouth_r")]
    g0 = _gap(ref.process(make_face(t=9 * DT, ipd=IPD)))
    wide, gap = [], []
    for k in range(frames_after):
        raw = make_face(t=(10 + k) * DT, ipd=IPD, mouth_open=1.0, mouth_wide=1.0)
        truth, out = ref.process(raw), pp.process(raw)
        tw = truth.points["mouth_l"].x - truth.points["mouth_r"].x - (w0[0] - w0[1])
        wide.append((out.points["mouth_l"].x - out.points["mouth_r"].x - (w0[0] - w0[1])) / tw)
        gap.append((_gap(out) - g0) / (_gap(truth) - g0))
    return wide, gap


def test_mouth_open_points_have_their_own_cutoff_apart_from_the_corners():
    """mouth_open_min_cutoff (5 Hz) on top/bottom, mouth_min_cutoff (3 Hz) on the corners: separate
    link groups, so a widening does not open the top/bottom filter and an opening not the corners'."""
    wide, gap = _wide_step(ProcessingConfig())
    assert wide == pytest.approx([1.0 - (1.0 - _alpha(3.0)) ** (k + 1) for k in range(len(wide))], abs=0.02)
    assert gap == pytest.approx([1.0 - (1.0 - _alpha(5.0)) ** (k + 1) for k in range(len(gap))], abs=0.02)
    # None = the common mouth cut-off for all mouth points (the earlier behaviour)
    wide, gap = _wide_step(ProcessingConfig(mouth_open_min_cutoff=None))
    assert gap == pytest.approx([1.0 - (1.0 - _alpha(3.0)) ** (k + 1) for k in range(len(gap))], abs=0.02)


def test_marker_mouth_keeps_the_marker_cutoff():
    pp = PostProcessor(ProcessingConfig())
    raw = make_face(t=0.0, ipd=IPD)
    from server.tracking.result import Marker
    raw.markers = [Marker(i, p.x, p.y, n) for i, (n, p) in enumerate(raw.points.items()) if n.startswith("mouth")]
    cut = pp._row_cutoffs(raw)
    mouth = np.array([n.startswith("mouth") for n in POINT_NAMES])
    present = np.array([n in raw.points for n in POINT_NAMES])
    assert np.all(cut[mouth & present] == ProcessingConfig().marker_min_cutoff)


def test_mouth_cutoff_does_not_change_the_brows():
    a, b = PostProcessor(ProcessingConfig()), PostProcessor(ProcessingConfig(mouth_min_cutoff=None))
    for k in range(8):
        ra = a.process(make_face(t=k * DT, ipd=IPD, brow_l=float(k % 2)))
        rb = b.process(make_face(t=k * DT, ipd=IPD, brow_l=float(k % 2)))
    assert ra.points["brow_l_mid"].y == pytest.approx(rb.points["brow_l_mid"].y)
    assert ra.points["mouth_l"].y == pytest.approx(rb.points["mouth_l"].y)  # still mouth: same


def test_mouth_still_smooths_detector_noise():
    """White noise of the measured size (0.02 IPD per frame) on a still mouth is reduced."""
    rng = np.random.default_rng(3)
    pp = PostProcessor(ProcessingConfig())
    raw_gaps, out_gaps = [], []
    for k in range(120):
        raw = make_face(t=k * DT, ipd=IPD)
        for name in ("mouth_top", "mouth_bottom"):
            p = raw.points[name]
            raw.points[name] = type(p)(p.x, p.y + rng.normal(0.0, 0.02 * IPD), p.conf, p.valid)
        raw_gaps.append((raw.points["mouth_bottom"].y - raw.points["mouth_top"].y) / IPD)
        out_gaps.append(_gap(pp.process(raw)))
    assert np.std(out_gaps[20:]) < 0.75 * np.std(raw_gaps[20:])


def test_mouth_options_are_live_and_validated():
    pp = PostProcessor(ProcessingConfig())
    pp.process(make_face(t=0.0, ipd=IPD))
    pp.set_option("mouth_beta", 5.0)
    mouth = np.array([n.startswith("mouth") for n in POINT_NAMES])
    assert np.all(pp._filter.row_beta[mouth] == 5.0)
    pp.set_option("mouth_min_cutoff", 6.0)
    assert pp.config.mouth_min_cutoff == 6.0
    pp.set_option("mouth_open_min_cutoff", 7.0)
    assert pp.config.mouth_open_min_cutoff == 7.0
    with pytest.raises(ValueError):
        pp.set_option("mouth_open_min_cutoff", 0.0)
    with pytest.raises(ValueError):
        pp.set_option("mouth_min_cutoff", -1.0)
    with pytest.raises(ValueError):
        pp.set_option("mouth_hold_seconds", -0.1)
