"""A post-processor run as one half of a two-way smoother (``PostProcessor.two_way``): lower rest cut-offs."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.names import POINT_NAMES
from server.tracking.processing import PostProcessor, ProcessingConfig
from server.tracking.processing.testing import make_face
from server.tracking.result import Marker

DT = 1 / 25
IPD = 80.0
MOUTH = np.array([n.startswith("mouth") for n in POINT_NAMES])


def test_two_way_scales_the_rest_cutoffs_of_the_rows_with_a_speed_term():
    """The mean of a forward and a backward run has no lag, so its runs smooth more: the rest cut-off
    of every row with a speed term (a fast move opens it) times ``two_way_cutoff_scale``; the mouth
    (mouth_beta 0: a constant low-pass) keeps its own, or speech-rate motion would be attenuated."""
    cfg = ProcessingConfig()
    assert 0.0 < cfg.two_way_cutoff_scale < 1.0 and cfg.mouth_beta == 0.0
    raw = make_face(t=0.0, ipd=IPD)
    causal, two_way = PostProcessor(cfg)._row_cutoffs(raw), PostProcessor(cfg, two_way=True)._row_cutoffs(raw)
    assert np.allclose(two_way[~MOUTH], cfg.two_way_cutoff_scale * causal[~MOUTH])
    assert np.array_equal(two_way[MOUTH], causal[MOUTH])
    # marker points get the marker cut-off, scaled where the row has a speed term
    raw.markers = [Marker(i, p.x, p.y, n) for i, (n, p) in enumerate(raw.points.items())
                   if n.startswith(("mouth", "brow"))]
    cut = PostProcessor(cfg, two_way=True)._row_cutoffs(raw)
    brows = np.array([n.startswith("brow") for n in POINT_NAMES])
    # (by their own factor: their noise is far below the detectors')
    assert cfg.two_way_marker_cutoff_scale > cfg.two_way_cutoff_scale
    assert np.allclose(cut[brows], cfg.two_way_marker_cutoff_scale * cfg.marker_min_cutoff)
    pupils = np.array([n.startswith("pupil") for n in POINT_NAMES])
    assert np.allclose(cut[pupils], cfg.two_way_cutoff_scale * causal[pupils])  # the detector's rows
    present = np.array([n in raw.points for n in POINT_NAMES])
    assert np.allclose(cut[MOUTH & present], cfg.marker_min_cutoff)
    # a mouth with a speed term is scaled like the rest
    fast = ProcessingConfig(mouth_beta=2.0)
    cut = PostProcessor(fast, two_way=True)._row_cutoffs(make_face(ipd=IPD))
    assert np.allclose(cut, fast.two_way_cutoff_scale * PostProcessor(fast)._row_cutoffs(make_face(ipd=IPD)))
    # without any per-group cut-off the two-way rows still get the scaled common one
    bare = ProcessingConfig(mouth_min_cutoff=None, mouth_open_min_cutoff=None, brow_min_cutoff=None)
    assert PostProcessor(bare)._row_cutoffs(make_face(ipd=IPD)) is None
    cut = PostProcessor(bare, two_way=True)._row_cutoffs(make_face(ipd=IPD))
    assert np.allclose(cut[~MOUTH], bare.two_way_cutoff_scale * bare.min_cutoff)
    assert np.allclose(cut[MOUTH], bare.min_cutoff)


def test_a_two_way_run_smooths_brow_noise_more_and_leaves_the_mouth_alike():
    rng = np.random.default_rng(5)
    a, b = PostProcessor(ProcessingConfig()), PostProcessor(ProcessingConfig(), two_way=True)
    out = {"a": [], "b": []}
    corners = {"a": [], "b": []}
    for k in range(150):
        raw = make_face(t=k * DT, ipd=IPD)
        for name in ("brow_l_mid", "mouth_l"):
            p = raw.points[name]
            raw.points[name] = type(p)(p.x + rng.normal(0.0, 1.5), p.y + rng.normal(0.0, 1.5), p.conf, p.valid)
        for key, pp in (("a", a), ("b", b)):
            r = pp.process(raw)
            out[key].append(r.points["brow_l_mid"].y)
            corners[key].append(r.points["mouth_l"].x)
    # (the speed term opens both filters on the noise alike, so the gain is well under 1 / scale)
    assert np.std(out["b"][30:]) < 0.9 * np.std(out["a"][30:])
    assert np.allclose(corners["a"], corners["b"])


def test_two_way_cutoff_scale_is_validated():
    with pytest.raises(ValueError):
        ProcessingConfig(two_way_cutoff_scale=0.0)
    with pytest.raises(ValueError):
        ProcessingConfig(two_way_cutoff_scale=1.5)


def test_the_scale_and_the_speed_gains_are_live_options_of_a_two_way_run():
    """set_option on a running two-way post-processor changes its cut-offs at once (no stale cache)."""
    pp = PostProcessor(ProcessingConfig(), two_way=True)
    raw = make_face(t=0.0, ipd=IPD)
    before = pp._row_cutoffs(raw).copy()
    assert pp.config.two_way_cutoff_scale == 0.25
    pp.set_option("two_way_cutoff_scale", 0.125)
    assert np.allclose(pp._row_cutoffs(raw)[~MOUTH], 0.5 * before[~MOUTH])  # 0.25 -> 0.125
    assert not hasattr(pp._fix, "two_way_cutoff_scale")  # not mistaken for a fixation option
    pp.set_option("mouth_beta", 2.0)  # the mouth now has a speed term: scaled too
    assert np.allclose(pp._row_cutoffs(raw)[MOUTH], 0.125 * before[MOUTH])
    # the marker rows' factor is live too
    raw.markers = [Marker(0, raw.points["brow_l_mid"].x, raw.points["brow_l_mid"].y, "brow_l_mid")]
    i = POINT_NAMES.index("brow_l_mid")
    pp.set_option("two_way_marker_cutoff_scale", 1.0)
    assert pp._row_cutoffs(raw)[i] == pytest.approx(pp.config.marker_min_cutoff)
    pp.set_option("two_way_marker_cutoff_scale", 0.5)
    assert pp._row_cutoffs(raw)[i] == pytest.approx(0.5 * pp.config.marker_min_cutoff)
