"""Eye-region accuracy floors on the real clips (pupils, brows, eye corners; r brow/gaze/roll).

Raw detector output (no post-processing) on the first frames of every clip, scored with
../shared/eval.  The floors sit a little below what the detectors achieve (docs/tracking.md),
so that regressions fail; they are not the targets.
"""

from __future__ import annotations

import numpy as np
import pytest

from _scoring import score_clips
from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker
from server.tracking.result import TrackResult

N_FRAMES = 100  # per clip, consecutive (the pupil prior is temporal)


def _eye_region(i: int, r: TrackResult) -> dict:
    """Unrounded eye-region points only (pupils, brows, eye corners)."""
    pts = {k: [p.x, p.y] for k, p in r.points.items() if k.startswith(("pupil_", "brow_", "eye_"))}
    return {"face": list(r.face) if r.face else None, "points": pts}


def _measure(shared_data, shared_eval) -> tuple[dict[str, float], dict[str, float]]:
    errs: dict[str, list[float]] = {"pupils": [], "brows": [], "eyes": []}
    rs: dict[str, list[float]] = {"brow": [], "gaze": [], "roll": []}
    for c in score_clips(shared_data, shared_eval, N_FRAMES, lambda: Tracker(TrackerConfig(postprocess=False)),
                         _eye_region):
        for g in errs:
            errs[g] += c["errs"][g]
        for k in rs:
            if c["r"][k] is not None:
                rs[k].append(c["r"][k])
    return ({g: float(np.mean(v)) for g, v in errs.items()},
            {k: float(np.mean(v)) if v else 0.0 for k, v in rs.items()})


@pytest.mark.data
def test_eye_region_floors_on_real_clips(shared_data, shared_eval) -> None:
    nme, r = _measure(shared_data, shared_eval)
    print("eyes clip floors:", nme, r)
    assert nme["pupils"] < FLOORS["pupils"], (nme, r)
    assert nme["brows"] < FLOORS["brows"], (nme, r)
    assert nme["eyes"] < FLOORS["eyes"], (nme, r)
    assert r["brow"] > FLOORS["r_brow"], (nme, r)
    assert r["gaze"] > FLOORS["r_gaze"], (nme, r)
    assert r["roll"] > FLOORS["r_roll"], (nme, r)


#: measured on these frames: pupils 0.059, brows 0.105, eyes 0.117; r brow 0.53, gaze 0.14,
#: roll 0.52 (before the Timm & Barth pupils / band brows: pupils ~0.09, brows ~0.19);
#: pupils 0.041 with the candidate-pixel objective and the two-eye check (r roll 0.70);
#: brows 0.068, r brow 0.69 with the eye-line placement, symmetry prior, tail lower edge;
#: brows 0.064, r brow 0.69 with the mid point's lift above the band centre
FLOORS = {"pupils": 0.05, "brows": 0.075, "eyes": 0.13, "r_brow": 0.60, "r_gaze": 0.05, "r_roll": 0.45}
