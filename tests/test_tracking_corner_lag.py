"""The eye corners' box without the stabiliser's lag (pipeline.lag_corrected): a swaying head
must not read as gaze (twenty-fifth session)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking import pipeline as pipeline_mod
from server.tracking.pipeline import Tracker, lag_corrected
from server.tracking.upright import Turn


def test_the_jitter_band_is_left_to_the_stabiliser() -> None:
    box = (100.0, 50.0, 200.0, 200.0)  # centre (200, 150)
    assert lag_corrected(box, None, 0.015) == box
    assert lag_corrected(box, (102.0, 48.0, 200.0, 200.0), 0.015) == box  # 1 % W: jitter
    moved = lag_corrected(box, (110.0, 45.0, 200.0, 200.0), 0.015)  # +10 / -5 px, the band 3 px
    assert moved == pytest.approx((107.0, 50.0 - 2.0, 200.0, 200.0))
    # the Haar box's size does not matter, only its centre
    assert lag_corrected(box, (105.0, 40.0, 210.0, 210.0), 0.015) == pytest.approx((107.0, 48.0, 200.0, 200.0))


def test_the_offset_is_taken_in_the_upright_frame() -> None:
    box = (100.0, 50.0, 200.0, 200.0)
    turn = Turn.about(box, math.radians(90.0))
    raw = (110.0, 50.0, 200.0, 200.0)  # 10 px right in the image
    x, y, _, _ = lag_corrected(box, raw, 0.015, turn)
    # a quarter turn: the image's x offset is the upright frame's y offset (7 px beyond the band)
    assert abs(x - 100.0) < 1e-6 and abs(abs(y - 50.0) - 7.0) < 1e-6


def _gaze_of_a_swaying_head(band: float, monkeypatch: pytest.MonkeyPatch) -> np.ndarray:
    monkeypatch.setattr(pipeline_mod, "CORNER_LAG_BAND", band)
    actor = SyntheticActor(640, 480, 30.0, seed=0)
    tracker, gaze = Tracker(), []
    for i in range(150):
        p = actor.script_params(i)
        p["gaze_x_l"] = p["gaze_x_r"] = 0.0  # the eyes look straight ahead throughout
        p["head_x"], p["head_y"] = 320.0 + 70.0 * math.sin(2.0 * math.pi * i / 20.0), 240.0
        img, _ = actor.render_params(p, i)
        r = tracker.process(img, i / 30.0)
        if i >= 60 and r.channels.get("gaze_x") is not None:
            gaze.append(r.channels["gaze_x"])
    return np.asarray(gaze)


def test_a_swaying_head_does_not_move_the_gaze(monkeypatch: pytest.MonkeyPatch) -> None:
    """The head sways 70 px at 1.5 Hz with the eyes still: the stabilised box lags it, and with
    the corners on that box the lag read as gaze (sd 0.36 of the channel's range); without the
    lag beyond the band it is 0.26 (measured; 0.17 with a band of 0.015 W, which cost the static
    rows' gaze in marker mode)."""
    now = _gaze_of_a_swaying_head(pipeline_mod.CORNER_LAG_BAND, monkeypatch)
    before = _gaze_of_a_swaying_head(1e9, monkeypatch)  # the band never passed: the stabilised box
    assert len(now) >= 80 and len(before) >= 80
    assert float(before.std()) > 0.3 and float(now.std()) < 0.8 * float(before.std()), (now.std(), before.std())
