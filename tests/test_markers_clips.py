"""Marker mode on the real painted-marker clips (../shared/data/clips_markers), against the reference.

The face box comes from the Haar cascade (haarcascade_frontalface_alt), full frame, the box
nearest the last one, held through misses; pupils are not given (the detector's face frame
comes from the box), so these numbers are the marker detector's alone.  Floors sit a little
below the issue's targets (NME <= 0.02 IPD, detection >= 0.99).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.tracking.markers import MarkerTracker, load_profile
from server.tracking.markers.layout import MARKER_POINTS

FRAMES = 60  # consecutive frames per clip, from the start: enough motion, quick


def _haar_boxes(frames: list[np.ndarray]) -> list[tuple[float, float, float, float] | None]:
    casc = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_alt.xml")
    out: list[tuple[float, float, float, float] | None] = []
    last = None
    for f in frames:
        g = cv2.equalizeHist(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
        side = min(g.shape) // 5
        found = casc.detectMultiScale(g, 1.1, 3, minSize=(side, side))
        if len(found):
            if last is None:
                pick = max(found, key=lambda r: r[2] * r[3])
            else:
                pick = min(found, key=lambda r: abs(r[0] + r[2] / 2 - last[0] - last[2] / 2)
                           + abs(r[1] + r[3] / 2 - last[1] - last[3] / 2) + abs(r[2] - last[2]))
            last = tuple(float(v) for v in pick)
        out.append(last)
    return out


@pytest.mark.data
@pytest.mark.parametrize("clip", ["lp_d0", "lp_d3", "lp_d12", "lp_d18"])
def test_marker_clip_accuracy(shared_data: Path, clip: str) -> None:
    video = shared_data / "clips_markers" / f"{clip}_markers.mp4"
    ref = json.loads((shared_data / "reference" / f"{clip}.json").read_text())
    cap = cv2.VideoCapture(str(video))
    frames = []
    while len(frames) < FRAMES:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) == min(FRAMES, len(ref["frames"]))
    boxes = _haar_boxes(frames)
    tracker = MarkerTracker(load_profile("blue"))
    errs: dict[str, list[float]] = {"brows": [], "mouth": []}
    detected = 0
    misnamed = 0
    for i, (frame, box) in enumerate(zip(frames, boxes)):
        det = tracker.detect(frame, box)
        rp = ref["frames"][i]["points"]
        ipd = float(np.linalg.norm(np.subtract(rp["pupil_l"], rp["pupil_r"])))
        if det.state != "no_markers":
            detected += 1
        for name in MARKER_POINTS:
            if name in det.points:
                e = float(np.hypot(det.points[name].x - rp[name][0], det.points[name].y - rp[name][1])) / ipd
                errs["brows" if name.startswith("brow") else "mouth"].append(e)
                misnamed += e > 0.15  # nearer another marker than its own: a naming error
    n = len(frames)
    assert detected / n >= 0.97
    assert misnamed == 0
    for group, e in errs.items():
        assert len(e) >= 0.95 * n * (6 if group == "brows" else 4), (group, len(e))
        assert float(np.mean(e)) <= 0.015, (group, float(np.mean(e)))
