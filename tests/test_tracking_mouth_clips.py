"""Mouth detector accuracy floors on the real clips (a subset of frames), scored with ../shared/eval.

The detector's raw output (no smoothing / fixation) is scored, so these floors catch
regressions of the mouth detector itself.  Measured on these frames: NME mouth 0.0392,
r mouth_open 0.920, r mouth_wide 0.738 (targets 0.05 / 0.95 / 0.85: open and wide not met yet;
was 0.0401 / 0.903 / 0.716 before the line at the corners and the lower lip's bound;
was 0.0565 / 0.79 / 0.68 before the dark-mouth-line corners and the cavity interior, 0.0455 /
0.88 / 0.68 before the dark-line top bound, the nose base width and the dark lower lip, 0.0415 /
0.914 / 0.696 before the window kept the last mouth).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from _scoring import score_clips
from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker

N_FRAMES = 150  # per clip


@pytest.mark.data
def test_mouth_accuracy_floors_on_real_clips(shared_data, shared_eval) -> None:
    errs: list[float] = []
    r_open: list[float] = []
    r_wide: list[float] = []
    for c in score_clips(shared_data, shared_eval, N_FRAMES, lambda: Tracker(TrackerConfig(postprocess=False))):
        errs += c["errs"]["mouth"]
        # a clip whose reference barely moves gives r = None (not averaged, as in score.py)
        if c["r"]["mouth_open"] is not None:
            r_open.append(c["r"]["mouth_open"])
        if c["r"]["mouth_wide"] is not None:
            r_wide.append(c["r"]["mouth_wide"])
    nme = float(np.mean(errs))
    assert nme < 0.043, nme
    assert r_open and float(np.mean(r_open)) > 0.89, r_open
    assert r_wide and float(np.mean(r_wide)) > 0.70, r_wide


def _grey(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)


@pytest.mark.data
def test_grey_clips_give_the_mouth_corners(shared_data, shared_eval) -> None:
    """A monochrome camera: no lip colour, so the corners come from the dark mouth line alone
    (top and bottom are not reported).  Measured on these frames: corner NME 0.041, corners on
    0.60 of the face frames (lp_d0's teeth smile and wide-open mouths give none), mean r
    mouth_wide 0.591 (lp_d3's -0.01 included); before the mouth line: no mouth at all."""
    errs: list[float] = []
    given = faces = 0
    r_wide: list[float] = []
    for c in score_clips(shared_data, shared_eval, N_FRAMES, lambda: Tracker(TrackerConfig(postprocess=False)),
                         frame_fn=_grey):
        errs += c["errs"]["mouth"]
        given += c["given"]["mouth"]
        faces += c["ref_face"]
        if c["r"]["mouth_wide"] is not None:
            r_wide.append(c["r"]["mouth_wide"])
    assert errs, "no mouth corners on grey frames"
    nme = float(np.mean(errs))
    assert nme < 0.05, nme
    assert given / 2 / faces > 0.5, given / 2 / faces  # corners only: 2 of the group's points
    assert r_wide and float(np.mean(r_wide)) > 0.5, r_wide


def _tilted_lp_d3_gap_errors(shared_data, interior_z: float | None = None) -> list[float]:
    """lp_d3 turned by 22 deg (the head tilted), frames 246-285: |outer lip gap - the reference's|
    / IPD per frame.  There, the lip blob also takes the nose base's shade and the hull's middle
    lies on the philtrum."""
    import json
    import math

    from server.tracking import mouth as mouth_mod

    ref = {f["i"]: f for f in json.loads((shared_data / "reference" / "lp_d3.json").read_text())["frames"]}
    cap = cv2.VideoCapture(str(shared_data / "clips" / "lp_d3.mp4"))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    old = mouth_mod.INTERIOR_Z
    if interior_z is not None:
        mouth_mod.INTERIOR_Z = interior_z
    try:
        tracker, errs = Tracker(), []
        for i in range(286):
            ok, frame = cap.read()
            assert ok
            h, w = frame.shape[:2]
            m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), -22.0, 1.0)
            r = tracker.process(cv2.warpAffine(frame, m, (w, h), flags=cv2.INTER_LINEAR,
                                               borderMode=cv2.BORDER_REPLICATE), i / fps)
            if i >= 246 and "mouth_top" in r.points and "mouth_bottom" in r.points:
                rp = ref[i]["points"]
                ipd = math.dist(rp["pupil_l"], rp["pupil_r"])
                t, b = r.points["mouth_top"], r.points["mouth_bottom"]
                errs.append(abs(math.dist((t.x, t.y), (b.x, b.y)) - math.dist(rp["mouth_top"], rp["mouth_bottom"])) / ipd)
    finally:
        mouth_mod.INTERIOR_Z = old
        cap.release()
    return errs


@pytest.mark.data
def test_a_philtrum_is_not_the_mouths_interior(shared_data) -> None:
    """The interior run at the hull's middle must reach half a skin spread below the skin's colour
    (``INTERIOR_Z``); a philtrum is skin.  Measured: median gap error 0.253 -> 0.084 IPD."""
    errs = _tilted_lp_d3_gap_errors(shared_data)
    assert len(errs) >= 30 and float(np.median(errs)) < 0.13, errs
    before = _tilted_lp_d3_gap_errors(shared_data, 0.0)  # any run below the skin's median: the old rule
    assert float(np.median(before)) > 0.2, before
