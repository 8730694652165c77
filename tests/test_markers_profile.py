"""Marker profiles, presets, layouts and calibration from a sample pixel."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from server.sources.synthetic import MARKER_PRESETS_HSV, SyntheticActor
from server.tracking.markers import (
    PRESETS,
    LayoutError,
    MarkerColor,
    MarkerProfile,
    MarkerTracker,
    ProfileError,
    load_profile,
    profile_from_sample,
    resolve_layout,
)


@pytest.mark.parametrize("name", ["blue", "green", "magenta", "yellow"])
def test_presets_contain_their_sticker_colour(name: str) -> None:
    prof = load_profile(name)
    (c,) = prof.colors
    h, s, v = MARKER_PRESETS_HSV[name]
    assert c.lo[0] <= h <= c.hi[0] and c.lo[1] <= s <= c.hi[1] and c.lo[2] <= v <= c.hi[2]
    # and none of the other presets' colours
    for other, (oh, os_, ov) in MARKER_PRESETS_HSV.items():
        if other != name:
            assert not (c.lo[0] <= oh <= c.hi[0] and c.lo[1] <= os_ <= c.hi[1]), (name, other)
    assert load_profile(name.upper()) == prof  # case-insensitive, a copy
    assert load_profile(name) is not PRESETS[name]


def test_unknown_profile_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="unknown marker profile 'purple'"):
        load_profile("purple")
    with pytest.raises(ProfileError):
        load_profile("")
    bad = tmp_path / "bad.toml"
    bad.write_text("colors = [[[")
    with pytest.raises(ProfileError, match="not valid"):
        load_profile(str(bad))
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"colors": [{"name": "x", "lo": [200, 0, 0], "hi": [10, 255, 255]}]}))
    with pytest.raises(ProfileError, match="out of range"):
        load_profile(str(wrong))
    nolayout = tmp_path / "nolayout.json"
    nolayout.write_text(json.dumps({"colors": [{"name": "x", "lo": [1, 2, 3], "hi": [10, 255, 255]}],
                                    "layout": "missing.toml"}))
    with pytest.raises(ProfileError, match="cannot read layout"):
        load_profile(str(nolayout))


def test_profile_validation() -> None:
    with pytest.raises(ValueError):
        MarkerProfile(colors=[])
    with pytest.raises(ValueError):
        MarkerProfile(colors=[MarkerColor(name="a", lo=(1, 200, 0), hi=(2, 100, 255))])
    with pytest.raises(ValueError):
        MarkerProfile(colors=PRESETS["blue"].colors, min_size=0.1, max_size=0.05)
    with pytest.raises(ValueError):
        MarkerColor(name="a", lo=(1, 2, 3), hi=(4, 5, 6), role="eyes")


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_profile_save_load_round_trip(tmp_path: Path, suffix: str) -> None:
    prof = MarkerProfile(
        name='two "colours"',
        colors=[MarkerColor(name="blue", lo=(96, 130, 50), hi=(124, 255, 255), role="brows"),
                MarkerColor(name="red", lo=(172, 120, 60), hi=(6, 255, 255), role="mouth")],
        layout="2+2+2", min_size=0.012, max_size=0.07, max_elongation=2.5, min_fill=0.5, roi_margin=0.1)
    path = prof.save(tmp_path / f"p{suffix}")
    assert load_profile(str(path)) == prof
    assert MarkerProfile.load(path) == prof


def test_profile_with_layout_file(tmp_path: Path) -> None:
    (tmp_path / "corners.toml").write_text(
        'name = "corners"\npoints = ["mouth_r", "mouth_l", "brow_l_mid", "brow_r_mid"]\n'
        '[template]\nbrow_l_mid = [0.6, 0.4]\n')
    prof = MarkerProfile(colors=PRESETS["blue"].colors, layout="corners.toml")
    path = prof.save(tmp_path / "p.toml")
    loaded = load_profile(str(path))
    lay = loaded.resolved_layout()
    assert lay.points == ("brow_l_mid", "brow_r_mid", "mouth_l", "mouth_r")  # canonical order
    assert lay.template["brow_l_mid"] == (0.6, 0.4)
    MarkerTracker(loaded)  # usable


def test_layouts() -> None:
    assert resolve_layout("3+3+4").points == (
        "brow_l_inner", "brow_l_mid", "brow_l_outer", "brow_r_inner", "brow_r_mid", "brow_r_outer",
        "mouth_l", "mouth_r", "mouth_top", "mouth_bottom")
    assert resolve_layout("2+2+2").points == (
        "brow_l_inner", "brow_l_outer", "brow_r_inner", "brow_r_outer", "mouth_l", "mouth_r")
    assert resolve_layout(" 1 + 1 + 0 ").points == ("brow_l_mid", "brow_r_mid")
    assert resolve_layout(["mouth_top", "mouth_bottom"]).points == ("mouth_top", "mouth_bottom")
    for bad in ("4+3+4", "3+3+1", "0+0+0", "three", "x.yaml"):
        with pytest.raises(LayoutError):
            resolve_layout(bad)
    with pytest.raises(LayoutError, match="unknown point"):
        resolve_layout(["pupil_l"])


def test_layout_file_json(tmp_path: Path) -> None:
    p = tmp_path / "l.json"
    p.write_text(json.dumps({"points": ["brow_l_inner", "brow_r_inner"]}))
    assert resolve_layout(str(p)).points == ("brow_l_inner", "brow_r_inner")
    p.write_text(json.dumps({"points": "brow_l_inner"}))
    with pytest.raises(LayoutError, match="points"):
        resolve_layout(str(p))


@pytest.mark.parametrize("colour", ["blue", "magenta", "yellow"])
def test_profile_from_sample_on_a_marker(colour: str, tmp_path: Path) -> None:
    actor = SyntheticActor(markers=colour, seed=4)
    frame, truth = actor.render(0)
    x, y = truth.markers["brow_l_mid"]
    prof = profile_from_sample(frame, int(round(x)), int(round(y)), name=f"my-{colour}")
    (c,) = prof.colors
    h, s, v = MARKER_PRESETS_HSV[colour]
    assert c.lo[0] <= h <= c.hi[0] and c.lo[1] <= s
    # the sampled profile tracks every marker through the script, and survives a save/load
    prof = load_profile(str(prof.save(tmp_path / "sampled.toml")))
    tracker = MarkerTracker(prof)
    for i in range(0, len(actor), 20):
        frame, truth = actor.render(i)
        det = tracker.detect(frame, truth.face_box)
        assert set(det.points) == set(truth.markers)
        for n, (mx, my) in truth.markers.items():
            assert math.hypot(det.points[n].x - mx, det.points[n].y - my) < 1.0


def test_profile_from_sample_wraps_red() -> None:
    img = np.full((80, 80, 3), 128, np.uint8)  # a red sticker on grey
    img[35:45, 35:40] = (40, 20, 220)    # red, hue ~ 175
    img[35:45, 40:45] = (30, 10, 225)    # red, hue ~ 2
    prof = profile_from_sample(img, 40, 40)
    (c,) = prof.colors
    assert c.wraps, (c.lo, c.hi)


def test_profile_from_sample_rejects_non_markers() -> None:
    actor = SyntheticActor(markers="blue", seed=4)
    frame, truth = actor.render(0)
    x, y = truth.points["pupil_l"]
    fx, fy, fw, fh = truth.face_box
    with pytest.raises(ProfileError, match="not a saturated colour"):
        profile_from_sample(frame, int(fx + fw / 2), int(fy + fh * 0.1))   # forehead skin
    with pytest.raises(ProfileError, match="outside"):
        profile_from_sample(frame, 10_000, 5)
    with pytest.raises(ProfileError):
        profile_from_sample(np.zeros((10, 10), np.uint8), 5, 5)


def test_profile_from_sample_rejects_a_colour_that_fills_its_surroundings() -> None:
    """A saturated colour is no sticker when it is not a small blob: a shirt, a wall, skin under
    warm light (QA: skin on lp_d3 saturates past MIN_SAMPLE_SATURATION above the black level)."""
    img = np.full((240, 320, 3), 128, np.uint8)
    img[120:, :] = (200, 60, 20)             # a blue shirt across the frame's lower half
    img[40:50, 60:70] = (200, 60, 20)        # a sticker of the same blue
    with pytest.raises(ProfileError, match="no sticker"):
        profile_from_sample(img, 160, 180)
    (c,) = profile_from_sample(img, 65, 45).colors   # the sticker itself is fine
    assert c.lo[0] <= 110 <= c.hi[0]
    img[80:88, :] = (200, 60, 20)            # a thin stripe across the frame: small, but no blob
    with pytest.raises(ProfileError, match="no sticker"):
        profile_from_sample(img, 160, 84)


def test_profile_from_sample_rejects_skin_and_accepts_painted_markers(shared_data: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    cap = cv2.VideoCapture(str(shared_data / "clips" / "lp_d3.mp4"))
    ok, frame = cap.read()
    assert ok
    for xy in ((256, 256), (256, 150), (200, 300)):   # nose bridge, forehead, cheek
        with pytest.raises(ProfileError, match="no sticker"):
            profile_from_sample(frame, *xy)
    ref = json.loads((shared_data / "reference" / "lp_d3.json").read_text())
    cap = cv2.VideoCapture(str(shared_data / "clips_markers" / "lp_d3_markers.mp4"))
    ok, frame = cap.read()
    assert ok
    for name in ("brow_l_mid", "brow_r_inner", "mouth_l", "mouth_top"):
        x, y = ref["frames"][0]["points"][name]
        (c,) = profile_from_sample(frame, int(round(x)), int(round(y))).colors
        assert c.lo[0] <= MARKER_PRESETS_HSV["blue"][0] <= c.hi[0]


def test_a_new_profile_does_not_need_the_configured_one() -> None:
    """set_marker_profile (the server's set_markers) on a tracker whose configured profile cannot
    be loaded: the new profile is used, the old one is never loaded."""
    from server.tracking.config import TrackerConfig
    from server.tracking.pipeline import Tracker

    tracker = Tracker(TrackerConfig(markers="nonexistent_preset"))
    tracker.set_marker_profile(load_profile("blue"))
    actor = SyntheticActor(markers="blue", seed=4)
    frame, truth = actor.render(0)
    res = tracker.process(frame, 0.0)
    assert tracker.config.mode == "markers"
    assert res.face is not None and "brow_l_mid" in res.points
