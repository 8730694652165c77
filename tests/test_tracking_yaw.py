"""The head's turn read from the brows' inner ends, and the mouth top / bottom it moves (``yaw.py``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _scoring import read_frames

from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker
from server.tracking.result import PointObs
from server.tracking.yaw import BOTTOM_GAIN, HOLD_S, MAX_CUE, TAU_S, TOP_GAIN, YawParallax, turn_cue

IPD = 100.0


def _face(shift: float = 0.0, angle_deg: float = 0.0, centre=(320.0, 240.0)) -> dict[str, PointObs]:
    """A frontal face (pupils 100 px apart) whose two inner brow ends are moved ``shift`` IPD
    along the eye line (image-right, the actor's left), the whole face turned ``angle_deg``."""
    local = {
        "pupil_l": (50.0, 0.0), "pupil_r": (-50.0, 0.0),
        "eye_l_inner": (28.0, 2.0), "eye_l_outer": (72.0, 2.0),
        "eye_r_inner": (-28.0, 2.0), "eye_r_outer": (-72.0, 2.0),
        "brow_l_inner": (22.0 + shift * IPD, -40.0), "brow_r_inner": (-22.0 + shift * IPD, -40.0),
        "mouth_l": (45.0, 110.0), "mouth_r": (-45.0, 110.0),
        "mouth_top": (0.0, 95.0), "mouth_bottom": (0.0, 125.0),
    }
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return {k: PointObs(centre[0] + c * x - s * y, centre[1] + s * x + c * y, 0.8) for k, (x, y) in local.items()}


def _moved(before: dict[str, PointObs], after: dict[str, PointObs], name: str) -> np.ndarray:
    return np.array([after[name].x - before[name].x, after[name].y - before[name].y])


def test_a_frontal_face_has_no_cue_and_nothing_moves() -> None:
    pts = _face()
    assert turn_cue(pts) == pytest.approx(0.0, abs=1e-12)
    out = dict(pts)
    assert YawParallax().apply(out, 0.0) == pytest.approx(0.0, abs=1e-12)
    for name in ("mouth_top", "mouth_bottom"):
        assert np.allclose(_moved(pts, out, name), 0.0)


@pytest.mark.parametrize("angle", [0.0, 30.0, -50.0])
def test_brows_shifted_together_move_the_top_and_bottom_along_the_corners_line_by_their_gains(angle: float) -> None:
    """The inner brow ends 0.05 IPD to the actor's left of a symmetric face: the top moves
    TOP_GAIN x 0.05 IPD and the bottom BOTTOM_GAIN x 0.05 IPD towards the left corner, at any
    roll; confidence and validity stay the detector's; the corners do not move."""
    pts = _face(0.05, angle)
    assert turn_cue(pts) == pytest.approx(0.05)
    out = dict(pts)
    assert YawParallax().apply(out, 0.0) == pytest.approx(0.05)
    a = math.radians(angle)
    along = np.array([math.cos(a), math.sin(a)])
    for name, gain in (("mouth_top", TOP_GAIN), ("mouth_bottom", BOTTOM_GAIN)):
        assert np.allclose(_moved(pts, out, name), gain * 0.05 * IPD * along), name
        assert out[name].conf == pts[name].conf and out[name].valid == pts[name].valid
    for name in ("mouth_l", "mouth_r", "brow_l_inner", "pupil_l"):
        assert out[name] is pts[name]


def test_only_the_brows_common_shift_counts() -> None:
    """One brow's inner end further in and the other's further out by the same amount (a frown
    draws both in, a wider brow gap both out): no common shift, no cue."""
    pts = _face()
    pts["brow_l_inner"] = PointObs(pts["brow_l_inner"].x - 8.0, pts["brow_l_inner"].y)
    pts["brow_r_inner"] = PointObs(pts["brow_r_inner"].x + 8.0, pts["brow_r_inner"].y)
    assert turn_cue(pts) == pytest.approx(0.0, abs=1e-12)


def test_the_cue_is_low_passed_by_the_frames_timestamps() -> None:
    """A step of the cue at t = 0 (after a still, frontal second): after TAU_S the filter has
    come 1 - 1/e of the way, at 30 fps as at 60."""
    for fps in (30.0, 60.0):
        yp = YawParallax()
        for i in range(int(fps) + 1):
            yp.update(_face(0.0), i / fps - 1.0)   # the last at t = 0
        n = round(TAU_S * fps)
        for i in range(1, n + 1):
            cue = yp.update(_face(0.1), i / fps)   # t = TAU_S at the last
        assert cue == pytest.approx(0.1 * (1.0 - math.exp(-1.0)), rel=1e-6), fps


def test_a_missing_cue_holds_then_is_forgotten() -> None:
    """The brows missing: the last cue keeps moving the mouth for HOLD_S, then nothing moves."""
    yp = YawParallax()
    yp.apply(_face(0.05), 0.0)
    no_brows = {k: v for k, v in _face().items() if not k.startswith("brow")}
    held = dict(no_brows)
    assert yp.apply(held, 0.5 * HOLD_S) == pytest.approx(0.05)
    assert held["mouth_top"].x > no_brows["mouth_top"].x
    late = dict(no_brows)
    assert yp.apply(late, 2.0 * HOLD_S) is None
    assert late["mouth_top"] is no_brows["mouth_top"]
    # and a cue seen again starts afresh from its own value
    assert yp.apply(_face(-0.03), 2.0 * HOLD_S + 0.04) == pytest.approx(-0.03)


def test_the_cue_is_bounded_and_time_going_back_restarts_it() -> None:
    yp = YawParallax()
    assert yp.update(_face(0.6), 1.0) == pytest.approx(MAX_CUE)
    assert yp.update(_face(-0.02), 0.0) == pytest.approx(-0.02)  # a new source's clock
    yp.reset()
    assert yp.cue is None


def test_without_corners_or_pupils_nothing_moves() -> None:
    for drop in ("mouth_l", "pupil_r"):
        pts = {k: v for k, v in _face(0.05).items() if k != drop}
        out = dict(pts)
        assert YawParallax().apply(out, 0.0) is None
        assert out["mouth_top"] is pts["mouth_top"]


def _track(frames: list[np.ndarray], fps: float, config: TrackerConfig) -> list[dict]:
    tr = Tracker(config)
    return [{k: (p.x, p.y) for k, p in (tr.process(f, i / fps).points or {}).items()} for i, f in enumerate(frames)]


def test_on_a_turning_head_the_mouth_midline_points_come_nearer_the_reference(shared_data) -> None:
    """lp_d12 (the actress turns her head): the top's and bottom's error along the corners' line
    (against the reference, in IPD) is smaller with the turn read from the brows than without
    (measured 0.051 -> 0.035 RMS, post-processing on; the bound leaves room for noise)."""
    doc = json.loads((shared_data / "reference" / "lp_d12.json").read_text())
    ref = {f["i"]: f for f in doc["frames"]}
    frames = read_frames(shared_data / "clips" / "lp_d12.mp4")
    errs = {}
    for on in (True, False):
        cfg = TrackerConfig()
        cfg.mouth.yaw_parallax = on
        e = []
        for i, p in enumerate(_track(frames, float(doc["fps"]), cfg)):
            f = ref.get(i)
            if f is None or f["face"] is None or not {"mouth_l", "mouth_r", "mouth_top", "mouth_bottom"} <= set(p):
                continue
            r = f["points"]
            u = np.subtract(p["mouth_l"], p["mouth_r"])
            u /= np.linalg.norm(u)
            ipd = float(np.linalg.norm(np.subtract(r["pupil_l"], r["pupil_r"])))
            for n in ("mouth_top", "mouth_bottom"):
                e.append(float(np.dot(np.subtract(r[n], p[n]), u)) / ipd)
        assert len(e) > 200
        errs[on] = float(np.sqrt(np.mean(np.square(e))))
    assert errs[True] < 0.9 * errs[False], errs


def test_after_a_held_gap_the_filter_catches_up_by_the_time_since_the_last_cue() -> None:
    """The cue measured at 0, then missing for 0.4 s (held), then measured again: the filter
    moves by the whole gap's weight, not by one frame's."""
    yp = YawParallax()
    yp.update(_face(0.0), 0.0)
    no_brows = {k: v for k, v in _face().items() if not k.startswith("brow")}
    for i in range(1, 12):
        yp.update(no_brows, i / 30.0)
    got = yp.update(_face(0.1), 0.4)
    assert got == pytest.approx(0.1 * (1.0 - math.exp(-0.4 / TAU_S)), rel=1e-9)
