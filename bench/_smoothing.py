"""The smoothing filters' lag/jitter measurement (``tests/test_processing_filters.py`` uses it too),
here so that ``bench_filters.py`` runs without the tests (and pytest) installed."""

from __future__ import annotations

import numpy as np

FACE_W = 200.0  # pixels
FPS = 30.0


def _signal(seed: int, speed_fw: float = 0.5, sigma_fw: float = 0.01, fps: float = FPS, jitter: float = 0.2):
    """Static 2 s, ramp 2 s at ``speed_fw`` face widths/s, static again; Gaussian noise; jittered dt."""
    rng = np.random.default_rng(seed)
    n = int(7 * fps)
    dt = (1.0 / fps) * (1.0 + jitter * rng.uniform(-1.0, 1.0, n))
    t = np.cumsum(dt)
    speed = speed_fw * FACE_W
    truth = np.where(t < 2, 0.0, np.where(t < 4, (t - 2) * speed, 2 * speed))
    obs = truth + rng.normal(0.0, sigma_fw * FACE_W, n)
    return t, truth, obs, speed


def _run(filt, t, obs, scale=FACE_W):
    out = np.empty_like(obs)
    mask = np.array([True])
    for k, (ti, o) in enumerate(zip(t, obs)):
        out[k] = filt.update(float(ti), np.array([[o, -o]]), mask, scale)[0, 0]
    return out


def lag_and_jitter(make, seeds=range(6), speed_fw=0.5):
    """(mean lag on the ramp in seconds, output noise std at rest / input noise std)."""
    lags, jits = [], []
    for seed in seeds:
        t, truth, obs, speed = _signal(seed, speed_fw)
        out = _run(make(), t, obs)
        ramp = (t > 2.7) & (t < 4.0)  # steady part of the ramp
        rest = ((t > 1.0) & (t < 2.0)) | (t > 5.0)
        lags.append(np.mean(truth[ramp] - out[ramp]) / speed)
        jits.append(np.std(out[rest] - truth[rest]) / (0.01 * FACE_W))
    return float(np.mean(lags)), float(np.mean(jits))
