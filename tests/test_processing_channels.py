"""Channels: neutral values, signs and scalings, calibration, options, confidence, population neutral."""

from __future__ import annotations

import json
import math

import pytest

from protocol.names import CHANNEL_BY_NAME, CHANNEL_NAMES
from server.tracking.processing import (POPULATION_NEUTRAL, Neutral, PostProcessor, ProcessingConfig,
                                        overall_confidence)
from server.tracking.processing.neutral import EYE_WIDTH_IPD, FACE_W_PER_IPD, measure_population_neutral
from server.tracking.processing.testing import make_face
from server.tracking.result import TrackResult

DT = 1 / 30


def _one(raw, pp=None):
    pp = pp or PostProcessor(ProcessingConfig(smoothing="none"))
    return pp.process(raw).channels


def test_every_channel_reads_its_neutral_value_at_the_neutral_face():
    for roll, ipd in ((0.0, 80.0), (15.0, 40.0), (-20.0, 150.0)):
        pp = PostProcessor(ProcessingConfig(smoothing="none"))
        pp.process(make_face(t=0.0, ipd=ipd))  # first face sets the head-scale neutral
        pp.reset()
        ch = pp.process(make_face(t=DT, ipd=ipd, roll_deg=roll)).channels
        assert set(ch) == set(CHANNEL_NAMES)
        for name in CHANNEL_NAMES:
            want = roll if name == "head_roll" else CHANNEL_BY_NAME[name].neutral
            assert ch[name] == pytest.approx(want, abs=1e-9), name


@pytest.mark.parametrize("expr, channel, value", [
    ({"mouth_open": 0.4}, "mouth_open", 0.4),
    ({"mouth_wide": 0.5}, "mouth_wide", 0.5),
    ({"mouth_wide": -0.7}, "mouth_wide", -0.7),
    ({"brow_l": 0.6}, "brow_l_raise", 0.6),
    ({"brow_r": -0.5}, "brow_r_raise", -0.5),
    ({"gaze": 0.3}, "gaze_x", 0.3),
    ({"smile_l": 0.6, "smile_r": 0.6}, "mouth_smile_l", 0.6),
    ({"smile_l": -0.4, "smile_r": -0.4}, "mouth_smile_r", -0.4),
    ({"gaze": -0.6}, "gaze_x_l", -0.6),
    ({"gaze": -0.6}, "gaze_x_r", -0.6),
])
@pytest.mark.parametrize("roll", [0.0, 25.0])
def test_expression_reads_back_with_sign_and_scale(expr, channel, value, roll):
    ch = _one(make_face(roll_deg=roll, ipd=60, **expr))
    assert ch[channel] == pytest.approx(value, abs=1e-9)
    others = {"mouth_open", "mouth_wide", "brow_l_raise", "brow_r_raise", "mouth_smile_l", "mouth_smile_r"} - {channel}
    if channel.startswith("mouth_smile"):  # (both corners move in these cases)
        others -= {"mouth_smile_l", "mouth_smile_r"}
    for name in others:
        assert ch[name] == pytest.approx(0.0, abs=1e-9), name  # no leakage


def test_channel_clamps_to_the_protocol_range():
    ch = _one(make_face(mouth_open=3.0, brow_l=-4.0))
    assert ch["mouth_open"] == 1.0 and ch["brow_l_raise"] == -1.0


def test_head_channels_signs():
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    pp.process(make_face(t=0.0, cx=320, cy=240, ipd=80))
    pp.reset()
    ch = pp.process(make_face(t=DT, cx=480, cy=120, ipd=100, roll_deg=12.0)).channels
    assert ch["head_x"] == pytest.approx(0.5)  # 160 px right of centre in a 320 px half-width
    assert ch["head_y"] == pytest.approx(-0.5)  # up
    assert ch["head_scale"] == pytest.approx(1.25)
    assert ch["head_roll"] == pytest.approx(12.0)  # actor's left pupil lower


def test_missing_points_give_none_channels_not_errors():
    ch = _one(make_face(drop=("mouth_top", "brow_r_mid", "eye_r_inner")))
    assert ch["mouth_open"] is None and ch["brow_r_raise"] is None and ch["gaze_x_r"] is None
    assert ch["gaze_x"] == pytest.approx(ch["gaze_x_l"])  # mean of the eyes that have one
    ch = _one(make_face(drop=("pupil_l", "pupil_r")))  # frame from eye corners; brows need pupils
    assert ch["head_roll"] == pytest.approx(0.0, abs=1e-9) and ch["brow_l_raise"] is None


def test_calibration_makes_a_given_face_read_zero():
    actor = Neutral(mouth_gap=0.30, mouth_width=0.95, brow_l=0.45, brow_r=0.40, gaze_l=0.1, gaze_r=-0.12,
                    roll_deg=0.0)
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    before = pp.process(make_face(t=0.0, neutral=actor, roll_deg=3.0)).channels
    assert abs(before["mouth_wide"]) > 0.3 and abs(before["brow_l_raise"]) > 0.3  # population neutral
    pp.calibrate_neutral(5)
    assert pp.calibrating
    for k in range(1, 6):
        pp.process(make_face(t=k * DT, neutral=actor, roll_deg=3.0))
    assert not pp.calibrating and pp.neutral.source == "calibrated" and pp.neutral.frames == 5
    after = pp.process(make_face(t=6 * DT, neutral=actor, roll_deg=3.0)).channels
    for name in CHANNEL_NAMES:
        assert after[name] == pytest.approx(CHANNEL_BY_NAME[name].neutral, abs=1e-6), name
    # and expressions now read relative to the actor's neutral
    ch = pp.process(make_face(t=7 * DT, neutral=actor, roll_deg=3.0, brow_r=0.5)).channels
    assert ch["brow_r_raise"] == pytest.approx(0.5, abs=1e-6)
    # the neutral round-trips through a dict (JSON)
    d = json.loads(json.dumps(pp.neutral.to_dict()))
    assert Neutral.from_dict(d) == pp.neutral
    with pytest.raises(ValueError, match="unknown neutral field"):
        Neutral.from_dict({"bogus": 1})
    with pytest.raises(ValueError):
        pp.calibrate_neutral(0)


def test_calibration_progress_is_reported():
    """calibrate_neutral is acked at once and waits for face frames: its progress is what the
    server's status shows (QA: nothing said whether it ever finished)."""
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    assert pp.calibration is None
    pp.calibrate_neutral(3)
    assert pp.calibration == {"state": "calibrating", "frames": 0, "of": 3}
    pp.process(TrackResult(t=0.0, width=640, height=480))                  # no face: it waits
    assert pp.calibration == {"state": "calibrating", "frames": 0, "of": 3}
    pp.process(make_face(t=DT))
    assert pp.calibration == {"state": "calibrating", "frames": 1, "of": 3}
    pp.calibrate_neutral(2)                                                 # replaces the pending one
    assert pp.calibration == {"state": "calibrating", "frames": 0, "of": 2}
    pp.process(make_face(t=2 * DT))
    pp.process(make_face(t=3 * DT))
    assert pp.calibration == {"state": "done", "frames": 2, "t": round(3 * DT, 3)} and not pp.calibrating


def test_set_option_validates():
    pp = PostProcessor()
    pp.set_option("smoothing", "buffer")
    pp.set_option("buffer_size", 7)
    pp.set_option("beta", 2.5)
    assert pp.config.smoothing == "buffer" and pp.config.buffer_size == 7 and pp.config.beta == 2.5
    with pytest.raises(ValueError, match="unknown processing option 'smoothness'.*smoothing"):
        pp.set_option("smoothness", 1)
    with pytest.raises(ValueError, match="buffer_size"):
        pp.set_option("buffer_size", 0)
    with pytest.raises(ValueError, match="smoothing"):
        pp.set_option("smoothing", "kalman")
    with pytest.raises(ValueError, match="min_cutoff"):
        pp.set_option("min_cutoff", "fast")
    assert pp.config.buffer_size == 7  # a failed set changes nothing
    pp.set_option("hold_frames", 2)
    assert pp._fix.hold_frames == 2
    pp.process(make_face(t=0.0))  # still works after the changes


def test_overall_confidence():
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    full = pp.process(make_face(t=0.0))
    assert overall_confidence(full) == pytest.approx(1.0)
    held = pp.process(make_face(t=DT, drop=("pupil_l", "mouth_top")))
    assert 0.7 < overall_confidence(held) < 1.0
    lost = pp.process(TrackResult(t=2 * DT, width=640, height=480))
    assert overall_confidence(lost) == 0.0


def test_bad_results_are_reported_not_raised():
    pp = PostProcessor()
    raw = make_face(t=math.nan)
    assert pp.process(raw).state == "face_lost"
    raw = make_face(t=0.0)
    raw.face = (1.0, 2.0, -5.0, 3.0)
    assert pp.process(raw).state == "face_lost"
    assert pp.stats["bad_results"] == 2
    with pytest.raises(TypeError):
        pp.process({"t": 0})  # type: ignore[arg-type]


def test_population_neutral_matches_the_reference_data(shared_data):
    clips = [json.loads(p.read_text())["frames"] for p in sorted((shared_data / "reference").glob("*.json"))]
    m = measure_population_neutral(clips)
    assert m["neutral_frames"] > 100
    n = POPULATION_NEUTRAL
    assert n.mouth_width == pytest.approx(m["mouth_width"], abs=0.02)
    assert n.mouth_gap == pytest.approx(m["mouth_gap"], abs=0.02)
    assert n.brow_l == pytest.approx((m["brow_l"] + m["brow_r"]) / 2, abs=0.02)
    assert n.gaze_l == pytest.approx((m["gaze_l"] - m["gaze_r"]) / 2, abs=0.02)
    assert n.gaze_r == -n.gaze_l
    assert n.smile_l == n.smile_r == pytest.approx((m["smile_l"] + m["smile_r"]) / 2, abs=0.01)
    assert EYE_WIDTH_IPD == pytest.approx(m["eye_width"], abs=0.01)
    assert FACE_W_PER_IPD == pytest.approx(m["face_w_per_ipd"], abs=0.05)
