"""Pupil detector against exact truth on synthetic eyes: candidate-pixel objective,
sub-pixel centre, the two-eye check (a wild single eye) and the closed-eye confidence."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.tracking.pupils import PupilDetector, _gradients, _objective, timm_barth
from server.tracking.rois import select_rois

BOX = (100.0, 100.0, 240.0, 240.0)
SKIN = 170


def _face(pupils: dict[str, tuple[float, float]], closed: tuple[str, ...] = (),
          extra: list[tuple[tuple[int, int], int]] | None = None) -> np.ndarray:
    """A 440 px grey frame: skin, two eyes (sclera + dark iris at sub-pixel ``pupils``)."""
    img = np.full((440, 440), SKIN, np.uint8)
    rois = select_rois(BOX, 440, 440)
    for side, (px, py) in pupils.items():
        x0, y0, rw, rh = rois[f"eye_{side}"]
        ex, ey = int(x0 + 0.5 * rw), int(round(py))
        cv2.line(img, (x0 + 10, y0 + int(0.3 * rh)), (x0 + rw - 10, y0 + int(0.3 * rh)), 90, 5)  # brow
        if side in closed:
            cv2.line(img, (ex - 28, ey), (ex + 28, ey), 120, 2)  # closed lid: a lash line
            continue
        cv2.ellipse(img, (ex, ey), (30, 11), 0, 0, 360, 225, -1)
        f = 16  # sub-pixel drawing: 4 fractional bits
        cv2.circle(img, (int(round(px * f)), int(round(py * f))), int(0.11 * rw * f), 55, -1,
                   lineType=cv2.LINE_AA, shift=4)
    for (x, y), r in extra or []:
        cv2.circle(img, (x, y), r, 20, -1)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


def _truth() -> dict[str, tuple[float, float]]:
    rois = select_rois(BOX, 440, 440)
    out = {}
    for side in ("r", "l"):
        x0, y0, rw, rh = rois[f"eye_{side}"]
        out[side] = (x0 + 0.5 * rw, y0 + 0.68 * rh)
    return out


def _settled() -> tuple[PupilDetector, dict[str, tuple[float, float]], dict, float]:
    """A pupil detector that has tracked the level synthetic face for 15 frames (its IPD, pupil
    line and typical ratings settled), the truth, the ROIs and the IPD (px)."""
    det = PupilDetector()
    truth = _truth()
    rois = select_rois(BOX, 440, 440)
    for _ in range(15):
        det.detect_pair(_face(truth), rois, BOX)
    return det, truth, rois, truth["l"][0] - truth["r"][0]


def test_candidate_objective_equals_the_full_map() -> None:
    img = np.full((40, 48), 200, np.uint8)
    cv2.circle(img, (22, 21), 5, 60, -1)
    region = np.ones(img.shape, bool)
    darkf = (255 - cv2.GaussianBlur(img, (0, 0), 1.5)).astype(np.float32)
    full = timm_barth(img, region, 1.5, darkf, max_grad=120)
    g = _gradients(img, region, 1.5, 120)
    assert g is not None
    ys, xs = np.mgrid[15:28:3, 16:29:3]
    obj = _objective(*g, xs.ravel().astype(np.float32), ys.ravel().astype(np.float32))
    np.testing.assert_allclose(obj * darkf[ys.ravel(), xs.ravel()], full[ys.ravel(), xs.ravel()],
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("dx,dy", [(0.0, 0.0), (2.4, -1.3), (-3.6, 1.7), (5.2, 0.6)])
def test_pupils_found_to_sub_pixel(dx: float, dy: float) -> None:
    det = PupilDetector()
    truth = {s: (x + dx, y + dy) for s, (x, y) in _truth().items()}
    rois = select_rois(BOX, 440, 440)
    for _ in range(3):
        out = det.detect_pair(_face(truth), rois, BOX)
    ipd = truth["l"][0] - truth["r"][0]
    for side in ("r", "l"):
        p = out[side].pupil
        assert p is not None
        err = np.hypot(p[0] - truth[side][0], p[1] - truth[side][1])
        # work scale ~0.45: one work pixel is ~2.2 image px; sub-pixel means well below that
        assert err < 0.012 * ipd, (side, err, p, truth[side])
        assert out[side].conf > 0.5


def test_wild_single_eye_is_rejected_by_the_two_eye_check() -> None:
    det, truth, rois, ipd = _settled()
    # a darker iris-sized blob low in the right eye's ROI: alone it out-rates the iris (the
    # single-eye detector takes it); as a pair it breaks the pupil line and the IPD
    x0, y0, rw, rh = rois["eye_r"]
    blob = (int(x0 + 0.3 * rw), int(y0 + 0.93 * rh))
    frame = _face(truth, extra=[(blob, 11)])
    s = PupilDetector().detect(frame, rois["eye_r"], True)  # one eye alone, no history
    assert s.pupil is not None and np.hypot(s.pupil[0] - blob[0], s.pupil[1] - blob[1]) < 0.05 * ipd
    out = det.detect_pair(frame, rois, BOX)
    p = out["r"].pupil
    assert p is not None
    near_truth = np.hypot(p[0] - truth["r"][0], p[1] - truth["r"][1]) < 0.05 * ipd
    # either the consistent candidate wins, or the wild one comes with a low confidence
    assert near_truth or out["r"].conf < 0.2, (p, out["r"].conf, s.pupil)
    pl = out["l"].pupil
    assert pl is not None and np.hypot(pl[0] - truth["l"][0], pl[1] - truth["l"][1]) < 0.05 * ipd


def test_closed_eye_gets_a_low_confidence() -> None:
    det = PupilDetector()
    truth = _truth()
    rois = select_rois(BOX, 440, 440)
    for _ in range(15):
        open_ = det.detect_pair(_face(truth), rois, BOX)
    assert min(open_["r"].conf, open_["l"].conf) > 0.5
    assert open_["r"].valid and open_["l"].valid
    shut = det.detect_pair(_face(truth, closed=("r",)), rois, BOX)
    assert shut["r"].conf < 0.2, shut["r"]
    assert shut["l"].conf > 0.5
    # the detector does not vouch for the closed eye (the post-processor holds it), only for the open one
    assert not shut["r"].valid and shut["l"].valid
    # the eye opens again: found where it was
    again = det.detect_pair(_face(truth), rois, BOX)
    ipd = truth["l"][0] - truth["r"][0]
    p = again["r"].pupil
    assert p is not None and np.hypot(p[0] - truth["r"][0], p[1] - truth["r"][1]) < 0.03 * ipd


def test_bad_rois_give_no_pupil_not_an_error() -> None:
    det = PupilDetector()
    img = np.full((100, 100), 128, np.uint8)
    out = det.detect_pair(img, {"eye_r": (0, 0, 4, 4), "eye_l": (90, 90, 0, 0)}, (0.0, 0.0, 50.0, 50.0))
    assert out["r"].pupil is None and out["l"].pupil is None
    # ROIs reaching beyond the image (a caller's, not select_rois'): cut to it, not an exception
    out = det.detect_pair(img, {"eye_r": (95, 40, 280, 212), "eye_l": (-30, -20, 60, 60)}, (20.0, 20.0, 60.0, 60.0))
    assert out["r"].pupil is None  # 5 columns left inside the image
    assert out["l"].pupil is None or (0 <= out["l"].pupil[0] < 30 and 0 <= out["l"].pupil[1] < 40)
    # ... cut at the ROI's own far edges: an iris beyond them is not this ROI's
    iris = np.full((100, 100), 200, np.uint8)
    cv2.circle(iris, (45, 30), 5, 20, -1)  # (found there by the uncut crop of 0..60 x 0..60)
    far = PupilDetector().detect_pair(iris, {"eye_r": (-30, -20, 60, 60), "eye_l": (60, 60, 30, 30)},
                                      (0.0, 0.0, 90.0, 90.0))["r"].pupil
    assert far is None or far[0] < 30
    flat = det.detect_pair(img, select_rois((10.0, 10.0, 80.0, 80.0), 100, 100), (10.0, 10.0, 80.0, 80.0))
    for side in ("r", "l"):  # a flat image: maybe a guess, never a confident one
        assert flat[side].pupil is None or flat[side].conf < 0.2


def test_pupil_line_reference_catches_up_with_a_real_head_roll() -> None:
    """A head roll of ~12 deg between two frames breaks the pupil-line check once; the
    reference (the last accepted pair's line) ages, so the new line is accepted within a
    few frames instead of one eye being held (low confidence) for ever."""
    det, truth, rois, ipd = _settled()
    dy = 0.5 * ipd * np.tan(np.radians(12.0))
    rolled = {"r": (truth["r"][0], truth["r"][1] - dy), "l": (truth["l"][0], truth["l"][1] + dy)}
    frame = _face(rolled)
    confs = []
    for _ in range(12):
        out = det.detect_pair(frame, rois, BOX)
        confs.append(min(out["r"].conf, out["l"].conf))
    assert confs[-1] > 0.5, confs
    for side in ("r", "l"):
        p = out[side].pupil
        assert p is not None and np.hypot(p[0] - rolled[side][0], p[1] - rolled[side][1]) < 0.03 * ipd


def _moved(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REPLICATE)


@pytest.mark.parametrize("jump", [(0, 0), (60, 45)])
def test_inconsistent_pair_is_held_only_when_a_hold_is_closer(jump: tuple[int, int]) -> None:
    """A pair too wide for the long-term IPD (both irises 0.2 IPD outward): with the head
    still, the weaker eye gets a low confidence (the post-processor holds its last pupil,
    which is where the head still is); after a fast head move (the face box jumped by more
    than the pair's miss) a hold would be further off than the detection, so both eyes
    keep their confidence - but the doubtful eye is not the next frame's prior."""
    det, truth, rois, ipd = _settled()
    prev = dict(det._prev)
    wide = {"r": (truth["r"][0] - 0.2 * ipd, truth["r"][1]), "l": (truth["l"][0] + 0.2 * ipd, truth["l"][1])}
    dx, dy = jump
    box = (BOX[0] + dx, BOX[1] + dy, BOX[2], BOX[3])
    out = det.detect_pair(_moved(_face(wide), dx, dy), select_rois(box, 440, 440), box)
    for side in ("r", "l"):  # both found where they are
        p = out[side].pupil
        assert p is not None
        assert np.hypot(p[0] - dx - wide[side][0], p[1] - dy - wide[side][1]) < 0.05 * ipd, (side, p)
    weak = min(out["r"].conf, out["l"].conf)
    if jump == (0, 0):
        assert weak < 0.2, out
    else:
        assert weak >= 0.2, out
    # the doubtful eye (the one whose confidence the inconsistency lowers) keeps its prior
    assert any(det._prev[key] == prev[key] for key in (True, False)), (det._prev, prev)


@pytest.mark.parametrize("hint_deg", [0.0, 12.0])
def test_roll_hint_decides_between_two_iris_like_candidates(hint_deg: float) -> None:
    """Two equally dark iris-sized blobs in the right eye, one at the pupil and one lower, where the
    pupil line would turn by 12 deg: the pair check's roll hint (an independent estimate of the
    pupil line, the pipeline's from the mouth corners) picks the pair that agrees with it."""
    det, truth, rois, ipd = _settled()
    low = (truth["r"][0], truth["r"][1] + ipd * np.tan(np.radians(12.0)))  # the line r -> l rises by 12 deg
    frame = _face(truth)
    x0, y0, rw, _ = rois["eye_r"]
    cv2.circle(frame, (int(round(low[0])), int(round(low[1]))), int(0.11 * rw), 55, -1, lineType=cv2.LINE_AA)
    frame = cv2.GaussianBlur(frame, (0, 0), 0.8)
    out = det.detect_pair(frame, rois, BOX, roll_hint=(np.radians(-hint_deg), np.radians(1.0)))
    p = out["r"].pupil
    assert p is not None
    want = truth["r"] if hint_deg == 0.0 else low
    assert np.hypot(p[0] - want[0], p[1] - want[1]) < 0.04 * ipd, (p, want)
