"""Offline tracking (``python -m server track``, unless ``--causal``): ``OfflineRun``.

In marker mode it learns the pupils' relations to the brow markers on the input's first 300 frames
(``server.tracking.offline.PrimedMarkerRun``) and tracks the whole input from its first frame with
that prior (each frame detected once); in every mode the post-processing runs both ways
(``TwoWaySmoother``, see test_offline_smoother.py).  ``--causal`` tracks exactly as the live
server does.
Synthetic actor with stickers (an image folder, lossless) for the wiring; lp_d3's painted-marker
clip for what it is for (its detector pupils are ~10 % too wide for the first 70 frames, which a
live prior's running median learns and then unlearns).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from _scoring import ScoredClip, load_scorer, read_frames, row_prediction
from server.__main__ import main
from server.cli.track import result_row
from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.markers.pupil_prior import _RunningMedian
from server.tracking.offline import OfflineRun, PrimedMarkerRun, prime_marker_prior
from server.tracking.pipeline import Tracker

FRAMES = 36


@pytest.fixture(scope="module")
def marker_folder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[np.ndarray]]:
    folder = tmp_path_factory.mktemp("markers") / "actor"
    folder.mkdir()
    actor = SyntheticActor(markers="blue", seed=11)
    frames = []
    for i in range(FRAMES):
        img = actor.render(i)[0]
        cv2.imwrite(str(folder / f"{i:04d}.png"), img)
        frames.append(img)
    return folder, frames


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _live(frames: list[np.ndarray], prior=None) -> list[dict]:
    """What the library gives frame by frame (a folder's timestamps are i / 30)."""
    tracker = Tracker(TrackerConfig(mode="markers", markers="blue"))
    if prior is not None:
        tracker.set_marker_prior(prior)
    return [json.loads(json.dumps(result_row(i, tracker.process(f, i / 30.0)), separators=(",", ":")))
            for i, f in enumerate(frames)]


def _offline(frames: list[np.ndarray], mode: str = "markers") -> list[dict]:
    """What the library's offline run gives (OfflineRun: the prior primed, post-processing both ways)."""
    run = OfflineRun(((i, i / 30.0, f) for i, f in enumerate(frames)),
                     TrackerConfig(mode=mode, markers="blue"))
    return [json.loads(json.dumps(result_row(i, r), separators=(",", ":"))) for i, _ok, r in run]


def test_causal_is_the_live_trackers_output(marker_folder, tmp_path: Path, capsys) -> None:
    folder, frames = marker_folder
    dest = tmp_path / "one.jsonl"
    assert main(["track", str(folder), "--out", str(dest), "--mode", "markers", "--markers", "blue",
                 "--causal", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "primed" not in err and "both ways" not in err
    assert _rows(dest) == _live(frames)


def test_lookahead_is_the_live_servers_look_ahead(marker_folder, tmp_path: Path, capsys) -> None:
    from server.tracking.lookahead import LookaheadTracker

    folder, frames = marker_folder
    dest = tmp_path / "late.jsonl"
    annotated = tmp_path / "late.annotated.mp4"
    assert main(["track", str(folder), "--out", str(dest), "--mode", "markers", "--markers", "blue",
                 "--lookahead", "2", "--annotate", "--quiet"]) == 0
    assert "live with a 2-frame look-ahead" in capsys.readouterr().err
    ahead = LookaheadTracker(Tracker(TrackerConfig(mode="markers", markers="blue")), 2)
    got = ahead.run((i, f, i / 30.0) for i, f in enumerate(frames))
    want = [json.loads(json.dumps(result_row(i, r), separators=(",", ":"))) for i, r in got]
    assert _rows(dest) == want
    assert _rows(dest) != _live(frames)                          # not the causal tracking
    cap = cv2.VideoCapture(str(annotated))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES      # every frame drawn
    cap.release()
    with pytest.raises(SystemExit) as exc:                       # out of range: a usage error
        main(["track", str(folder), "--out", str(dest), "--lookahead", "31"])
    assert exc.value.code == 2 and "expected 0..30 frames" in capsys.readouterr().err


def test_offline_track_is_the_offline_run(marker_folder, tmp_path: Path, capsys) -> None:
    folder, frames = marker_folder
    dest = tmp_path / "two.jsonl"
    assert main(["track", str(folder), "--out", str(dest), "--mode", "markers", "--markers", "blue",
                 "--quiet"]) == 0
    assert "(pupil prior primed, smoothed both ways)" in capsys.readouterr().err
    rows = _rows(dest)
    assert rows == _offline(frames)
    assert all(r["points"]["brow_l_mid"] is not None for r in rows)


def test_primed_run_is_a_tracker_with_the_primed_prior(marker_folder) -> None:
    _folder, frames = marker_folder
    cfg = TrackerConfig(mode="markers", markers="blue")
    prior = prime_marker_prior(((i / 30.0, f) for i, f in enumerate(frames)), cfg)
    assert prior is not None and prior.state().frames >= FRAMES - 2 and prior.constrained == 0
    run = PrimedMarkerRun(((i / 30.0, f) for i, f in enumerate(frames)), cfg)
    assert run.primed and run.head_frames == FRAMES
    rows = [json.loads(json.dumps(result_row(i, r), separators=(",", ":")))
            for i, (_frame, _ok, r) in enumerate(run)]
    assert rows == _live(frames, prior)
    # the live prior waits for 15 consistent frames; the primed one constrains the first frame
    assert rows[0]["points"]["pupil_l"] != _live(frames[:1])[0]["points"]["pupil_l"]


def test_marker_less_offline_track_is_not_primed(marker_folder, tmp_path: Path, capsys) -> None:
    folder, frames = marker_folder
    dest = tmp_path / "ml.jsonl"
    assert main(["track", str(folder), "--out", str(dest), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "primed" not in err and "(smoothed both ways)" in err
    assert _rows(dest) == _offline(frames, "markerless")


def test_sampled_colour_is_used_for_priming_and_tracking(marker_folder, tmp_path: Path, capsys) -> None:
    folder, frames = marker_folder
    # a brow marker's pixel: the first frame's detected brow_l_mid, from a blue-preset run
    x, y = (int(round(v)) for v in _live(frames[:1])[0]["points"]["brow_l_mid"])
    dest = tmp_path / "sampled.jsonl"
    assert main(["track", str(folder), "--out", str(dest), "--sample", f"{x},{y}", "--quiet"]) == 0
    assert "(pupil prior primed" in capsys.readouterr().err
    rows = _rows(dest)
    assert sum(r["points"]["brow_l_mid"] is not None for r in rows) >= FRAMES - 2


@pytest.mark.parametrize("where", ["outside", "skin"])
def test_bad_sample_pixel_is_a_clear_error_not_a_traceback(marker_folder, tmp_path: Path, capsys, where) -> None:
    folder, frames = marker_folder
    h, w = frames[0].shape[:2]
    # outside the frame, or a pupil (dark, not a saturated sticker colour)
    x, y = (w + 50, h + 50) if where == "outside" else \
        (int(round(v)) for v in _live(frames[:1])[0]["points"]["pupil_l"])
    dest = tmp_path / "bad.jsonl"
    assert main(["track", str(folder), "--out", str(dest), "--sample", f"{x},{y}", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert f"--sample {x},{y}" in err and "Traceback" not in err
    assert ("outside" in err) if where == "outside" else ("not a saturated colour marker" in err)
    assert not dest.exists()


def test_too_few_frames_to_learn_leave_the_prior_empty(marker_folder, tmp_path: Path, capsys, caplog) -> None:
    folder, frames = marker_folder
    short = tmp_path / "short"
    short.mkdir()
    for i in range(5):                                       # fewer than the prior's 15 frames
        cv2.imwrite(str(short / f"{i:04d}.png"), frames[i])
    dest = tmp_path / "short.jsonl"
    assert main(["track", str(short), "--out", str(dest), "--mode", "markers", "--markers", "blue"]) == 0
    assert "too few frames" in caplog.text and "primed" not in capsys.readouterr().err
    cfg = TrackerConfig(mode="markers", markers="blue")
    run = PrimedMarkerRun(((i / 30.0, f) for i, f in enumerate(frames[:5])), cfg)
    assert not run.primed
    rows = [json.loads(json.dumps(result_row(i, r), separators=(",", ":")))
            for i, (_frame, _ok, r) in enumerate(run)]
    assert rows == _live(frames[:5])                         # exactly the live tracking


@pytest.mark.data
def test_lp_d3_mouth_wide_gains_from_the_learnt_prior(shared_data: Path, shared_eval: Path) -> None:
    """lp_d3's first 240 frames: the live prior's ratio drifts 0.78 -> 0.69 (r mouth_wide 0.795 when
    measured); primed on the same frames it starts at 0.69 (0.911)."""
    score = load_scorer(shared_eval)
    ref = json.loads((shared_data / "reference" / "lp_d3.json").read_text())
    ref["frames"] = ref["frames"][:240]
    frames = read_frames(shared_data / "clips_markers" / "lp_d3_markers.mp4", 240)
    assert len(frames) == 240
    cfg = TrackerConfig(mode="markers", markers="blue")

    def r_wide(primed: bool) -> float:
        tracker = Tracker(cfg)
        if primed:
            prior = prime_marker_prior(((i / 30.0, f) for i, f in enumerate(frames)), cfg)
            assert prior is not None
            tracker.set_marker_prior(prior)
        pred = {i: row_prediction(i, tracker.process(f, i / 30.0)) for i, f in enumerate(frames)}
        return score.score_clip(ref, pred)["r"]["mouth_wide"]

    one, two = r_wide(False), r_wide(True)
    assert two >= 0.88 and two >= one + 0.08, (one, two)


def test_marker_mode_eye_corners_centre_on_the_checked_pupils(marker_folder) -> None:
    """The corners' long-term eye centres come from the pupils the prior returned: with a primed
    separation 15 % narrower, the pupils move inwards and the corners with them, so each eye's
    centre-to-pupil offset (the gaze) is what it was with the primed one.  From the detector's
    pupils the corners would stay put: offsets +0.07 / -0.065 IPD further (measured)."""
    _folder, frames = marker_folder
    cfg = TrackerConfig(mode="markers", markers="blue")

    def offsets(scale: float) -> dict[str, float]:
        prior = prime_marker_prior(((i / 30.0, f) for i, f in enumerate(frames)), cfg)
        assert prior is not None
        ratio = _RunningMedian(prior.history)                  # a full window at scale x the primed
        for _ in range(prior.history):                         # ratio (the tracking pass's own
            ratio.append(scale * prior.state().ratio)          # frames cannot move its median)
        prior._ratio = ratio
        prior.separation_weight = 1.0                          # the separation from the brows alone
        tracker = Tracker(cfg)
        tracker.set_marker_prior(prior)
        offs: dict[str, list[float]] = {"l": [], "r": []}
        for i, f in enumerate(frames):
            p = tracker.process(f, i / 30.0).points
            ipd = abs(p["pupil_l"].x - p["pupil_r"].x)
            for side in ("l", "r"):
                centre = 0.5 * (p[f"eye_{side}_inner"].x + p[f"eye_{side}_outer"].x)
                offs[side].append((centre - p[f"pupil_{side}"].x) / ipd)
        return {side: float(np.mean(v[10:])) for side, v in offs.items()}

    learnt, narrow = offsets(1.0), offsets(0.85)
    for side in ("l", "r"):
        assert abs(narrow[side] - learnt[side]) < 0.01, (side, learnt, narrow)


def test_each_frame_is_detected_once_and_every_frame_annotated(marker_folder, tmp_path: Path,
                                                                 monkeypatch) -> None:
    """Priming keeps the first frames' detections and finishes them later: no second detection
    pass (the cost is the prior and the post-processing of those frames, twice).  The annotated
    video still has every frame (the primed ones are decoded again for drawing)."""
    folder, frames = marker_folder
    detected: list[float] = []
    original = Tracker.detect

    def spy(self, frame, t):
        detected.append(t)
        return original(self, frame, t)

    monkeypatch.setattr(Tracker, "detect", spy)
    dest = tmp_path / "ann.jsonl"
    assert main(["track", str(folder), "--out", str(dest), "--mode", "markers", "--markers", "blue",
                 "--annotate", "--quiet"]) == 0
    assert len(detected) == FRAMES
    assert len(_rows(dest)) == FRAMES
    cap = cv2.VideoCapture(str(tmp_path / "ann.annotated.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == FRAMES


@pytest.mark.data
def test_lp_d0_offline_beats_the_live_tracking(shared_data: Path, shared_eval: Path) -> None:
    """Marker-less lp_d0 (78 frames): the both-ways post-processing reads r mouth_open 0.989 and
    r brow 0.871 (measured), the causal one 0.975 and 0.836."""
    clip = ScoredClip(shared_data, shared_eval, "lp_d0")
    frames, fps = clip.frames, clip.fps
    assert len(frames) == 78
    tracker = Tracker(TrackerConfig())
    live = clip.r((i, tracker.process(f, i / fps)) for i, f in enumerate(frames))
    run = OfflineRun(((i, i / fps, f) for i, f in enumerate(frames)), TrackerConfig())
    offline = clip.r((i, res) for i, _ok, res in run)
    assert offline["mouth_open"] >= 0.98 and offline["brow"] >= 0.85, (live, offline)
    assert offline["mouth_open"] > live["mouth_open"] and offline["brow"] > live["brow"], (live, offline)
