"""bench/bench_blinks.py: its scoring of one eye's blink channel against a lid-gap series, and a
one-clip run end to end (skipped without ../shared)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

from bench_blinks import eye_scores  # noqa: E402


def test_eye_scores_counts_hits_false_closures_and_ranking() -> None:
    gap = np.array([0.3] * 16 + [0.05, 0.05, 0.05, 0.05])  # median 0.3: four closed frames
    channel = np.array([0.0] * 15 + [0.9] + [1.0, 1.0, 0.4, math.nan])  # one false closure, one miss, one unknown
    s = eye_scores(channel, gap)
    assert s["hit"] == pytest.approx(2 / 3)  # the NaN frame is not scored
    assert s["false"] == pytest.approx(1 / 16)
    # closed (1, 1, 0.4) against open (15 x 0, 0.9): 1 > 0.9 twice, 0.4 > 15 of 16
    assert s["auc"] == pytest.approx((16 + 16 + 15) / 48)
    assert 0.5 < s["r"] < 1.0


def test_eye_scores_without_closed_frames_leaves_hit_and_auc_undefined() -> None:
    s = eye_scores(np.zeros(20), np.full(20, 0.3))
    assert math.isnan(s["hit"]) and math.isnan(s["auc"]) and math.isnan(s["r"]) and s["false"] == 0.0


@pytest.mark.data
@pytest.mark.slow
def test_one_clip_runs_end_to_end(shared_data: Path) -> None:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_blinks.py"), "--transforms", "mirror", "lp_d0"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = {line.split()[0]: line.split()[1:] for line in out.stdout.splitlines()
            if line.split() and line.split()[0] in ("baseline", "mirror")}
    # lp_d0's one blink: every closed frame read closed and no open one, mirrored or not
    for name in ("baseline", "mirror"):
        hit, false = float(rows[name][0]), float(rows[name][1])
        assert hit == 1.0 and false == 0.0, (name, rows[name])
