"""Accuracy floors on the real clips (a subset of frames), scored with ../shared/eval."""

from __future__ import annotations

import pytest

from _scoring import score_clips
from server.tracking.pipeline import Tracker

N_FRAMES = 120  # per clip: keeps the test well under a minute


@pytest.mark.data
def test_real_clip_accuracy_floors(shared_data, shared_eval) -> None:
    det, fp, errs = [], 0, {"pupils": [], "brows": [], "mouth": [], "eyes": []}
    for c in score_clips(shared_data, shared_eval, N_FRAMES, Tracker):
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
