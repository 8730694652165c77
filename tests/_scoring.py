"""Clip-floor helper: run a tracker over the first frames of every real clip, score with ../shared/eval.

Used by the accuracy-floor tests (test_tracking_clips.py, test_tracking_eyes_clips.py,
test_tracking_mouth_clips.py); each decides which tracker to run and what to predict.
``load_scorer`` and ``read_frames`` serve tests that score one clip their own way, and
``ScoredClip`` tests that compare ways of tracking one clip (test_offline_track.py,
test_lookahead.py).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from server.cli.track import result_row
from server.tracking.pipeline import Tracker
from server.tracking.result import TrackResult

#: (frame index, tracker result) -> the scorer's prediction for that frame ({"face", "points"})
Predict = Callable[[int, TrackResult], dict[str, Any]]


def row_prediction(index: int, result: TrackResult) -> dict[str, Any]:
    """The prediction as ``server track`` writes it (rounded), points the tracker did not find left out."""
    row = result_row(index, result)
    return {"face": row["face"], "points": {k: v for k, v in row["points"].items() if v is not None}}


def load_scorer(shared_eval: Path) -> Any:
    """The shared scorer module (``../shared/eval/score.py``: ``score_clip(ref, pred)``)."""
    if str(shared_eval) not in sys.path:
        sys.path.insert(0, str(shared_eval))
    import score  # type: ignore[import-not-found]

    return score


class ScoredClip:
    """One real clip (``NAME.mp4``, its frames decoded), its reference and the shared scorer, for
    tests that compare ways of tracking it: :meth:`r` scores (index, TrackResult) pairs."""

    def __init__(self, shared_data: Path, shared_eval: Path, name: str) -> None:
        self.score = load_scorer(shared_eval)
        self.ref = json.loads((shared_data / "reference" / f"{name}.json").read_text())
        self.frames = read_frames(shared_data / "clips" / f"{name}.mp4")
        self.fps = float(self.ref["fps"])

    def r(self, results: Iterable[tuple[int, TrackResult]]) -> dict[str, float]:
        """The scorer's per-clip Pearson r per signal (mouth_open, mouth_wide, brow, gaze, roll)."""
        return self.score.score_clip(self.ref, {i: row_prediction(i, res) for i, res in results})["r"]


def read_frames(path: Path, n: int | None = None) -> list[np.ndarray]:
    """The first ``n`` (default: all) decoded frames of a video."""
    cap = cv2.VideoCapture(str(path))
    frames: list[np.ndarray] = []
    while n is None or len(frames) < n:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def score_clips(shared_data: Path, shared_eval: Path, n_frames: int, make_tracker: Callable[[], Tracker],
                predict: Predict = row_prediction,
                frame_fn: Callable[[np.ndarray], np.ndarray] | None = None) -> Iterator[dict[str, Any]]:
    """``score.score_clip`` of each clip (name order) on its first ``n_frames`` frames, a fresh tracker each
    (``frame_fn``: a change made to every frame first, e.g. a grey copy)."""
    score = load_scorer(shared_eval)
    for ref_path in sorted((shared_data / "reference").glob("*.json")):
        ref = json.loads(ref_path.read_text())
        ref["frames"] = ref["frames"][:n_frames]
        cap = cv2.VideoCapture(str(shared_data / "clips" / f"{ref_path.stem}.mp4"))
        tracker = make_tracker()
        pred = {}
        for i in range(n_frames):
            ok, frame = cap.read()
            if not ok:
                break
            if frame_fn is not None:
                frame = frame_fn(frame)
            pred[i] = predict(i, tracker.process(frame, i / ref["fps"]))
        cap.release()
        yield score.score_clip(ref, pred)
