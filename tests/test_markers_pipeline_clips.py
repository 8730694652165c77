"""Marker mode end to end (Tracker, mode "markers") on the painted-marker clips, against the reference.

Unlike test_markers_clips.py (the marker detector alone), this runs the whole pipeline: Haar face
tracker with the markers carrying the box over Haar misses, pupils checked against the brow
markers' frame, post-processing.  The scorer's signals are normalised by *our* inter-pupil
distance and brow raise is measured from *our* pupils, so these floors are mostly the pupils'.
Subsets: lp_d12 whole (fast head moves, a 4-frame Haar miss, eye ROIs beside the eyes) and the
first 240 frames of lp_d3 (slow pupil-detector error episodes).  Floors sit a little below what
the pipeline reaches (see docs/markers.md).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker

#: clip -> (frames, det floor, pupil NME ceiling, r mouth_wide floor, r brow floor)
#: reached (2026-12): lp_d12 det 1.000, NME 0.042, r wide 0.879, r brow 0.673 (before: det 0.973,
#: the 4-frame Haar miss dropped the face); lp_d3[:240] det 1.000, NME 0.041, r wide 0.808, r brow 0.702
CASES = {"lp_d12": (183, 0.99, 0.048, 0.85, 0.63), "lp_d3": (240, 0.99, 0.047, 0.77, 0.66)}


def _signals_fn(shared_eval: Path):
    spec = importlib.util.spec_from_file_location("shared_eval_common", shared_eval / "common.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.signals


@pytest.mark.data
@pytest.mark.parametrize("clip", sorted(CASES))
def test_marker_mode_end_to_end(shared_data: Path, shared_eval: Path, clip: str) -> None:
    n, det_floor, nme_max, wide_floor, brow_floor = CASES[clip]
    signals = _signals_fn(shared_eval)
    ref = json.loads((shared_data / "reference" / f"{clip}.json").read_text())
    cap = cv2.VideoCapture(str(shared_data / "clips_markers" / f"{clip}_markers.mp4"))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    tracker = Tracker(TrackerConfig(mode="markers", markers="blue"))
    faces = ref_faces = 0
    nme: list[float] = []
    pairs: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in ("wide", "brow_l", "brow_r")}
    for i in range(n):
        ok, frame = cap.read()
        assert ok, i
        r = tracker.process(frame, i / fps)
        rf = ref["frames"][i]
        if rf["face"] is None:
            continue
        ref_faces += 1
        faces += r.face is not None
        rp = rf["points"]
        ipd = float(np.hypot(*np.subtract(rp["pupil_l"], rp["pupil_r"])))
        pts = {k: [p.x, p.y] for k, p in r.points.items()}
        for name in ("pupil_l", "pupil_r"):
            if name in pts:
                nme.append(float(np.hypot(*np.subtract(pts[name], rp[name]))) / ipd)
        sp, sr = signals(pts, "outer"), signals(rp, "outer")
        for key, sig in (("wide", "mouth_wide"), ("brow_l", "brow_l_raise"), ("brow_r", "brow_r_raise")):
            if sp.get(sig) is not None and sr.get(sig) is not None:
                pairs[key][0].append(sp[sig])
                pairs[key][1].append(sr[sig])
    r_of = {k: float(np.corrcoef(a, b)[0, 1]) for k, (a, b) in pairs.items()}
    r_brow = 0.5 * (r_of["brow_l"] + r_of["brow_r"])
    assert faces / ref_faces >= det_floor, faces / ref_faces
    assert len(nme) >= 1.9 * ref_faces and float(np.mean(nme)) <= nme_max, float(np.mean(nme))
    assert r_of["wide"] >= wide_floor, r_of
    assert r_brow >= brow_floor, (r_brow, r_of)
