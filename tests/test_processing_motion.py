"""Head motion from the points: robust similarity fit, and what it does for smoothing and jump rejection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.tracking.processing import PostProcessor, ProcessingConfig
from server.tracking.processing.motion import IDENTITY, apply, head_motion
from server.tracking.processing.testing import make_face
from server.tracking.result import Marker, PointObs, TrackResult

DT = 1 / 30
FACE_PTS = 16


def _similarity(s: float, deg: float, tx: float, ty: float) -> np.ndarray:
    c, n = s * math.cos(math.radians(deg)), s * math.sin(math.radians(deg))
    return np.array([[c, -n, tx], [n, c, ty]])


@pytest.mark.parametrize("seed", range(5))
def test_recovers_a_similarity_despite_noise_and_an_outlier(seed: int) -> None:
    rng = np.random.default_rng(seed)
    prev = rng.uniform(200, 400, (FACE_PTS, 2))
    m = _similarity(1.05, 4.0, 12.0, -7.0)
    cur = apply(m, prev) + rng.normal(0, 0.5, prev.shape)
    cur[3] += (60.0, -40.0)  # a detector glitch
    est = head_motion(prev, cur)
    assert est is not None
    good = np.delete(np.arange(FACE_PTS), 3)
    err = np.hypot(*(apply(est, prev[good]) - apply(m, prev[good])).T)
    assert err.max() < 1.5  # pixels (noise 0.5 px per coordinate)


def test_a_still_noisy_head_gives_the_identity() -> None:
    rng = np.random.default_rng(1)
    prev = rng.uniform(200, 400, (FACE_PTS, 2))
    moves = []
    for _ in range(50):
        est = head_motion(prev, prev + rng.normal(0, 2.0, prev.shape))
        assert est is not None
        moves.append(np.abs(apply(est, prev) - prev).max())
    # shrunk by its own standard error (~0.7 px here): mostly exactly still, never a noise-sized move
    assert np.median(moves) < 0.05 and max(moves) < 1.0


def test_too_few_points_or_an_implausible_fit_is_none() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert head_motion(pts, pts + 1) is None
    tri = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    assert head_motion(tri, tri * 2.0) is None  # doubled size in one frame
    assert np.allclose(head_motion(tri, tri + (3.0, 4.0), noise_sigmas=0), _similarity(1, 0, 3, 4))
    assert IDENTITY.shape == (2, 3)


def _head_move_lag(pp: PostProcessor, speed_px: float = 12.0, frames: int = 30) -> float:
    """Mean |output - truth| of the mouth corner over a steady head move (px)."""
    errs = []
    for k in range(frames):
        raw = make_face(t=k * DT, cx=200 + speed_px * k)
        r = pp.process(raw)
        if k >= 10:
            errs.append(abs(r.points["mouth_l"].x - raw.points["mouth_l"].x))
    return float(np.mean(errs))


def test_head_motion_is_not_smoothed_into_lag() -> None:
    # One-Euro at its defaults: the whole face moving at ~1.7 face widths/s is followed exactly,
    # because the filter only smooths what the head's motion does not explain
    assert _head_move_lag(PostProcessor(ProcessingConfig())) < 0.05


def test_expression_is_still_smoothed_on_a_moving_head() -> None:
    rng = np.random.default_rng(3)
    pp = PostProcessor(ProcessingConfig())
    out_err, in_err = [], []
    for k in range(60):
        raw = make_face(t=k * DT, cx=200 + 6.0 * k)
        truth = raw.points["mouth_bottom"]
        noisy = PointObs(truth.x, truth.y + rng.normal(0, 3.0))
        raw.points["mouth_bottom"] = noisy
        r = pp.process(raw)
        if k >= 20:
            out_err.append(r.points["mouth_bottom"].y - truth.y)
            in_err.append(noisy.y - truth.y)
    assert np.std(out_err) < 0.6 * np.std(in_err)


def _with_markers(raw: TrackResult) -> TrackResult:
    raw.markers = [Marker(i, p.x, p.y, name) for i, (name, p) in enumerate(raw.points.items())
                   if name.startswith(("brow_", "mouth_"))]
    raw.mode = "markers"
    return raw


def _open_step_error(markers: bool) -> float:
    """Mean error of mouth_bottom over the 5 frames after the mouth opens at once (px)."""
    pp = PostProcessor(ProcessingConfig())
    errs = []
    for k in range(20):
        raw = make_face(t=k * DT, mouth_open=0.0 if k < 10 else 1.0)
        raw = _with_markers(raw) if markers else raw
        r = pp.process(raw)
        if 10 <= k < 15:
            errs.append(abs(r.points["mouth_bottom"].y - raw.points["mouth_bottom"].y))
    return float(np.mean(errs))


def test_marker_points_are_smoothed_much_less() -> None:
    # marker centres are sub-pixel precise: their rest cut-off (marker_min_cutoff) is far higher
    marker_err, detector_err = _open_step_error(True), _open_step_error(False)
    assert marker_err < 0.35 * detector_err, (marker_err, detector_err)


def test_a_lagging_face_box_does_not_make_head_motion_a_jump() -> None:
    pp = PostProcessor(ProcessingConfig(smoothing="none", jump_max=0.2))
    first = make_face(t=0.0, cx=200)
    box = first.face
    pp.process(first)
    for k in range(1, 8):  # the head moves 0.35 face widths a frame; the box stays behind
        raw = make_face(t=k * DT, cx=200 + 0.35 * box[2] * k)
        raw.face = box
        r = pp.process(raw)
        assert all(p.valid for p in r.points.values())
        assert r.points["mouth_l"].x == pytest.approx(raw.points["mouth_l"].x)
    assert pp.stats["jumps"] == 0 and pp.motion_source == "points"


def test_gross_glitches_in_a_third_of_the_points_do_not_drag_the_motion() -> None:
    """A least-squares start is dragged by a 400 px glitch; the least-median start is not."""
    rng = np.random.default_rng(7)
    prev = rng.uniform(200, 400, (12, 2))
    m = _similarity(1.0, 2.0, -60.0, -10.0)  # a fast head move
    cur = apply(m, prev) + rng.normal(0, 0.5, prev.shape)
    cur[0] += (0.0, 400.0)
    cur[1] += (-90.0, 20.0)
    cur[2:4] = cur[2:4][::-1]  # two points swapped
    est = head_motion(prev, cur, noise_sigmas=0)
    assert est is not None
    err = np.hypot(*(apply(est, prev[4:]) - apply(m, prev[4:])).T)
    assert err.max() < 1.5
