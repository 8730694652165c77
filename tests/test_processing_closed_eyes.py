"""Closed eyes in the channels (processing/closed_eyes.py): a blink must not read as a brow raise,
a wink not as a wandering eye; the points stay the detectors'."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _scoring import read_frames

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker
from server.tracking.processing import PostProcessor, ProcessingConfig
from server.tracking.processing.closed_eyes import (CARRY_MAX, DELAY_S, FADE_S, FULL_AT, HOLD_S, ClosedEyes,
                                                    conjugate_gaze)
from server.tracking.processing.testing import make_face
from server.tracking.result import PointObs, TrackResult

DT = 1 / 30
IPD = 80.0
SHIFT = np.array([[1.0, 0.0, 5.0], [0.0, 1.0, -3.0]])  # the head moved 5 px right, 3 px up


def _open_frames(eyes: ClosedEyes, n: int = 12, p: tuple[float, float] = (100.0, 50.0)) -> float:
    t = 0.0
    for k in range(n):
        t = k * DT
        assert eyes.pupils({"pupil_l": p, "pupil_r": (20.0, 50.0)}, {"l": 0.0, "r": 0.0}, t) is None
    return t


# -- ClosedEyes --------------------------------------------------------------------------------

def test_a_shut_eye_has_its_open_pupil() -> None:
    eyes = ClosedEyes()
    t = _open_frames(eyes)
    out = eyes.pupils({"pupil_l": (100.0, 56.0), "pupil_r": (20.0, 50.0)}, {"l": 1.0, "r": 0.0}, t + DT)
    assert out is not None and set(out) == {"pupil_l"}  # the open eye keeps its detected pupil
    assert out["pupil_l"] == pytest.approx((100.0, 50.0))


def test_a_half_closed_eye_blends_in_proportion() -> None:
    eyes = ClosedEyes()
    t = _open_frames(eyes)
    w = 0.5 * FULL_AT  # half way to a full replacement
    out = eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": w, "r": None}, t + DT)
    assert out["pupil_l"] == pytest.approx((100.0, 53.0))


def test_the_anchor_is_the_open_pupil_from_before_the_lid_started_to_pull() -> None:
    """The detected pupil starts to follow the lid a frame or two before the aperture reads a
    closure: the anchor is the open average DELAY_S before, not the last open frame's."""
    eyes = ClosedEyes()
    t = _open_frames(eyes, n=30)
    t += DT
    eyes.pupils({"pupil_l": (100.0, 53.0)}, {"l": 0.0}, t)  # still reads open, already pulled
    out = eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": 1.0}, t + DT)
    assert DELAY_S >= DT
    assert out["pupil_l"][1] == pytest.approx(50.0, abs=0.01)


def test_the_anchor_moves_with_the_head() -> None:
    eyes = ClosedEyes()
    t = _open_frames(eyes)
    out = eyes.pupils({"pupil_l": (105.0, 53.0)}, {"l": 1.0}, t + DT, SHIFT, face_w=180.0)
    assert out["pupil_l"] == pytest.approx((105.0, 47.0))


def test_a_head_moving_fast_during_the_closure_keeps_the_detected_pupil() -> None:
    """Fast head moves make the anchor a guess (and come with false closures in warm light)."""
    eyes = ClosedEyes()
    t = _open_frames(eyes)
    face_w = 180.0
    step = np.array([[1.0, 0.0, 0.06 * face_w], [0.0, 1.0, 0.0]])  # 0.06 face widths a frame
    kept = []
    for k in range(1, 5):
        out = eyes.pupils({"pupil_l": (100.0 + 0.06 * face_w * k, 56.0)}, {"l": 1.0}, t + k * DT, step, face_w)
        kept.append(out is None)
    assert 0.06 * 2 <= CARRY_MAX < 0.06 * 3
    assert kept == [False, False, True, True]


def test_a_long_closure_fades_back_to_the_detected_pupil() -> None:
    """Longer than a blink: more likely a squint or a false closure than a shut eye."""
    eyes = ClosedEyes()
    t0 = _open_frames(eyes) + DT
    ys = {}
    for k in range(int((HOLD_S + FADE_S) / DT) + 3):
        t = t0 + k * DT
        out = eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": 1.0}, t)
        ys[round(t - t0, 3)] = None if out is None else out["pupil_l"][1]
    assert ys[0.0] == pytest.approx(50.0)
    assert all(v == pytest.approx(50.0) for dt, v in ys.items() if dt <= HOLD_S)
    mid = min(ys, key=lambda dt: abs(dt - (HOLD_S + FADE_S / 2)))
    assert 52.0 < ys[mid] < 54.0
    assert ys[max(ys)] is None


def test_no_anchor_no_corners_no_change() -> None:
    eyes = ClosedEyes()
    assert eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": 1.0, "r": 1.0}, 0.0) is None  # never seen open
    _open_frames(eyes)
    assert eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": None}, 1.0) is None  # not measured
    assert eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": 1.0}, math.nan) is None
    eyes.reset()
    assert eyes.anchor("l") is None


def test_a_time_gap_forgets_the_anchor() -> None:
    eyes = ClosedEyes()
    t = _open_frames(eyes)
    assert eyes.pupils({"pupil_l": (100.0, 56.0)}, {"l": 1.0}, t + 5.0) is None


# -- conjugate gaze ------------------------------------------------------------------------------

def test_a_winking_eye_looks_where_the_open_one_looks() -> None:
    ch = {"gaze_x_l": 0.8, "gaze_x_r": -0.2, "gaze_x": 0.3}
    conjugate_gaze(ch, {"l": 1.0, "r": 0.0})
    assert ch == pytest.approx({"gaze_x_l": -0.2, "gaze_x_r": -0.2, "gaze_x": -0.2})


def test_open_eyes_keep_their_gaze_and_shut_ones_meet_half_way() -> None:
    ch = {"gaze_x_l": 0.8, "gaze_x_r": -0.2, "gaze_x": 0.3}
    conjugate_gaze(ch, {"l": 0.0, "r": 0.0})
    assert ch == {"gaze_x_l": 0.8, "gaze_x_r": -0.2, "gaze_x": 0.3}
    conjugate_gaze(ch, {"l": 0.5, "r": 0.5})
    assert ch["gaze_x"] == pytest.approx(0.3)
    assert ch["gaze_x_l"] == pytest.approx(0.55) and ch["gaze_x_r"] == pytest.approx(0.05)
    ch = {"gaze_x_l": None, "gaze_x_r": -0.2, "gaze_x": -0.2}
    conjugate_gaze(ch, {"l": 1.0, "r": 0.0})
    assert ch == {"gaze_x_l": None, "gaze_x_r": -0.2, "gaze_x": -0.2}


# -- PostProcessor ------------------------------------------------------------------------------

def _pulled(raw: TrackResult, side: str, dx: float, dy: float) -> TrackResult:
    """``raw`` with pupil ``side`` moved by (dx, dy) IPD: the lash line the detector finds."""
    p = raw.points[f"pupil_{side}"]
    raw.points[f"pupil_{side}"] = PointObs(p.x + dx * IPD, p.y + dy * IPD, p.conf, p.valid)
    return raw


def _blink_run(closed_eyes: bool, side: str = "l", dx: float = 0.0, dy: float = 0.06, **expr: float
               ) -> tuple[dict, dict, TrackResult]:
    cfg = ProcessingConfig(closed_eyes=closed_eyes, smoothing="none")
    pp = PostProcessor(cfg)
    for k in range(20):
        before = pp.process(make_face(t=k * DT, ipd=IPD, **expr))
    raw = _pulled(make_face(t=20 * DT, ipd=IPD, **{f"blink_{side}": 1.0}, **expr), side, dx, dy)
    after = pp.process(raw)
    return before.channels, after.channels, after


def test_a_blink_does_not_raise_the_brow() -> None:
    before, after, out = _blink_run(True, brow_l=0.3)
    assert after["eye_blink_l"] == pytest.approx(1.0, abs=0.01)
    assert after["brow_l_raise"] == pytest.approx(before["brow_l_raise"], abs=0.02)
    assert after["brow_l_raise"] == pytest.approx(0.3, abs=0.02)
    # the points are the detector's: the pupil on the lash line
    assert out.points["pupil_l"].y == pytest.approx(make_face(ipd=IPD).points["pupil_l"].y + 0.06 * IPD)
    # ... and without closed_eyes the lash line reads as a raise of 0.06 / 0.15
    before, after, _ = _blink_run(False, brow_l=0.3)
    assert after["brow_l_raise"] - before["brow_l_raise"] == pytest.approx(0.4, abs=0.03)


def test_a_wink_keeps_the_winking_eye_on_the_open_eyes_gaze() -> None:
    before, after, _ = _blink_run(True, side="r", dx=0.08, dy=0.03, gaze=0.4)
    assert after["gaze_x_r"] == pytest.approx(after["gaze_x_l"], abs=1e-9)
    assert after["gaze_x"] == pytest.approx(before["gaze_x"], abs=0.02)
    _, after, _ = _blink_run(False, side="r", dx=0.08, dy=0.03, gaze=0.4)
    assert abs(after["gaze_x_r"] - after["gaze_x_l"]) > 0.3


def test_closed_eyes_is_a_live_option() -> None:
    pp = PostProcessor(ProcessingConfig(smoothing="none"))
    pp.set_option("closed_eyes", False)
    assert pp.config.closed_eyes is False
    for k in range(20):
        before = pp.process(make_face(t=k * DT, ipd=IPD))
    after = pp.process(_pulled(make_face(t=20 * DT, ipd=IPD, blink_l=1.0), "l", 0.0, 0.06))
    assert after.channels["brow_l_raise"] - before.channels["brow_l_raise"] == pytest.approx(0.4, abs=0.03)


# -- the whole tracker ---------------------------------------------------------------------------

def _synthetic_closure_errors(closed_eyes: bool) -> tuple[float, float, float]:
    """Brow channel error during the synthetic actor's blinks (the open frames' offset removed: the
    population neutral is not the actor's), and the winking eye's gaze minus the open eye's."""
    actor = SyntheticActor(640, 480, 30.0, seed=0)
    tracker = Tracker(TrackerConfig(processing={"closed_eyes": closed_eyes}))
    d, shut, wink = [], [], []
    for i in range(min(actor.n_frames, 15 * 30)):
        img, truth = actor.render(i)
        ch = tracker.process(img, truth.t).channels
        p = truth.params
        d.append([ch["brow_l_raise"] - p["brow_l_raise"], ch["brow_r_raise"] - p["brow_r_raise"]])
        shut.append(max(p["blink_l"], p["blink_r"]) > 0.3)
        if p["blink_l"] > 0.5 and p["blink_r"] < 0.1:
            wink.append(abs(ch["gaze_x_l"] - ch["gaze_x_r"]))
    d, shut = np.array(d, float), np.array(shut)
    err = np.abs(d - np.median(d[~shut], axis=0))
    return float(err[shut].mean()), float(err[~shut].mean()), float(np.mean(wink))


@pytest.mark.slow
def test_the_synthetic_actors_blinks_leave_the_brows_alone() -> None:
    """Exact truth: the brows do not move in the script's blinks.  Measured: the brow channels' error
    during closures 0.32 without closed_eyes, 0.15 with it (0.12 on open frames); the wink's
    gaze difference 0.033 -> 0.007."""
    on_shut, on_open, on_wink = _synthetic_closure_errors(True)
    off_shut, _, off_wink = _synthetic_closure_errors(False)
    assert on_shut < 0.6 * off_shut
    assert on_shut < on_open + 0.07
    assert on_wink < 0.5 * off_wink and on_wink < 0.02


def _blink_excursion(frames: list[np.ndarray], fps: float, closed_eyes: bool) -> float:
    """Largest brow channel change during a closure (eye_blink >= 0.5) against the mean of the 4 open
    frames either side of it, the median over the clip's closures and both brows (live tracking)."""
    tracker = Tracker(TrackerConfig(processing={"closed_eyes": closed_eyes}))
    rows = [tracker.process(frame, i / fps).channels for i, frame in enumerate(frames)]
    closed = [max(c["eye_blink_l"] or 0.0, c["eye_blink_r"] or 0.0) >= 0.5 for c in rows]
    out = []
    k = 0
    while k < len(rows):
        if not closed[k]:
            k += 1
            continue
        j = k
        while j < len(rows) and closed[j]:
            j += 1
        ctx = [n for n in range(max(0, k - 8), k) if not closed[n]][-4:] + \
              [n for n in range(j, min(len(rows), j + 8)) if not closed[n]][:4]
        for name in ("brow_l_raise", "brow_r_raise"):
            base = float(np.mean([rows[n][name] for n in ctx]))
            out.append(max(abs(rows[n][name] - base) for n in range(k, j)))
        k = j
    assert out, "no closure found"
    return float(np.median(out))


@pytest.mark.slow
def test_real_blinks_leave_the_brows_alone(shared_data: Path) -> None:
    """lp_d18's two blinks (a still head, brows at rest): measured 0.36 -> 0.07 offline, live alike."""
    frames = read_frames(shared_data / "clips" / "lp_d18.mp4")
    fps = float(json.loads((shared_data / "reference" / "lp_d18.json").read_text())["fps"])
    on = _blink_excursion(frames, fps, True)
    off = _blink_excursion(frames, fps, False)
    assert off > 0.25
    assert on < 0.15 and on < 0.5 * off

