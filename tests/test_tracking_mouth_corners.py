"""Mouth corners along the dark mouth line, skin creases, and the work-image downscale (synthetic truth)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.mouth import MouthDetector, _downscale
from server.tracking.pipeline import Tracker


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(640, 480, seed=3)


def _ipd(truth) -> float:
    return float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))


def _corners(img: np.ndarray) -> tuple[float, float]:
    """Detected (image-left, image-right) corner x: mouth_r, mouth_l."""
    r = Tracker(TrackerConfig(postprocess=False)).process(img, 0.0)
    assert r.face is not None
    pts = MouthDetector().detect(img, r.rois["mouth"], r.face)
    return pts["mouth_r"].x, pts["mouth_l"].x


def _skin_at(img: np.ndarray, x: float, y: float) -> tuple[int, int, int]:
    """The skin colour at a point (median of its 5 x 5 neighbourhood)."""
    patch = img[int(y) - 2:int(y) + 3, int(x) - 2:int(x) + 3].reshape(-1, 3)
    b, g, r = np.median(patch, axis=0).tolist()
    return int(b), int(g), int(r)


def _fade_lip_ends(img: np.ndarray, truth, frac: float) -> None:
    """Paint the outer ``frac`` of each lip half with the skin: lips that fade before the corners."""
    p, ipd = truth.points, _ipd(truth)
    (lx, ly), (rx, ry) = p["mouth_l"], p["mouth_r"]
    half = 0.5 * (lx - rx)
    for x_end, y, sgn in ((lx, ly, -1), (rx, ry, 1)):  # sgn: inwards
        x_in = x_end + sgn * frac * half
        x_a, x_b = sorted((x_in, x_end - sgn * 0.03 * ipd))
        cv2.rectangle(img, (int(x_a), int(y - 0.12 * ipd)), (int(x_b), int(y + 0.12 * ipd)),
                      _skin_at(img, x_end - sgn * 0.15 * ipd, y), -1)


def test_corners_follow_the_dark_mouth_line_past_faded_lips(actor: SyntheticActor) -> None:
    """Where the lip colour fades before the commissure, the dark (dark-red) line where the lips
    meet carries the corners out to it; without the line they stop where the colour does.
    (The line's own colour joins it to the lip blob here; the dark-line extension proper is
    tested on constructed maps below.)"""
    img, truth = actor.render_params({}, 0)
    ipd = _ipd(truth)
    (lx, ly), (rx, ry) = truth.points["mouth_l"], truth.points["mouth_r"]
    faded = img.copy()
    _fade_lip_ends(faded, truth, 0.4)
    with_line = faded.copy()
    cv2.line(with_line, (int(rx), int(ry)), (int(lx), int(ly)), (60, 70, 120), max(1, int(0.03 * ipd)),
             cv2.LINE_AA)
    r_f, l_f = _corners(faded)
    r_l, l_l = _corners(with_line)
    # no line: the corners stop where the colour fades, well inside the truth
    assert (l_f - r_f) < (lx - rx) - 0.15 * ipd, ((r_f - rx) / ipd, (l_f - lx) / ipd)
    # the line: the corners are back at the truth
    assert abs(r_l - rx) / ipd < 0.07 and abs(l_l - lx) / ipd < 0.07, (r_l - rx, l_l - lx)


def test_a_skin_crease_beyond_the_corners_does_not_move_them(actor: SyntheticActor) -> None:
    """A dark crease continuing the mouth line with skin on both sides is not the mouth line."""
    img, truth = actor.render_params({}, 0)
    ipd = _ipd(truth)
    (lx, ly), (rx, ry) = truth.points["mouth_l"], truth.points["mouth_r"]
    r0, l0 = _corners(img)
    creased = img.copy()
    t = max(1, int(0.03 * ipd))
    for x, y, sgn in ((lx, ly, 1), (rx, ry, -1)):
        # a crease is a shadow in the skin: the skin's own colour, darker
        shadow = tuple(int(0.65 * c) for c in _skin_at(img, x + sgn * 0.15 * ipd, y))
        cv2.line(creased, (int(x + sgn * 0.04 * ipd), int(y)), (int(x + sgn * 0.25 * ipd), int(y)),
                 shadow, t, cv2.LINE_AA)
    r1, l1 = _corners(creased)
    assert abs(r1 - r0) / ipd < 0.05 and abs(l1 - l0) / ipd < 0.05, ((r1 - r0) / ipd, (l1 - l0) / ipd)
    assert abs(r1 - rx) / ipd < 0.08 and abs(l1 - lx) / ipd < 0.08


@pytest.mark.parametrize("s", [0.9, 0.6, 0.45, 0.28, 0.2])
def test_downscale_matches_area_averaging(s: float) -> None:
    """The work image: close to INTER_AREA (same pixel centres), at integer and fractional ratios."""
    rng = np.random.default_rng(1)
    h, w = 150, 210
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([80 + 60 * np.sin(xx / 17.0) + 10 * np.cos(yy / 9.0),
                    120 + 40 * np.cos(xx / 23.0 + yy / 31.0),
                    150 + 50 * (xx > 0.55 * w)], axis=2)
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    ours = _downscale(img, s).astype(np.float64)
    ref = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA).astype(np.float64)
    hh, ww = min(ours.shape[0], ref.shape[0]), min(ours.shape[1], ref.shape[1])
    assert abs(ours.shape[0] - ref.shape[0]) <= 1 and abs(ours.shape[1] - ref.shape[1]) <= 1
    # ignore the last row / column (the integer stage trims up to k - 1 source pixels there)
    diff = np.abs(ours[:hh - 1, :ww - 1] - ref[:hh - 1, :ww - 1])
    assert diff.mean() < 3.0, diff.mean()
    # the red step at x = 0.55 w lands at the same work x (pixel centres preserved)
    def step_x(a: np.ndarray) -> float:
        prof = a[:hh - 1, :ww - 1, 2].mean(axis=0)
        return float(np.argmax(np.diff(prof)))
    assert abs(step_x(ours) - step_x(ref)) <= 1.0


def _line_scene(line_to: int, lip_z: float) -> tuple[np.ndarray, np.ndarray]:
    """A 40 x 60 work image: skin brightness 300 with a dark row (200) at y = 20 from x = 10 to
    ``line_to``; the colour z-map is ``lip_z`` on the rows beside the line, 0 elsewhere."""
    gray = np.full((40, 60), 300.0, np.float32)
    gray[20, 10:line_to + 1] = 200.0
    gray = cv2.GaussianBlur(gray, (3, 3), 0)
    z = np.zeros((40, 60), np.float32)
    z[18:23, 10:line_to + 1] = lip_z
    return gray, z


def test_dark_extend_moves_the_corners_to_the_line_ends() -> None:
    gray, z = _line_scene(50, 3.0)
    left, right = np.array([16.0, 20.0]), np.array([44.0, 20.0])
    l2, r2 = MouthDetector._dark_extend(gray, z, left, right, 17.0, 23.0, 0, 0, 60, 100.0)
    assert l2[0] == pytest.approx(10.0, abs=1.0) and r2[0] == pytest.approx(50.0, abs=1.0)
    assert l2[1] == pytest.approx(20.0, abs=0.5) and r2[1] == pytest.approx(20.0, abs=0.5)


def test_dark_extend_needs_lip_colour_by_the_line() -> None:
    """Skin on both sides of the line (a crease): the corners stay."""
    gray, z = _line_scene(50, 0.0)
    left, right = np.array([16.0, 20.0]), np.array([44.0, 20.0])
    l2, r2 = MouthDetector._dark_extend(gray, z, left, right, 17.0, 23.0, 0, 0, 60, 100.0)
    assert l2[0] == 16.0 and r2[0] == 44.0


def test_dark_extend_is_bounded_by_its_reach() -> None:
    """A line running on far past the lips moves a corner by at most DARK_REACH (W)."""
    from server.tracking.mouth import DARK_REACH
    gray, z = _line_scene(58, 3.0)
    U = 50.0  # reach = DARK_REACH * U work pixels
    left, right = np.array([16.0, 20.0]), np.array([30.0, 20.0])
    _, r2 = MouthDetector._dark_extend(gray, z, left, right, 17.0, 23.0, 0, 0, 60, U)
    assert 30.0 < r2[0] <= 30.0 + DARK_REACH * U + 1e-6


def test_dark_extend_pulls_a_corner_back_to_the_line_end() -> None:
    """A colour corner far beyond the end of a long mouth line (a cheek patch joined to the lip
    blob) goes back to the line's end; one just beyond it (within the reach) stays."""
    from server.tracking.mouth import DARK_REACH
    gray, z = _line_scene(45, 3.0)
    U = 100.0  # reach = DARK_REACH * U = 6 work px
    far = np.array([45.0 + DARK_REACH * U + 4.0, 20.0])
    _, r2 = MouthDetector._dark_extend(gray, z, np.array([12.0, 20.0]), far, 17.0, 23.0, 0, 0, 60, U)
    assert r2[0] == pytest.approx(45.0, abs=1.0)
    near = np.array([45.0 + DARK_REACH * U - 2.0, 20.0])
    _, r3 = MouthDetector._dark_extend(gray, z, np.array([12.0, 20.0]), near, 17.0, 23.0, 0, 0, 60, U)
    assert r3[0] == near[0]


def _broken_line_scene(gap: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """_line_scene's line from x = 10 to 50 with the columns ``gap`` (start, stop) skin."""
    gray = np.full((40, 60), 300.0, np.float32)
    gray[20, 10:51] = 200.0
    gray[20, gap[0]:gap[1]] = 300.0
    gray = cv2.GaussianBlur(gray, (3, 3), 0)
    z = np.zeros((40, 60), np.float32)
    z[18:23, 10:51] = 3.0
    return gray, z


def test_dark_extend_follows_the_line_across_a_one_pixel_gap() -> None:
    """A tooth's edge or noise breaks the thin line (here two skin columns, after the blur one
    valley column each side of the join is missing): the line's parts are still one line, and
    the corner moves out past the gap; a wider gap ends the line."""
    U = 100.0  # reach = DARK_REACH * U = 6 work px
    left, right = np.array([16.0, 20.0]), np.array([30.0, 20.0])
    gray, z = _broken_line_scene((33, 35))
    _, r2 = MouthDetector._dark_extend(gray, z, left, right, 17.0, 23.0, 0, 0, 60, U)
    assert r2[0] > 33.5, r2
    gray, z = _broken_line_scene((33, 37))
    _, r3 = MouthDetector._dark_extend(gray, z, left, right, 17.0, 23.0, 0, 0, 60, U)
    assert r3[0] < 33.0, r3
