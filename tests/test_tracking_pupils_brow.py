"""Pupil detector vs the brow: with the lid closed (blink) or nearly closed and the brows
lowered, the dark brow above the eye must never be reported as a confident pupil (exact
truth from the synthetic actor); the brow test looks below a candidate for the eye."""

from __future__ import annotations

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker
from server.tracking.pupils import WILD_CONF, PupilDetector


def test_below_map_is_the_darkness_below_each_pixel() -> None:
    det = PupilDetector()
    blurred = np.full((40, 30), 255, np.uint8)
    blurred[30, 10] = 250       # darkness 5 at one pixel
    m = det._below(blurred, 4.0)   # 1.5..4.5 iris radii (6..18 px) down, +-4 px sideways
    ys, xs = np.nonzero(m)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (12, 24, 6, 14)
    assert float(m.max()) == 5.0


@pytest.mark.parametrize("roll,blink", [(0.0, 1.0), (8.0, 1.0), (8.0, 0.85)])
def test_closed_eye_under_a_low_brow_gives_no_confident_brow_pupil(roll: float, blink: float) -> None:
    actor = SyntheticActor(640, 480, 30.0, seed=1, noise=2.0, lighting=False)
    tracker = Tracker(TrackerConfig(postprocess=False))
    misses, seen = [], 0
    for i in range(30):
        params = {"head_roll": roll}
        if i >= 15:  # both eyes close (or nearly), brows drawn down
            params.update(blink_l=blink, blink_r=blink, brow_l_raise=-1.0, brow_r_raise=-1.0)
        img, truth = actor.render_params(params, i)
        r = tracker.process(img, i / actor.fps)
        ipd = float(np.hypot(*np.subtract(truth.points["pupil_l"], truth.points["pupil_r"])))
        for name in ("pupil_l", "pupil_r"):
            p = r.points.get(name)
            if p is None:
                continue
            err = float(np.hypot(p.x - truth.points[name][0], p.y - truth.points[name][1])) / ipd
            if i < 15:
                assert err < 0.06, (i, name, err)   # open eyes: on the pupil
            elif p.conf >= WILD_CONF:
                seen += 1
                if err > 0.15:   # the brow lies ~0.3 IPD above the pupil here
                    misses.append((i, name, round(err, 2), round(p.conf, 2)))
    assert not misses, misses
    assert seen > 0   # the lid line itself is still reported (it is where the pupil is)


def _drawn_eyes(brow: int, iris: int):  # type: ignore[no-untyped-def]
    """Two drawn eyes in their ROIs (a brow line, the sclera, the iris) on a plain face, not
    yet blurred; returns the image, the ROIs, the box, the irises' centres and the IPD."""
    import cv2

    from server.tracking.rois import select_rois

    box = (100.0, 100.0, 240.0, 240.0)
    rois = select_rois(box, 440, 440)
    truth, img = {}, np.full((440, 440), 170, np.uint8)
    for side in ("r", "l"):
        x0, y0, rw, rh = rois[f"eye_{side}"]
        truth[side] = (x0 + 0.5 * rw, y0 + 0.68 * rh)
        px, py = truth[side]
        cv2.line(img, (x0 + 10, y0 + int(0.3 * rh)), (x0 + rw - 10, y0 + int(0.3 * rh)), brow, 5)
        cv2.ellipse(img, (int(px), int(py)), (30, 11), 0, 0, 360, 225, -1)
        cv2.circle(img, (int(px), int(py)), int(0.11 * rw), iris, -1)
    return img, rois, box, truth, truth["l"][0] - truth["r"][0]


@pytest.mark.parametrize("below_ipd", [0.2, 0.25])
def test_a_dark_glasses_rim_below_the_iris_does_not_make_the_iris_a_brow(below_ipd: float) -> None:
    """A thick rim darker than the iris ~0.2 IPD below it (glasses): the iris has the sclera
    beside it, so it is no brow (band) and keeps its rating; the rim is not the pupil."""
    import cv2

    img, rois, box, truth, ipd = _drawn_eyes(brow=90, iris=55)
    for px, py in truth.values():
        y = int(py + below_ipd * ipd)
        cv2.ellipse(img, (int(px), y - 30), (45, 30), 0, 20, 160, 30, 4)                       # rim
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    det = PupilDetector()
    for _ in range(10):
        out = det.detect_pair(img, rois, box)
    for side in ("r", "l"):
        p = out[side].pupil
        assert p is not None
        assert np.hypot(p[0] - truth[side][0], p[1] - truth[side][1]) < 0.08 * ipd, (side, p, truth[side])
        assert out[side].conf > 0.5


def _eyes_with_stickers(dx: float, dy: float, value: int):  # type: ignore[no-untyped-def]
    """:func:`_drawn_eyes` with a dark sticker on each eye's low brow, ``dx``, ``dy`` IPD from
    the iris (image axes); returns the blurred image, ROIs, box, truth, IPD and the stickers."""
    import cv2

    img, rois, box, truth, ipd = _drawn_eyes(brow=110, iris=70)
    stickers = []
    for px, py in truth.values():
        sx, sy, r = px + dx * ipd, py + dy * ipd, 0.048 * ipd
        cv2.circle(img, (int(round(sx)), int(round(sy))), int(round(r)), value, -1, cv2.LINE_AA)
        stickers.append((sx, sy, 2.0 * r))
    return cv2.GaussianBlur(img, (0, 0), 0.8), rois, box, truth, ipd, stickers


@pytest.mark.parametrize(("dx", "dy", "value"), [(0.25, -0.15, 30), (-0.2, -0.12, 30)])
def test_a_brow_sticker_near_the_eye_is_avoided(dx: float, dy: float, value: int) -> None:
    """Marker mode: a sticker on a low brow is a dark disc darker than the iris, near it (a
    pale face: the painted-sticker unseen faces, docs/unseen.md).  Without ``avoid`` the
    detector takes it for the pupil on at least one eye; with the stickers as ``avoid`` discs
    both pupils are on their iris."""
    img, rois, box, truth, ipd, stickers = _eyes_with_stickers(dx, dy, value)
    errs = {}
    for avoid in (None, stickers):
        det = PupilDetector()
        for _ in range(5):
            out = det.detect_pair(img, rois, box, avoid)
        errs[avoid is None] = [float(np.hypot(out[s].pupil[0] - truth[s][0], out[s].pupil[1] - truth[s][1])) / ipd
                               for s in ("r", "l")]
    assert max(errs[True]) > 0.15      # the sticker won on an eye
    assert max(errs[False]) < 0.02     # avoided: both on the iris
