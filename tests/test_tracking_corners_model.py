"""Head-fixed eye corners (server/tracking/eyes.py): they follow the head, not the pupil."""

from __future__ import annotations

import json
import math
import sys

import cv2
import numpy as np
import pytest

from server.tracking.config import TrackerConfig
from server.tracking.eyes import EYE_WIDTH_IPD, EyeCornerModel
from server.tracking.pipeline import Tracker
from server.tracking.result import PointObs

BOX = (100.0, 100.0, 200.0, 200.0)
IPD = 60.0


def _pupils(dx: float, head: tuple[float, float] = (0.0, 0.0)) -> dict[str, PointObs]:
    cx, cy = 200.0 + head[0], 190.0 + head[1]
    return {"pupil_l": PointObs(cx + IPD / 2 + dx, cy), "pupil_r": PointObs(cx - IPD / 2 + dx, cy)}


def _gaze(pts: dict[str, PointObs], side: str) -> float:
    c0, c1 = (("eye_l_inner", "eye_l_outer") if side == "l" else ("eye_r_outer", "eye_r_inner"))
    a, b, p = (np.array([pts[n].x, pts[n].y]) for n in (c0, c1, f"pupil_{side}"))
    ax = b - a
    return float(2.0 * np.dot(p - a, ax) / np.dot(ax, ax) - 1.0)


def test_corners_stay_while_the_pupils_look_around() -> None:
    m = EyeCornerModel()
    rng = np.random.default_rng(1)
    gaze_in, gaze_out, outer = [], [], []
    for i in range(300):  # 10 s at 30 fps, saccades between -0.08 and +0.08 IPD
        dx = float(rng.choice([-0.08, 0.0, 0.08])) * IPD if i % 15 == 0 else (gaze_in[-1] if gaze_in else 0.0)
        pts = _pupils(dx)
        pts.update(m.update(BOX, pts, i / 30.0))
        gaze_in.append(dx)
        gaze_out.append(_gaze(pts, "l"))
        outer.append(pts["eye_l_outer"].x)
    late = slice(60, None)
    assert np.corrcoef(gaze_in[late], gaze_out[late])[0, 1] > 0.9
    # the corner moved much less than the pupil did (0.16 IPD peak to peak; the low-pass
    # follows the slow drift of the mean gaze of 0.5 s fixations: 0.46 of it at tau_s 2 s)
    assert np.ptp(outer[60:]) < 0.6 * 0.16 * IPD
    # a pupil 0.08 IPD off centre reads ~0.08 / (0.22) of the half eye width
    g = np.array(gaze_out[late])[np.array(gaze_in[late]) > 0]
    assert 0.2 < float(np.median(g)) < 0.5


def test_a_look_held_for_seconds_keeps_reading() -> None:
    """An actor who looks aside for 3 s (reading a script beside the camera) still reads as
    looking aside at the end of it: the eye centre is a slow average, not a 2 s one."""
    m = EyeCornerModel()
    t, fps, look = 0.0, 30.0, 0.08 * IPD
    for i in range(int(10 * fps)):  # 10 s looking straight ahead: the centre settles
        t = i / fps
        m.update(BOX, _pupils(0.0), t)
    gaze = []
    for i in range(int(3 * fps)):  # then 3 s looking aside by 0.08 IPD
        t += 1 / fps
        pts = _pupils(look)
        pts.update(m.update(BOX, pts, t))
        gaze.append(_gaze(pts, "l"))
    # exp(-3 s / tau_s) of the look is left: 0.47 at 4 s (0.22 at the former 2 s)
    assert gaze[-1] > 0.4 * gaze[0] > 0.0
    assert gaze[-1] == pytest.approx(gaze[0] * math.exp(-3.0 / m.tau_s), rel=0.1)


def test_corner_geometry_and_sides() -> None:
    m = EyeCornerModel()
    pts = _pupils(0.0)
    c = {}
    for i in range(5):
        c = m.update(BOX, pts, i / 30.0)
    assert c["eye_l_outer"].x > c["eye_l_inner"].x > pts["pupil_r"].x
    assert c["eye_r_outer"].x < c["eye_r_inner"].x < pts["pupil_l"].x
    w = math.hypot(c["eye_l_outer"].x - c["eye_l_inner"].x, c["eye_l_outer"].y - c["eye_l_inner"].y)
    assert abs(w / IPD - EYE_WIDTH_IPD) < 0.02
    assert c["eye_l_outer"].y < c["eye_l_inner"].y  # positive canthal tilt
    assert abs(_gaze({**pts, **c}, "l")) < 0.05 and abs(_gaze({**pts, **c}, "r")) < 0.05


def test_corners_move_with_the_head() -> None:
    m = EyeCornerModel()
    for i in range(60):
        m.update(BOX, _pupils(0.0), i / 30.0)
    before = m.update(BOX, _pupils(0.0), 2.0)["eye_l_inner"]
    moved = (BOX[0] + 30.0, BOX[1] + 10.0, BOX[2], BOX[3])
    after = m.update(moved, _pupils(0.0, (30.0, 10.0)), 2.0 + 1 / 30)["eye_l_inner"]
    assert after.x - before.x == pytest.approx(30.0, abs=1.0)
    assert after.y - before.y == pytest.approx(10.0, abs=1.0)


def test_missing_pupil_keeps_corners_and_reset_forgets() -> None:
    m = EyeCornerModel()
    assert m.update(BOX, {}, 0.0) == {}
    for i in range(30):
        c = m.update(BOX, _pupils(0.0), i / 30.0)
    only_r = {"pupil_r": _pupils(0.3 * IPD)["pupil_r"]}
    held = m.update(BOX, only_r, 1.0)
    assert held["eye_l_inner"].x == pytest.approx(c["eye_l_inner"].x)
    # one wild pupil does not drag its corners more than max_step_ipd
    assert abs(held["eye_r_inner"].x - c["eye_r_inner"].x) <= m.max_step_ipd * IPD + 1e-6
    assert m.update((0.0, 0.0, 0.0, 0.0), _pupils(0.0), 1.1) == {}
    m.reset()
    assert m.update(BOX, {}, 2.0) == {}


@pytest.mark.data
def test_raw_gaze_follows_the_reference_on_real_clips(shared_data, shared_eval) -> None:
    """r gaze of the raw detector output over the first 100 frames of every clip."""
    sys.path.insert(0, str(shared_eval))
    import score  # type: ignore[import-not-found]

    rs, errs = [], []
    for ref_path in sorted((shared_data / "reference").glob("*.json")):
        ref = json.loads(ref_path.read_text())
        ref["frames"] = ref["frames"][:100]
        cap = cv2.VideoCapture(str(shared_data / "clips" / f"{ref_path.stem}.mp4"))
        tracker = Tracker(TrackerConfig(postprocess=False))
        model = EyeCornerModel()  # fed the raw pupils + face box, whatever the pipeline wires
        pred = {}
        for i in range(100):
            ok, frame = cap.read()
            if not ok:
                break
            t = i / ref["fps"]
            r = tracker.process(frame, t)
            pts = {k: p for k, p in r.points.items() if k.startswith("pupil_")}
            if r.face is not None:
                pts.update(model.update(r.face, pts, t))
            pred[i] = {"face": list(r.face) if r.face else None,
                       "points": {k: [p.x, p.y] for k, p in pts.items()}}
        cap.release()
        c = score.score_clip(ref, pred)
        errs += c["errs"]["eyes"]
        if c["r"]["gaze"] is not None:
            rs.append(c["r"]["gaze"])
    # measured: r gaze 0.565, NME eye corners 0.084 (pupil-following corners: 0.14 / 0.117)
    assert float(np.mean(rs)) > 0.45, rs
    assert float(np.mean(errs)) < 0.10
