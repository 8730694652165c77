"""Accuracy floors on the real clips (a subset of frames), scored with ../shared/eval."""

from __future__ import annotations

import json
import sys

import cv2
import pytest

from server.cli.track import result_row
from server.tracking.pipeline import Tracker

N_FRAMES = 120  # per clip: keeps the test well under a minute


@pytest.mark.data
def test_real_clip_accuracy_floors(shared_data, shared_eval) -> None:
    sys.path.insert(0, str(shared_eval))
    import score  # type: ignore[import-not-found]

    det, fp, errs = [], 0, {"pupils": [], "brows": [], "mouth": [], "eyes": []}
    for ref_path in sorted((shared_data / "reference").glob("*.json")):
        ref = json.loads(ref_path.read_text())
        ref["frames"] = ref["frames"][:N_FRAMES]
        cap = cv2.VideoCapture(str(shared_data / "clips" / f"{ref_path.stem}.mp4"))
        tracker = Tracker()
        pred = {}
        for i in range(N_FRAMES):
            ok, frame = cap.read()
            if not ok:
                break
            row = result_row(i, tracker.process(frame, i / ref["fps"]))
            pred[i] = {"face": row["face"], "points": {k: v for k, v in row["points"].items() if v is not None}}
        cap.release()
        c = score.score_clip(ref, pred)
        det.append(c["det_frames"] / max(c["ref_face"], 1))
        fp += c["fp"]
        for g in errs:
            errs[g] += c["errs"][g]
    mean = {g: sum(v) / len(v) for g, v in errs.items()}
    # measured on these frames (see docs/tracking.md): det 0.99, pupils ~0.11, brows ~0.19,
    # mouth ~0.22; floors a little above so that regressions fail (targets not yet met)
    assert min(det) >= 0.95 and fp == 0
    assert mean["pupils"] < 0.14, mean
    assert mean["brows"] < 0.24, mean
    assert mean["mouth"] < 0.28, mean
