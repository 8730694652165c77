"""The smile channels (``mouth_smile_l/r``, protocol v1.1) against the reference on the real clips:
the reference's own mouth points give the same corner-above-centre height, so the channel (a
neutral offset and a scale of it) must follow it over time.  Measured offline on the 4 dev clips:
marker-less r 0.78-0.98 per clip and corner, markers 0.95-1.00 (docs/tracking.md); the floors
below sit under the live (causal) tracker's values on the clips used."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker


def _ref_smile(points: dict) -> tuple[float, float]:
    pl, pr = points["pupil_l"], points["pupil_r"]
    ipd = math.dist(pl, pr)
    ax, ay = (pl[0] - pr[0]) / ipd, (pl[1] - pr[1]) / ipd

    def v(q: list[float]) -> float:  # down the face, IPD
        return (-(q[0] - pr[0]) * ay + (q[1] - pr[1]) * ax) / ipd

    mid = 0.5 * (v(points["mouth_top"]) + v(points["mouth_bottom"]))
    return mid - v(points["mouth_l"]), mid - v(points["mouth_r"])


def _r(shared_data: Path, clip: str, mode: str) -> list[float]:
    folder, suffix = ("clips", "") if mode == "markerless" else ("clips_markers", "_markers")
    ref = json.loads((shared_data / "reference" / f"{clip}.json").read_text())["frames"]
    cap = cv2.VideoCapture(str(shared_data / folder / f"{clip}{suffix}.mp4"))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    tracker = Tracker(TrackerConfig(mode="markers", markers="blue") if mode == "markers" else TrackerConfig())
    got: dict[str, list[float]] = {"l": [], "r": []}
    want: dict[str, list[float]] = {"l": [], "r": []}
    for i, fr in enumerate(ref):
        ok, frame = cap.read()
        if not ok:
            break
        ch = tracker.process(frame, i / fps).channels
        if not fr["face"]:
            continue
        truth = _ref_smile(fr["points"])
        for k, side in enumerate("lr"):
            c = ch.get(f"mouth_smile_{side}")
            if c is not None:
                got[side].append(c)
                want[side].append(truth[k])
    cap.release()
    return [float(np.corrcoef(got[s], want[s])[0, 1]) for s in "lr"]


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("mode,clip,floor", [("markerless", "lp_d0", 0.9), ("markerless", "lp_d3", 0.65),
                                             ("markers", "lp_d3", 0.9), ("markers", "lp_d12", 0.9)])
def test_smile_follows_the_reference_corners(shared_data: Path, mode: str, clip: str, floor: float) -> None:
    r = _r(shared_data, clip, mode)
    assert min(r) >= floor, r
