"""PupilPrior: pupils checked against the brow markers' head frame (synthetic geometry, exact truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.tracking.markers.pupil_prior import RELEARN_FRAMES, RELEARN_SHARE, PupilPrior
from server.tracking.result import PointObs

IPD = 90.0
# brow markers relative to the eye-line centre, in IPD (u right = actor's left, v up)
BROWS = {"brow_l_inner": (0.22, 0.30), "brow_l_mid": (0.65, 0.36), "brow_l_outer": (0.88, 0.23),
         "brow_r_inner": (-0.22, 0.30), "brow_r_mid": (-0.65, 0.36), "brow_r_outer": (-0.88, 0.23)}


def _face(cx: float, cy: float, scale: float = 1.0, roll_deg: float = 0.0,
          raise_ipd: float = 0.0) -> tuple[dict[str, PointObs], dict[str, PointObs]]:
    """True pupils and brow markers of a face at (cx, cy) with the given scale, roll, brow raise."""
    a = math.radians(roll_deg)
    ax, up = np.array([math.cos(a), math.sin(a)]), np.array([math.sin(a), -math.cos(a)])
    ipd = IPD * scale

    def at(u: float, v: float) -> PointObs:
        p = np.array([cx, cy]) + ipd * (u * ax + v * up)
        return PointObs(float(p[0]), float(p[1]))

    brows = {n: at(u, v + raise_ipd) for n, (u, v) in BROWS.items()}
    return {"pupil_l": at(0.5, 0.0), "pupil_r": at(-0.5, 0.0)}, brows


def _noisy(p: dict[str, PointObs], rng: np.random.Generator, sigma: float) -> dict[str, PointObs]:
    return {n: PointObs(o.x + rng.normal(0, sigma), o.y + rng.normal(0, sigma)) for n, o in p.items()}


def _err(p: dict[str, PointObs], truth: dict[str, PointObs], name: str) -> float:
    return math.hypot(p[name].x - truth[name].x, p[name].y - truth[name].y) / IPD


def _warm(prior: PupilPrior, rng: np.random.Generator, frames: int = 40) -> None:
    for i in range(frames):
        truth, brows = _face(320 + 2 * i, 240, roll_deg=3.0)
        prior.update(_noisy(truth, rng, 1.0), brows)


def test_separation_follows_the_brow_span_through_scale_and_roll() -> None:
    rng = np.random.default_rng(1)
    prior = PupilPrior()
    _warm(prior, rng)
    seps_in, seps_out = [], []
    for i in range(60):
        scale = 1.0 + 0.15 * math.sin(i / 8)          # head moves towards/away from the camera
        truth, brows = _face(300, 250, scale=scale, roll_deg=8 * math.sin(i / 10), raise_ipd=0.08 * (i % 2))
        meas = _noisy(truth, rng, 3.0)                 # detector noise ~0.03 IPD per coordinate
        out = prior.update(meas, brows)
        true_sep = IPD * scale

        def sep(p: dict[str, PointObs]) -> float:
            return math.hypot(p["pupil_l"].x - p["pupil_r"].x, p["pupil_l"].y - p["pupil_r"].y)

        seps_in.append(abs(sep(meas) - true_sep) / true_sep)
        seps_out.append(abs(sep(out) - true_sep) / true_sep)
    assert prior.constrained > 50
    assert float(np.mean(seps_out)) < 0.3 * float(np.mean(seps_in))
    assert float(np.mean(seps_out)) < 0.01


def test_midpoint_is_the_detectors_so_brow_raise_and_gaze_pass() -> None:
    rng = np.random.default_rng(2)
    prior = PupilPrior()
    _warm(prior, rng)
    truth, brows = _face(360, 240, roll_deg=3.0, raise_ipd=0.1)  # brows raised: pupils stay
    gazed = {n: PointObs(p.x + 8.0, p.y) for n, p in truth.items()}  # both eyes look right
    out = prior.update(gazed, brows)
    for n in ("pupil_l", "pupil_r"):
        assert _err(out, gazed, n) < 0.02


def test_a_pupil_on_the_lid_is_rebuilt_from_the_other_eye() -> None:
    rng = np.random.default_rng(3)
    prior = PupilPrior()
    _warm(prior, rng)
    truth, brows = _face(400, 240, roll_deg=3.0)
    meas = dict(truth)
    meas["pupil_r"] = PointObs(truth["pupil_r"].x, truth["pupil_r"].y + 0.18 * IPD)  # lower lid
    out = prior.update(meas, brows)
    assert prior.outliers == 1
    assert _err(out, truth, "pupil_r") < 0.03
    assert _err(out, truth, "pupil_l") < 1e-9


def test_with_the_brows_lowering_the_eye_that_jumps_is_the_outlier() -> None:
    # a squint: both brows drop 0.12 IPD over 12 frames, then the right pupil slides 0.10 IPD
    # down onto the lower lid.  The correct left eye's height above its brow has changed more
    # (by the brow motion) than the wrong right eye's (brow motion minus the error): the
    # departures alone would rebuild the correct eye from the wrong one.  The brow motion is
    # continuous, the error is a jump: the right eye is the outlier.
    rng = np.random.default_rng(5)
    prior = PupilPrior()
    _warm(prior, rng)
    for i in range(12):
        truth, brows = _face(400, 240, roll_deg=3.0, raise_ipd=-0.01 * (i + 1))
        prior.update(_noisy(truth, rng, 0.3), brows)
    assert prior.outliers == 0
    truth, brows = _face(400, 240, roll_deg=3.0, raise_ipd=-0.12)
    meas = {"pupil_l": truth["pupil_l"],
            "pupil_r": PointObs(truth["pupil_r"].x, truth["pupil_r"].y + 0.10 * IPD)}
    out = prior.update(meas, brows)
    assert prior.outliers == 1
    assert _err(out, truth, "pupil_l") < 1e-9
    assert _err(out, truth, "pupil_r") < 0.03
    # brows at rest: the eye that departed from its running height is the outlier (as before)
    prior2 = PupilPrior()
    _warm(prior2, np.random.default_rng(5))
    truth, brows = _face(400, 240, roll_deg=3.0)
    meas = {"pupil_l": truth["pupil_l"],
            "pupil_r": PointObs(truth["pupil_r"].x, truth["pupil_r"].y + 0.15 * IPD)}
    out = prior2.update(meas, brows)
    assert _err(out, truth, "pupil_l") < 1e-9 and _err(out, truth, "pupil_r") < 0.03


def test_a_pupil_beside_the_eye_is_rebuilt_and_both_off_are_dropped() -> None:
    rng = np.random.default_rng(4)
    prior = PupilPrior()
    _warm(prior, rng)
    truth, brows = _face(400, 240, roll_deg=3.0)
    meas = dict(truth)
    meas["pupil_l"] = PointObs(truth["pupil_l"].x + 0.7 * IPD, truth["pupil_l"].y)
    out = prior.update(meas, brows)
    assert _err(out, truth, "pupil_l") < 0.03
    shifted = {n: PointObs(p.x + 0.8 * IPD, p.y) for n, p in truth.items()}  # ROIs beside both eyes
    out = prior.update(shifted, brows)
    assert "pupil_l" not in out and "pupil_r" not in out
    assert prior.rejected == 1


def test_a_pair_off_its_place_with_a_changed_separation_is_dropped_a_gaze_is_not() -> None:
    rng = np.random.default_rng(6)
    prior = PupilPrior()
    _warm(prior, rng)
    truth, brows = _face(400, 240, roll_deg=3.0)
    # a wide gaze: both pupils 0.22 IPD towards the image right, the separation unchanged
    gaze = {n: PointObs(p.x + 0.22 * IPD, p.y, 0.7) for n, p in truth.items()}
    out = prior.update(gaze, brows)
    assert "pupil_l" in out and "pupil_r" in out and prior.rejected == 0
    assert abs(out["pupil_l"].x - gaze["pupil_l"].x) < 0.02 * IPD
    # a lagging face box: both detections ~0.25 IPD off, 0.14 IPD apart from each other's move
    lag = {"pupil_l": PointObs(truth["pupil_l"].x + 0.29 * IPD, truth["pupil_l"].y, 0.4),
           "pupil_r": PointObs(truth["pupil_r"].x + 0.15 * IPD, truth["pupil_r"].y, 0.4)}
    out = prior.update(lag, brows)
    assert "pupil_l" not in out and "pupil_r" not in out
    assert prior.rejected == 1


def test_passes_through_without_brows_one_pupil_or_before_warm_up() -> None:
    prior = PupilPrior(min_frames=5)
    truth, brows = _face(300, 240)
    off = {"pupil_l": PointObs(truth["pupil_l"].x + 30, truth["pupil_l"].y), "pupil_r": truth["pupil_r"]}
    assert prior.update(off, brows) == off                      # warm-up: nothing learnt yet
    for _ in range(10):
        prior.update(truth, brows)
    assert prior.update(off, {}) == off                         # no brow markers: no frame
    one = {"pupil_r": truth["pupil_r"]}
    assert prior.update(one, brows) == one                      # a missing pupil is not invented
    no_span = {n: p for n, p in brows.items() if n.endswith("inner")}
    assert prior.update(off, no_span) == off                    # inner pair only: span not stable


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError):
        PupilPrior(gate=0.0)
    with pytest.raises(ValueError):
        PupilPrior(history=0)
    with pytest.raises(ValueError):
        PupilPrior(relearn_frames=0)


def test_a_prior_learnt_on_a_wrong_eye_relearns_once_the_detector_is_right() -> None:
    """The stream starts with the right pupil on a hair strand 0.45 IPD outward (the detector
    fooled for the first second): the prior learns that as the eye's place.  When the detector
    finds the eye, every frame is an outlier against the learnt place; without relearning the
    prior would rebuild the correct pupil into the wrong place for good.  After RELEARN_FRAMES
    outlier frames in a row it forgets and learns again, and the correct pupils pass."""
    rng = np.random.default_rng(9)
    prior = PupilPrior()
    for i in range(40):
        truth, brows = _face(320 + i, 240, roll_deg=3.0)
        meas = _noisy(truth, rng, 1.0)
        meas["pupil_r"] = PointObs(meas["pupil_r"].x - 0.45 * IPD, meas["pupil_r"].y)
        prior.update(meas, brows)
    errs = []
    for i in range(40, 40 + RELEARN_FRAMES + 40):
        truth, brows = _face(320 + i, 240, roll_deg=3.0)
        out = prior.update(_noisy(truth, rng, 1.0), brows)
        errs.append(_err(out, truth, "pupil_r"))
    # at first the learnt (wrong) place wins: the correct detection is rebuilt 0.45 IPD off (the
    # odd frame that the noise lets pass as consistent is pushed 0.2 IPD off by the wrong ratio)
    assert np.median(errs[: RELEARN_FRAMES - 1]) > 0.4
    assert prior.relearned == 1
    # within about a second the detector's pupils pass and are learnt as the place
    late = errs[int(RELEARN_FRAMES / RELEARN_SHARE) + 1:]
    assert len(late) > 20 and max(late) < 0.05, errs
    assert prior.state() is not None


def test_a_detector_error_shorter_than_relearn_frames_keeps_the_medians() -> None:
    rng = np.random.default_rng(10)
    prior = PupilPrior()
    _warm(prior, rng)
    st = prior.state()
    run = int(RELEARN_SHARE * RELEARN_FRAMES) - 1  # a pupil on the lid for 23 frames (0.77 s at 30 fps)
    for i in range(run):
        truth, brows = _face(400, 240, roll_deg=3.0)
        meas = dict(truth)
        meas["pupil_l"] = PointObs(truth["pupil_l"].x, truth["pupil_l"].y + 0.15 * IPD)
        out = prior.update(meas, brows)
        assert _err(out, truth, "pupil_l") < 0.03  # rebuilt from the other eye every frame
    assert prior.relearned == 0 and prior.state() == st
    for _ in range(RELEARN_FRAMES):
        prior.update(truth, brows)
    # a shadowed stretch of the dev clips' kind: runs of lid-following frames between consistent
    # ones, under RELEARN_SHARE of any RELEARN_FRAMES window
    for k in range(4 * RELEARN_FRAMES):
        prior.update(meas if k % 10 < 6 else truth, brows)
    assert prior.relearned == 0 and prior.state() is not None


# -- learnt over a whole input (offline tracking's first pass) ----------------------------------

def _span_ratio() -> float:
    """The synthetic face's true IPD / brow span (mean of the mid and outer pairs' vectors)."""
    return 1.0 / (0.5 * ((0.65 + 0.65) + (0.88 + 0.88)))


def test_state_is_none_before_min_frames_then_the_relations_medians() -> None:
    prior = PupilPrior(min_frames=5)
    truth, brows = _face(300, 240, roll_deg=4.0)
    for _ in range(4):
        prior.update(truth, brows)
    assert prior.state() is None
    prior.update(truth, brows)
    st = prior.state()
    assert st is not None and st.frames == 5
    assert st.ratio == pytest.approx(_span_ratio(), rel=1e-9)
    assert st.dh == pytest.approx(0.0, abs=1e-9)            # both pupils equally far below their brows
    assert st.hl == pytest.approx(st.hr, abs=1e-9) and st.hl < 0
    assert st.angle == pytest.approx(0.0, abs=1e-9)         # pupil line parallel to the brow line


def test_rewind_keeps_the_medians_and_resets_the_counters() -> None:
    rng = np.random.default_rng(8)
    prior = PupilPrior()
    for i in range(200):                                     # priming pass over an input's start
        truth, brows = _face(320 + i, 240, roll_deg=3.0)
        prior.update(_noisy(truth, rng, 1.0), brows)
    st = prior.state()
    assert st is not None and prior.constrained > 0
    prior.rewind()
    assert prior.state() == st and prior.constrained == prior.outliers == prior.rejected == 0
    fresh = PupilPrior()
    truth, brows = _face(400, 250, roll_deg=3.0)
    wide = {"pupil_l": PointObs(truth["pupil_l"].x + 0.06 * IPD, truth["pupil_l"].y),
            "pupil_r": PointObs(truth["pupil_r"].x - 0.06 * IPD, truth["pupil_r"].y)}   # 12 % too wide
    assert fresh.update(wide, brows) == wide                 # a live prior waits for min_frames
    out = prior.update(wide, brows)                          # the primed one constrains at once
    sep = math.hypot(out["pupil_l"].x - out["pupil_r"].x, out["pupil_l"].y - out["pupil_r"].y)
    assert abs(sep - IPD) < 0.03 * IPD                       # 0.8 x k x span + 0.2 x measured
    assert prior.constrained == 1
    prior.reset()                                            # reset forgets the medians too
    assert prior.state() is None
