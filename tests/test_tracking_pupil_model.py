"""PupilModel: the IPD follows the brows' span (face scale), not the pupils' noise."""

from __future__ import annotations

import math

import numpy as np

from server.tracking.pupil_model import PupilModel
from server.tracking.result import PointObs


def _face(scale: float, ipd_noise: float = 0.0, brow_raise: float = 0.0, cx: float = 200.0) -> dict[str, PointObs]:
    """A level face: pupils +-30*scale (+ noise), brows above them."""
    half = 30.0 * scale * (1.0 + ipd_noise)
    pts = {"pupil_l": PointObs(cx + half, 100.0), "pupil_r": PointObs(cx - half, 100.0)}
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        for name, u in (("inner", 14.0), ("mid", 40.0), ("outer", 55.0)):
            pts[f"brow_{side}_{name}"] = PointObs(cx + sgn * u * scale, 100.0 - (20.0 + brow_raise) * scale)
    return pts


def _ipd(p: dict[str, PointObs]) -> float:
    return math.hypot(p["pupil_l"].x - p["pupil_r"].x, p["pupil_l"].y - p["pupil_r"].y)


def test_detector_ipd_noise_is_smoothed_but_midpoint_kept() -> None:
    rng = np.random.default_rng(1)
    m = PupilModel(tau_s=0.5)
    raw_err, out_err = [], []
    for i in range(150):
        noise = float(rng.normal(0.0, 0.05))
        p = _face(1.0, noise)
        q = m.update(p, i / 30.0)
        raw_err.append(abs(_ipd(p) - 60.0))
        out_err.append(abs(_ipd(q) - 60.0))
        assert math.isclose(q["pupil_l"].x + q["pupil_r"].x, p["pupil_l"].x + p["pupil_r"].x, abs_tol=1e-9)
        assert q["pupil_l"].y == p["pupil_l"].y and q["brow_l_mid"] is p["brow_l_mid"]
    assert np.mean(out_err[30:]) < 0.5 * np.mean(raw_err[30:])


def test_scale_change_followed_at_once_and_brow_raise_does_not_leak() -> None:
    m = PupilModel(tau_s=0.5)
    for i in range(30):
        m.update(_face(1.0), i / 30.0)
    q = m.update(_face(1.2), 1.0)  # a step towards the camera: brows and pupils scale alike
    assert math.isclose(_ipd(q), 72.0, rel_tol=1e-6)
    # a brow raise with a detector IPD glitch: the raise moves brows up, not apart
    q = m.update(_face(1.2, ipd_noise=0.1, brow_raise=8.0), 1.0 + 1 / 30.0)
    assert abs(_ipd(q) - 72.0) < 0.1 * 7.2


def test_missing_points_pass_through_and_reset() -> None:
    m = PupilModel()
    p = _face(1.0)
    del p["pupil_r"]
    assert m.update(p, 0.0) == p
    m.reset()
    q = m.update(_face(1.0, 0.1), 0.0)  # first pair: taken as it is
    assert math.isclose(_ipd(q), 66.0)
    # without brows the model relaxes to the detector alone (no scale step)
    p = {k: v for k, v in _face(1.0, 0.1).items() if k.startswith("pupil")}
    q = m.update(p, 1 / 30.0)
    assert math.isclose(_ipd(q), 66.0, rel_tol=1e-6) and m.frames_unscaled == 1
