"""bench/bench_peers.py runs where MediaPipe is absent: it says why it skipped MediaPipe and
still times full-frame Haar (in a subprocess: the benchmark pins its process to one core)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _clip(path: Path, frames: int = 3) -> None:
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (96, 96))
    if not out.isOpened():
        pytest.skip("this OpenCV build cannot write mp4v")
    rng = np.random.default_rng(0)
    for _ in range(frames):
        out.write(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8))
    out.release()


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "bench" / "bench_peers.py"), *args],
                          capture_output=True, text=True, timeout=120)


def test_haar_only_prints_every_setting(tmp_path: Path) -> None:
    clip = tmp_path / "noise.mp4"
    _clip(clip)
    res = _run("--no-mediapipe", "--haar-every", "1", str(clip))
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("full-frame Haar 96x96")]
    assert len(lines) == 3
    assert all("ms/frame" in ln and "3 frames" in ln for ln in lines)
    assert "MediaPipe" not in res.stdout


def test_missing_mediapipe_is_reported_not_fatal(tmp_path: Path) -> None:
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("mediapipe is installed here; the skip message cannot be seen")
    clip = tmp_path / "noise.mp4"
    _clip(clip)
    res = _run("--haar-every", "1", str(clip))
    assert res.returncode == 0, res.stderr
    assert "MediaPipe FaceMesh: skipped" in res.stdout
    assert 'pip install "mediapipe==0.10.14"' in res.stdout


def test_no_clips_is_a_clear_error(tmp_path: Path) -> None:
    res = _run(str(tmp_path / "missing.mp4"))
    assert res.returncode != 0
    assert "cannot open" in res.stdout + res.stderr
