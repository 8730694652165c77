"""End to end: the synthetic actor's exact truth points in, channels follow its expression parameters."""

from __future__ import annotations

import pytest

synthetic = pytest.importorskip("server.sources.synthetic")

from server.tracking.processing import PostProcessor, ProcessingConfig  # noqa: E402
from server.tracking.result import PointObs, TrackResult  # noqa: E402


def _raw(actor, truth) -> TrackResult:
    return TrackResult(t=truth.t, width=actor.width, height=actor.height, face=truth.face_box,
                       points={k: PointObs(x, y) for k, (x, y) in truth.points.items()}, state="tracking")


def test_channels_follow_truth_params_after_calibration():
    actor = synthetic.SyntheticActor(320, 240, fps=30.0, seed=1, noise=0.0)
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    pp.calibrate_neutral(3)
    for i in range(3):  # the actor's neutral face, straight at the camera
        _, truth = actor.render_params({}, i)
        pp.process(_raw(actor, truth))
    assert pp.neutral.source == "calibrated"
    checked = 0
    for i in range(0, len(actor), 3):
        _, truth = actor.render(i)
        ch = pp.process(_raw(actor, truth)).channels
        p = truth.params
        # unequal gaze of the two eyes (vergence) changes the inter-pupil distance that normalises
        # the mouth and brow features: allow for that, it is small
        tol = 1e-6 + 2.0 * abs(p["gaze_x_l"] - p["gaze_x_r"]) * 19.0 / 80.0 / 0.15
        assert ch["mouth_open"] == pytest.approx(min(1.0, max(0.0, p["mouth_open"])), abs=tol)
        assert ch["mouth_wide"] == pytest.approx(max(-1.0, min(1.0, p["mouth_wide"])), abs=tol)
        for side in ("l", "r"):
            assert ch[f"brow_{side}_raise"] == pytest.approx(p[f"brow_{side}_raise"], abs=tol)
            assert ch[f"gaze_x_{side}"] == pytest.approx(p[f"gaze_x_{side}"], abs=1e-6)
        assert ch["head_roll"] == pytest.approx(p["head_roll"], abs=1e-6)
        assert ch["head_x"] == pytest.approx((p["head_x"] - actor.centre[0]) / (actor.width / 2), abs=1e-6)
        assert ch["head_y"] == pytest.approx((p["head_y"] - actor.centre[1]) / (actor.height / 2), abs=1e-6)
        if abs(p["head_roll"]) < 0.5:  # the truth box is the rotated face's bounding box
            assert ch["head_scale"] == pytest.approx(p["head_scale"], rel=0.01)
        checked += 1
    assert checked > 20
