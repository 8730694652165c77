"""TwoWaySmoother: offline post-processing without lag (a forward and a backward run, averaged).

Hand-built raw results (``server.tracking.processing.testing.make_face``: exact geometry, no
pixels).  The live post-processor is causal, so a moving signal comes out late; the mean of a
forward and a time-reversed run has no lag.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.tracking.config import TrackerConfig
from server.tracking.offline import TwoWaySmoother
from server.tracking.pipeline import _post_processor
from server.tracking.processing.testing import make_face
from server.tracking.result import PointObs

FPS = 30.0


def _raws(n: int = 240, seed: int = 0, noise: float = 0.0, **kw):
    """A still head opening and closing its mouth at 1 Hz (mouth_open 0..0.8), plus pixel noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        r = make_face(t=i / FPS, mouth_open=0.4 - 0.4 * math.cos(2 * math.pi * i / FPS), **kw)
        if noise:
            r.points = {k: PointObs(p.x + rng.normal(0, noise), p.y + rng.normal(0, noise), p.conf, p.valid)
                        for k, p in r.points.items()}
        out.append(r)
    return out


def _truth_bottom(n: int = 240) -> np.ndarray:
    return np.array([make_face(t=i / FPS, mouth_open=0.4 - 0.4 * math.cos(2 * math.pi * i / FPS))
                     .points["mouth_bottom"].y for i in range(n)])


def _two_way(raws, **kw):
    sm = TwoWaySmoother(TrackerConfig(), **kw)
    out = []
    for i, r in enumerate(raws):
        out += sm.push(i, r)
    out += sm.flush()
    return out


def _causal(raws):
    post = _post_processor(TrackerConfig())
    return [post.process(r) for r in raws]


def test_a_moving_mouth_comes_out_without_the_causal_lag() -> None:
    raws, truth = _raws(), _truth_bottom()
    causal = np.array([r.points["mouth_bottom"].y for r in _causal(raws)])
    two = _two_way(raws)
    assert [tag for tag, _ in two] == list(range(len(raws)))          # every frame, in order
    both = np.array([r.points["mouth_bottom"].y for _, r in two])
    s = slice(30, -30)                                                  # away from both ends
    err_causal = float(np.mean(np.abs(causal[s] - truth[s])))
    err_two = float(np.mean(np.abs(both[s] - truth[s])))
    assert err_causal > 0.3                                             # the causal one lags (px)
    assert err_two < 0.4 * err_causal, (err_causal, err_two)       # measured 0.98 -> 0.29 px


def test_noise_is_smoothed_at_least_as_much_as_live() -> None:
    truth = _truth_bottom()
    raws = _raws(noise=1.5, seed=3)
    causal = np.array([r.points["mouth_bottom"].y for r in _causal(raws)])
    both = np.array([r.points["mouth_bottom"].y for _, r in _two_way(raws)])
    s = slice(30, -30)
    assert np.std(both[s] - truth[s]) < 0.8 * np.std(causal[s] - truth[s])   # measured 1.56 -> 1.00 px


def test_chunks_give_what_one_backward_run_over_everything_gives() -> None:
    raws = _raws(noise=1.0, seed=4)
    whole = _two_way(raws, chunk=10_000, margin=0)
    # (the margin lets a backward run settle: 2 s, 1.6 time constants of the slowest rest cut-off,
    # the eye corners' 0.5 Hz x two_way_cutoff_scale 0.25)
    chunked = _two_way(raws, chunk=50, margin=60)
    assert [t for t, _ in chunked] == [t for t, _ in whole]
    for (_, a), (_, b) in zip(whole, chunked):
        for name, p in a.points.items():
            q = b.points[name]
            assert abs(p.x - q.x) < 0.05 and abs(p.y - q.y) < 0.05, name
        for name, v in a.channels.items():
            w = b.channels[name]
            assert (v is None and w is None) or abs(v - w) < 1e-3, name


def test_channels_are_averaged_and_the_key_order_is_the_forward_results() -> None:
    raws = _raws(n=90)
    two = _two_way(raws)
    causal = _causal(raws)
    mid = 45
    _, r = two[mid]
    assert list(r.points) == list(causal[mid].points)
    assert list(r.channels)[: len(causal[mid].channels)] == list(causal[mid].channels)
    # mouth_open's channel is read without lag too: nearer the true opening than the causal one
    true_open = 0.4 - 0.4 * math.cos(2 * math.pi * mid / FPS)
    assert abs(r.channels["mouth_open"] - true_open) <= abs(causal[mid].channels["mouth_open"] - true_open)


def test_a_point_only_one_run_has_is_kept_and_not_valid() -> None:
    # the left brow vanishes for good at frame 60: the backward run never saw it after, the
    # forward one holds it for a while (fixation)
    raws = [make_face(t=i / FPS, drop=("brow_l_mid",) if i >= 60 else ()) for i in range(120)]
    two = dict(_two_way(raws))
    causal = _causal(raws)
    held = [i for i in range(60, 120) if "brow_l_mid" in causal[i].points]
    assert held, "the forward run holds the point over the dropout"
    for i in held:
        p = two[i].points.get("brow_l_mid")
        assert p is not None and not p.valid


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError):
        TwoWaySmoother(TrackerConfig(), chunk=0)
    with pytest.raises(ValueError):
        TwoWaySmoother(TrackerConfig(), margin=-1)


class _FailingAt:
    """A post-processor class that raises on the raw result at time ``t`` (forward: t > 0; a
    backward run sees -t)."""

    @staticmethod
    def make(t: float):
        from server.tracking.processing import PostProcessor

        class Failing(PostProcessor):
            def process(self, raw):  # type: ignore[no-untyped-def]
                if abs(raw.t - t) < 1e-9:
                    raise RuntimeError("boom")
                return super().process(raw)

        return Failing


@pytest.mark.parametrize("where", ["forward", "backward"])
def test_a_post_processing_failure_loses_no_frame_and_keeps_memory_bounded(where: str, caplog) -> None:
    # as Tracker.post_process: a processing bug must not stop tracking (forward: the raw result
    # stands in; backward: the forward results of that emit), and the buffer is still trimmed
    from server.tracking.processing import ProcessingConfig

    raws = _raws(n=60)
    t_bad = raws[20].t if where == "forward" else -raws[20].t
    sm = TwoWaySmoother(TrackerConfig(), chunk=1, margin=3, forward=_FailingAt.make(t_bad)(ProcessingConfig()))
    out = []
    for i, r in enumerate(raws):
        out += sm.push(i, r)
        assert len(sm) <= 4
    out += sm.flush()
    assert [tag for tag, _ in out] == list(range(60))
    assert "failed" in caplog.text
    assert all(r.points for _, r in out)
