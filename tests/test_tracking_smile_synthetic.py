"""The smile channels against the synthetic actor's exact corner raise (``mouth_smile`` parameter:
+1 = the corners 0.15 IPD above neutral, the channel's scale), after a neutral calibration."""

from __future__ import annotations

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.pipeline import Tracker


class _Run:
    def __init__(self, mode: str) -> None:
        self.actor = SyntheticActor(640, 480, 30.0, seed=0, markers=mode == "markers")
        cfg = TrackerConfig(mode="markers", markers="blue") if mode == "markers" else TrackerConfig()
        self.tracker = Tracker(cfg)
        self.i = 0
        self.hold({}, 20)
        self.tracker.calibrate_neutral(10)
        self.hold({}, 12)

    def hold(self, params: dict[str, float], n: int = 20) -> np.ndarray:
        """Render ``params`` for ``n`` frames; the last 8 frames' smile l/r and mouth_open, mean."""
        rows = []
        for _ in range(n):
            img, _truth = self.actor.render_params(params, self.i)
            ch = self.tracker.process(img, self.i / self.actor.fps).channels
            self.i += 1
            rows.append([np.nan if ch.get(k) is None else ch[k] for k in ("mouth_smile_l", "mouth_smile_r", "mouth_open")])
        return np.nanmean(np.array(rows[-8:], dtype=float), axis=0)


@pytest.mark.slow
def test_marker_smile_reads_the_exact_raise() -> None:
    run = _Run("markers")
    for smile in (0.6, -0.4, 1.0):
        got = run.hold({"mouth_smile": smile})
        assert got[:2] == pytest.approx([smile, smile], abs=0.05), (smile, got)
    # rolled head: the face frame removes the roll
    assert run.hold({"mouth_smile": 0.5, "head_roll": 12.0})[:2] == pytest.approx([0.5, 0.5], abs=0.05)
    # an open mouth alone barely reads as a smile (the corners drop with the mouth's centre)
    got = run.hold({"mouth_open": 0.6})
    assert got[2] == pytest.approx(0.6, abs=0.05) and np.all(np.abs(got[:2]) < 0.15), got


@pytest.mark.slow
def test_markerless_smile_has_the_sign_and_order_of_the_raise() -> None:
    """The marker-less corners under-read the raise (measured 0.37-0.56 for 0.6, 0.60-0.82 for 1.0,
    -0.24 to -0.36 for -0.4), but keep its sign and order, and an open mouth stays near 0."""
    run = _Run("markerless")
    neutral = run.hold({})
    assert np.all(np.abs(neutral[:2]) < 0.15), neutral
    up, down, full = (run.hold({"mouth_smile": s}) for s in (0.6, -0.4, 1.0))
    assert np.all(up[:2] > 0.25) and np.all(down[:2] < -0.12) and np.all(full[:2] > up[:2] + 0.1), (up, down, full)
    opened = run.hold({"mouth_open": 0.6})
    assert opened[2] > 0.4 and np.all(np.abs(opened[:2]) < 0.2), opened
