"""Eyelids and the blink channels: the aperture measure on drawn eyes, the open-level estimator,
the synthetic actor's exact blinks and wink (both modes), and the real clips against MediaPipe
FaceMesh's lid gap (``tests/data/mediapipe_lids.json``, made by ``bench/make_lid_reference.py``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from protocol.names import ARKIT_NAMES, CHANNEL_BY_NAME, CHANNEL_NAMES, arkit_values
from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.lids import eye_aperture, measure_eyelids
from server.tracking.pipeline import Tracker
from server.tracking.processing import blink
from server.tracking.processing.blink import BlinkEstimator, blink_value
from server.tracking.result import PointObs

LIDS = Path(__file__).resolve().parent / "data" / "mediapipe_lids.json"
SKIN = (120, 150, 200)  # BGR: Cr ~ 155


def _eye_image(opening: float, iris: tuple[int, int, int] = (60, 70, 90)) -> tuple[np.ndarray, tuple, tuple]:
    """A skin patch with one eye 60 px wide: a sclera/iris opening ``opening`` eye widths high, and
    the lash line; returns the image and the eye's corners."""
    img = np.full((120, 160, 3), SKIN, np.uint8)
    inner, outer = (50.0, 60.0), (110.0, 60.0)
    if opening > 0:
        cv2.ellipse(img, (80, 60), (30, max(1, int(round(30 * opening)))), 0, 0, 360, (235, 235, 235), -1)
        cv2.circle(img, (80, 60), 11, iris, -1)
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.ellipse(mask, (80, 60), (30, max(1, int(round(30 * opening)))), 0, 0, 360, 255, -1)
        img[mask == 0] = SKIN
    cv2.ellipse(img, (80, 60), (30, max(1, int(round(30 * opening)))), 0, 180, 360, (40, 45, 60), 2)
    return img, inner, outer


def test_aperture_grows_with_the_opening_and_ignores_a_lash_line() -> None:
    values = [eye_aperture(*_eye_image(o)) for o in (0.0, 0.15, 0.3, 0.45)]
    assert all(v is not None for v in values)
    assert values == sorted(values) and values[0] < 0.05 < 0.2 < values[-1], values
    # a pale (grey-blue) iris is as "open" as a dark one: the cue is colour, not darkness
    pale = eye_aperture(*_eye_image(0.3, iris=(170, 150, 140)))
    assert pale is not None and abs(pale - values[2]) < 0.25 * values[2]


def test_aperture_is_none_when_it_cannot_be_measured() -> None:
    img, inner, outer = _eye_image(0.3)
    assert eye_aperture(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), inner, outer) is None  # no colour channels
    grey = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    assert eye_aperture(grey, inner, outer) is None  # colourless (grey or IR camera): skin not red
    assert eye_aperture(img, (80.0, 60.0), (83.0, 60.0)) is None  # an eye 3 px wide
    assert eye_aperture(img, (150.0, 110.0), (210.0, 110.0)) is None  # patch mostly outside the frame
    assert eye_aperture(img, (math.nan, 60.0), outer) is None
    got = measure_eyelids(img, {"eye_l_inner": PointObs(*inner), "eye_l_outer": PointObs(*outer),
                                "eye_r_inner": PointObs(*inner)})  # the right eye lacks a corner
    assert set(got) == {"l"} and got["l"] == eye_aperture(img, inner, outer)


def test_blink_value_maps_the_ratio_to_the_open_level() -> None:
    assert blink_value(0.3, 0.3) == 0.0
    assert blink_value(blink.OPEN_RATIO * 0.3, 0.3) == pytest.approx(0.0)
    assert blink_value(blink.CLOSED_RATIO * 0.3, 0.3) == pytest.approx(1.0)
    assert blink_value(0.0, 0.3) == 1.0 and blink_value(0.5, 0.3) == 0.0
    mid = 0.5 * (blink.OPEN_RATIO + blink.CLOSED_RATIO) * 0.3
    assert blink_value(mid, 0.3) == pytest.approx(0.5)
    assert blink_value(0.1, 0.0) == 0.0


def test_open_level_learns_the_eye_and_survives_a_wink() -> None:
    est = BlinkEstimator()
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(300):  # 10 s of an open eye, aperture 0.3 +- noise, the other eye not seen
        t += 1 / 30
        out = est.update(t, {"l": 0.3 + 0.02 * float(rng.standard_normal())})
        assert out["eye_blink_r"] is None
    level = est.open_level["l"]
    assert 0.3 < level < 0.34  # the upper part of the open range
    closed = [est.update(t + (k + 1) / 30, {"l": 0.06})["eye_blink_l"] for k in range(15)]  # a 0.5 s wink
    assert min(closed) == 1.0
    assert est.open_level["l"] > 0.95 * level  # the wink barely lowers the open level
    t += 0.5
    # a missing aperture gives None and keeps the level; a repeated or backwards timestamp is harmless
    assert est.update(t, {})["eye_blink_l"] is None and est.open_level["l"] > 0.95 * level
    assert est.update(t - 1.0, {"l": 0.3})["eye_blink_l"] == 0.0
    assert est.update(t, {"l": math.nan})["eye_blink_l"] is None
    est.reset()
    assert est.open_level == {} and est.update(0.0, {"l": 0.2})["eye_blink_l"] == 0.0


def test_blink_channels_are_in_the_protocol() -> None:
    assert CHANNEL_NAMES[11:13] == ("eye_blink_l", "eye_blink_r")  # appended: v1.0 indices unchanged
    spec = CHANNEL_BY_NAME["eye_blink_l"]
    assert (spec.lo, spec.hi, spec.neutral) == (0.0, 1.0, 0.0)
    assert {"eyeBlinkLeft", "eyeBlinkRight"} <= set(ARKIT_NAMES)
    got = arkit_values({"eye_blink_l": 0.75, "eye_blink_r": None})
    assert got["eyeBlinkLeft"] == 0.75 and "eyeBlinkRight" not in got


def _synthetic_run(mode: str) -> tuple[np.ndarray, np.ndarray]:
    """The synthetic actor's whole script: truth blink (l, r) and the channels, per frame."""
    actor = SyntheticActor(640, 480, 30.0, seed=0, markers=mode == "markers")
    cfg = TrackerConfig(mode="markers", markers="blue") if mode == "markers" else TrackerConfig()
    tracker = Tracker(cfg)
    truth, got = [], []
    for i in range(len(actor)):
        img, tr = actor.render(i)
        r = tracker.process(img, i / actor.fps)
        truth.append((tr.params["blink_l"], tr.params["blink_r"]))
        got.append([math.nan if r.channels.get(n) is None else r.channels[n] for n in ("eye_blink_l", "eye_blink_r")])
    return np.array(truth), np.array(got)


@pytest.mark.slow
@pytest.mark.parametrize("mode,open_p99", [("markerless", 0.1), ("markers", 0.25)])
def test_synthetic_blinks_and_wink(mode: str, open_p99: float) -> None:
    """Exact truth: both blinks and the left-eye wink read closed, open eyes read ~0 (in marker mode
    the blue brow stickers sit near the patch's top edge and add a little noise)."""
    truth, got = _synthetic_run(mode)
    assert np.isfinite(got).all()  # every frame of the script has a face and both eyes
    for k in range(2):
        t, c = truth[:, k], got[:, k]
        assert np.corrcoef(t, c)[0, 1] > 0.95
        assert (c[t >= 0.9] >= 0.8).all(), c[t >= 0.9]
        assert np.percentile(c[t == 0.0], 99) < open_p99
    wink = (truth[:, 0] >= 0.9) & (truth[:, 1] == 0.0)  # the script's left-eye wink
    assert wink.sum() >= 3
    assert (got[wink, 0] >= 0.8).all() and (got[wink, 1] < 0.2).all()


def _clip_blinks(shared_data: Path, clip: str, mode: str = "markerless") -> np.ndarray:
    folder, suffix = ("clips", "") if mode == "markerless" else ("clips_markers", "_markers")
    cap = cv2.VideoCapture(str(shared_data / folder / f"{clip}{suffix}.mp4"))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    tracker = Tracker(TrackerConfig(mode="markers", markers="blue") if mode == "markers" else TrackerConfig())
    out, i = [], 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        r = tracker.process(frame, i / fps)
        out.append([math.nan if r.channels.get(n) is None else r.channels[n] for n in ("eye_blink_l", "eye_blink_r")])
        i += 1
    cap.release()
    return np.array(out)


def _truth(clip: str, n: int) -> np.ndarray:
    data = json.loads(LIDS.read_text())[clip]
    g = np.array([[math.nan if v is None else v for v in data[s][:n]] for s in ("l", "r")]).T
    return g / np.nanmedian(g, axis=0)  # lid gap relative to the clip's typical (open) gap


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["markerless", "markers"])
@pytest.mark.parametrize("clip", ["lp_d0", "lp_d18"])
def test_real_blinks_against_mediapipe(shared_data: Path, clip: str, mode: str) -> None:
    """lp_d0 (one blink) and lp_d18 (two, a pale iris): every frame MediaPipe sees closed (lid gap
    under half the clip's typical one) reads > 0.5, open frames (gap > 0.8 of it) do not, and the
    channel follows the lid (measured r 0.89-0.99, 0 false closures; floors below)."""
    got = _clip_blinks(shared_data, clip, mode)
    ratio = _truth(clip, len(got))
    for k in range(2):
        c, q = got[:, k], ratio[:, k]
        m = np.isfinite(c) & np.isfinite(q)
        closed, opened = m & (q < 0.5), m & (q > 0.8)
        assert closed.sum() >= 3
        assert (c[closed] > 0.5).mean() >= 0.8, c[closed]
        assert (c[opened] > 0.5).mean() <= 0.02
        truth = np.clip((blink.OPEN_RATIO - q[m]) / (blink.OPEN_RATIO - blink.CLOSED_RATIO), 0.0, 1.0)
        assert np.corrcoef(c[m], truth)[0, 1] > 0.8


@pytest.mark.data
@pytest.mark.slow
def test_real_winks_and_squints_rank_above_open_eyes(shared_data: Path) -> None:
    """lp_d3 (winks, frowning squints) and lp_d12 (warm light: a dark iris as red as skin): closed
    frames still rank above open ones (ROC area, measured 0.83-0.95; floor 0.75); documented as
    the weak cases (docs/tracking.md, "Eyelids")."""
    for clip in ("lp_d3", "lp_d12"):
        got = _clip_blinks(shared_data, clip)
        ratio = _truth(clip, len(got))
        for k in range(2):
            c, q = got[:, k], ratio[:, k]
            m = np.isfinite(c) & np.isfinite(q)
            pos, neg = c[m & (q < 0.5)], c[m & (q > 0.8)]
            auc = float((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())
            assert auc >= 0.75, (clip, k, auc)
