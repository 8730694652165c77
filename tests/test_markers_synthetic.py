"""Marker mode against the synthetic actor's exact ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.markers import MarkerColor, MarkerProfile, MarkerTracker, load_profile
from server.tracking.markers.blobs import color_mask
from server.tracking.markers.layout import MARKER_POINTS
from server.tracking.result import PointObs

TOL_PX = 1.0  # sub-pixel centres: the drawn stickers are anti-aliased discs of radius 4.5 px


def _run(actor: SyntheticActor, tracker: MarkerTracker, frames, pupils: bool = False):
    for i in frames:
        frame, truth = actor.render(i)
        pp = None
        if pupils:
            pp = {k: PointObs(*truth.points[k]) for k in ("pupil_l", "pupil_r")}
        yield i, truth, tracker.detect(frame, truth.face_box, None, pp)


def _check_exact(truth, det, expected_names) -> None:
    assert set(det.points) == set(truth.markers), (truth.frame, sorted(det.points), sorted(truth.markers))
    for name, (x, y) in truth.markers.items():
        p = det.points[name]
        assert math.hypot(p.x - x, p.y - y) < TOL_PX, (truth.frame, name, (p.x, p.y), (x, y))
        assert p.valid
    assert set(truth.markers) <= set(expected_names)


@pytest.fixture(scope="module")
def blue_actor() -> SyntheticActor:
    return SyntheticActor(markers="blue", seed=3)


def test_all_markers_found_and_named(blue_actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("blue"))
    n = 0
    for _, truth, det in _run(blue_actor, tracker, range(0, len(blue_actor), 2)):
        _check_exact(truth, det, MARKER_POINTS)
        assert det.state == "ok"
        assert det.mask is not None and det.mask_roi is not None
        assert det.mask.shape == (det.mask_roi[3], det.mask_roi[2])
        assert det.mask.dtype == np.uint8 and set(np.unique(det.mask)) <= {0, 255}
        # raw markers: one per blob, named ones carry the layout index as a stable id
        named = [m for m in det.markers if m.name is not None]
        assert sorted(m.id for m in named) == sorted(MARKER_POINTS.index(m.name) for m in named)
        assert len({m.id for m in det.markers}) == len(det.markers)
        n += 1
    assert n == len(range(0, len(blue_actor), 2))


def test_with_pupils_roll_aware(blue_actor: SyntheticActor) -> None:
    """Given the pupils (the eye line), naming is done in the rolled face frame; the script rolls the head."""
    rolls = [abs(blue_actor.script_params(i)["head_roll"]) for i in range(len(blue_actor))]
    assert max(rolls) > 5.0  # the script does exercise roll
    tracker = MarkerTracker(load_profile("blue"))
    for _, truth, det in _run(blue_actor, tracker, range(0, len(blue_actor), 3), pupils=True):
        _check_exact(truth, det, MARKER_POINTS)


def test_cold_start_every_frame(blue_actor: SyntheticActor) -> None:
    """Without history (reset before each frame) geometry alone names every marker."""
    tracker = MarkerTracker(load_profile("blue"))
    for i in range(0, len(blue_actor), 7):
        tracker.reset()
        frame, truth = blue_actor.render(i)
        _check_exact(truth, tracker.detect(frame, truth.face_box), MARKER_POINTS)


@pytest.mark.parametrize("hidden", ["brow_l_mid", "mouth_top", "mouth_l", "brow_r_outer"])
def test_hidden_marker_reported_missing_others_keep_identity(hidden: str) -> None:
    first, last = 40, 55
    actor = SyntheticActor(markers="blue", seed=5, hidden_markers={hidden: (first, last)})
    tracker = MarkerTracker(load_profile("blue"))
    seen_partial = 0
    for i, truth, det in _run(actor, tracker, range(30, 70)):
        if first <= i <= last:
            assert hidden not in truth.markers
            assert hidden not in det.points, f"frame {i}: {hidden} invented"
            assert det.state == "partial"
            seen_partial += 1
        _check_exact(truth, det, MARKER_POINTS)
    assert seen_partial == last - first + 1
    # it comes back under its own name
    assert hidden in det.points


def test_two_markers_hidden_at_once() -> None:
    actor = SyntheticActor(markers="blue", seed=6, hidden_markers={"brow_l_inner": (20, 30), "mouth_r": (25, 35)})
    tracker = MarkerTracker(load_profile("blue"))
    for _, truth, det in _run(actor, tracker, range(10, 45)):
        _check_exact(truth, det, MARKER_POINTS)


def test_distractor_not_taken_as_marker() -> None:
    actor = SyntheticActor(markers="blue", seed=7, distractor=True)
    tracker = MarkerTracker(load_profile("blue"))
    near_face = 0
    for _, truth, det in _run(actor, tracker, range(0, len(actor), 4)):
        assert truth.distractor is not None
        _check_exact(truth, det, MARKER_POINTS)
        x, y, w, h = truth.distractor
        rx, ry, rw, rh = det.mask_roi
        if x < rx + rw and x + w > rx and y < ry + rh and y + h > ry:
            near_face += 1  # the pen is inside the searched ROI: it was seen and rejected
            assert det.mask[int(max(y, ry) - ry):int(min(y + h, ry + rh) - ry),
                            int(max(x, rx) - rx):int(min(x + w, rx + rw) - rx)].any()
        for p in det.points.values():
            assert not (x - 2 <= p.x <= x + w + 2 and y - 2 <= p.y <= y + h + 2)
    assert near_face > 0, "the distractor never came near the face ROI: the test would prove nothing"


def test_wrong_profile_gives_no_markers(blue_actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("green"))
    for _, truth, det in _run(blue_actor, tracker, range(0, len(blue_actor), 10)):
        assert det.state == "no_markers"
        assert det.points == {}
    tracker = MarkerTracker(load_profile("yellow"))
    for _, truth, det in _run(blue_actor, tracker, range(0, len(blue_actor), 25)):
        assert det.state == "no_markers" and det.points == {}


def test_two_colours_with_roles() -> None:
    actor = SyntheticActor(markers={"brows": "blue", "mouth": "green"}, seed=8)
    blue, green = load_profile("blue").colors[0], load_profile("green").colors[0]
    profile = MarkerProfile(name="two", colors=[blue.model_copy(update={"role": "brows"}),
                                                green.model_copy(update={"role": "mouth"})])
    tracker = MarkerTracker(profile)
    for _, truth, det in _run(actor, tracker, range(0, len(actor), 4)):
        _check_exact(truth, det, MARKER_POINTS)
        assert det.state == "ok"
    # only the brow colour: the mouth is reported missing, the brows are still right
    tracker = MarkerTracker(load_profile("blue"))
    for _, truth, det in _run(actor, tracker, range(0, len(actor), 12)):
        assert set(det.points) == {n for n in truth.markers if n.startswith("brow_")}
        assert det.state == "partial"


def test_layout_2_2_2() -> None:
    actor = SyntheticActor(markers="blue", seed=9, marker_layout="2+2+2")
    profile = load_profile("blue").model_copy(update={"layout": "2+2+2"})
    tracker = MarkerTracker(profile)
    expected = {"brow_l_inner", "brow_l_outer", "brow_r_inner", "brow_r_outer", "mouth_l", "mouth_r"}
    for _, truth, det in _run(actor, tracker, range(0, len(actor), 3)):
        assert set(truth.markers) == expected
        _check_exact(truth, det, expected)
        assert det.state == "ok"


def test_layout_mismatch_extra_markers_not_named_wrongly(blue_actor: SyntheticActor) -> None:
    """A 2+2+2 profile on 3+3+4 stickers: no brow_mid exists to be invented, nothing is misnamed."""
    tracker = MarkerTracker(load_profile("blue").model_copy(update={"layout": "2+2+2"}))
    for _, truth, det in _run(blue_actor, tracker, range(0, 120, 4)):
        for name, p in det.points.items():
            x, y = truth.markers[name]
            assert math.hypot(p.x - x, p.y - y) < TOL_PX, (truth.frame, name)


def test_bad_inputs_never_raise(blue_actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("blue"))
    frame, truth = blue_actor.render(0)
    for bad_frame in (None, np.zeros((0, 0, 3), np.uint8), np.zeros((100, 100), np.uint8),
                      frame.astype(np.float32), np.zeros((4, 4, 3), np.uint8)):
        det = tracker.detect(bad_frame, truth.face_box)  # type: ignore[arg-type]
        assert det.state == "no_markers" and det.points == {}
    for box in (None, (0, 0, 0, 0), (float("nan"), 0, 100, 100), (5000, 5000, 100, 100), (-500, -500, 10, 10)):
        det = tracker.detect(frame, box)  # type: ignore[arg-type]
        assert det.state == "no_markers" and det.points == {}
    grey = np.full_like(frame, 128)
    det = tracker.detect(grey, truth.face_box)
    assert det.state == "no_markers" and det.markers == []
    assert tracker.dropped["bad_frame"] == 5


def test_set_profile_and_reset(blue_actor: SyntheticActor) -> None:
    tracker = MarkerTracker(load_profile("green"))
    frame, truth = blue_actor.render(10)
    assert tracker.detect(frame, truth.face_box).state == "no_markers"
    tracker.set_profile(load_profile("blue"))
    _check_exact(truth, tracker.detect(frame, truth.face_box), MARKER_POINTS)
    tracker.reset()
    _check_exact(truth, tracker.detect(frame, truth.face_box), MARKER_POINTS)


def test_hue_wraparound_mask() -> None:
    """A range with lo H > hi H wraps through 0: hues 175 and 2 are in, 90 and 160 are out."""
    hsv = np.array([[[175, 200, 200], [2, 200, 200], [90, 200, 200], [160, 200, 200], [175, 50, 200]]], np.uint8)
    wrap = MarkerColor(name="red", lo=(170, 120, 60), hi=(8, 255, 255))
    assert wrap.wraps
    assert color_mask(hsv, wrap)[0].tolist() == [255, 255, 0, 0, 0]
    plain = MarkerColor(name="blue", lo=(85, 120, 60), hi=(95, 255, 255))
    assert color_mask(hsv, plain)[0].tolist() == [0, 0, 255, 0, 0]


def test_wrapping_profile_detects_markers() -> None:
    """Magenta stickers found by a range that wraps through H=0 (saturation keeps the lips out)."""
    actor = SyntheticActor(markers="magenta", seed=2)
    wrap = MarkerProfile(colors=[MarkerColor(name="wrap", lo=(140, 190, 60), hi=(3, 255, 255))])
    tracker = MarkerTracker(wrap)
    for _, truth, det in _run(actor, tracker, range(0, len(actor), 40)):
        _check_exact(truth, det, MARKER_POINTS)


def test_degenerate_marker_contour_fits_reproducibly() -> None:
    """OpenCV jitters a degenerate contour with its global RNG; the blob centre must not
    depend on what else used that RNG before."""
    import cv2

    from server.tracking.markers.blobs import BlobStats, _blob_from_contour

    cnt = np.array([[[10 + i, 20 + i]] for i in range(8)], np.int32)  # a straight line
    loose = load_profile("blue").model_copy(update={"max_elongation": 1e6, "min_fill": 0.0})
    results = []
    for seed in (1, 2, 3):
        cv2.setRNGSeed(seed)
        results.append(_blob_from_contour(cnt, 0.0, 1e9, loose, BlobStats()))
    assert results[0] is not None
    assert results[0] == results[1] == results[2]


@pytest.mark.parametrize("tilt", [44.0, -50.0])
def test_a_head_tilted_past_40_degrees_is_named_in_its_own_frame(blue_actor: SyntheticActor, tilt: float) -> None:
    """The pipeline tracks a tilted head in an upright frame and knows its roll: with it, the
    pupils' steep line is plausible and the markers are named in the tilted face frame (without
    it a 44 deg pupil line was refused, the upright box frame put the mouth markers in the brow
    region, and nothing was named right).  Cold start: no history to lean on."""
    _, upright = blue_actor.render_params({"head_roll": 0.0}, 0)
    frame, truth = blue_actor.render_params({"head_roll": tilt}, 0)
    box = upright.face_box  # the face's own (upright) box, centred on the tilted face
    pupils = {k: PointObs(*truth.points[k]) for k in ("pupil_l", "pupil_r")}
    tracker = MarkerTracker(load_profile("blue"))
    det = tracker.detect(frame, box, None, pupils, roll=math.radians(tilt))
    _check_exact(truth, det, MARKER_POINTS)
    assert tracker.dropped.get("implausible_pupils", 0) == 0
    # without the roll, the same frame is not named right (the failure this guards against)
    tracker.reset()
    det0 = tracker.detect(frame, box, None, pupils)
    wrong = [n for n, (x, y) in truth.markers.items()
             if n not in det0.points or math.hypot(det0.points[n].x - x, det0.points[n].y - y) > TOL_PX]
    assert wrong


def test_box_frame_turns_about_the_box_centre() -> None:
    from server.tracking.markers.naming import BOX_EYE_Y, FaceFrame

    box = (100.0, 50.0, 200.0, 200.0)
    upright = FaceFrame.from_box(box)
    assert (upright.ox, upright.oy) == pytest.approx((200.0, 50.0 + BOX_EYE_Y * 200.0))
    # a head rolled 90 deg (its left pupil straight below its right): "up" points image-right,
    # so the eye line sits right of the box centre by the same distance it sat above it
    turned = FaceFrame.from_box(box, math.radians(90.0))
    assert (turned.ox, turned.oy) == pytest.approx((200.0 + (0.5 - BOX_EYE_Y) * 200.0, 150.0))
    assert turned.roll == pytest.approx(math.radians(90.0))
    # face coordinates: the box centre is below the eye line in both
    for f in (upright, turned):
        u, v = f.to_face(np.array([[200.0, 150.0]]))[0]
        assert u == pytest.approx(0.0, abs=1e-9) and v < 0


def _sticker_scene(moves: dict[str, tuple[float, float]] | None = None, r: float = 4.5):
    """A skin frame with a blue sticker at every template point (IPD 90 px, pupils level), some
    moved (``moves``: name -> image position); returns the frame, the stickers and the pupils."""
    import cv2

    from server.tracking.markers.layout import DEFAULT_TEMPLATE

    frame = np.full((400, 500, 3), (120, 150, 200), np.uint8)
    cx, cy, ipd = 250.0, 200.0, 90.0
    pos = {n: (cx + u * ipd, cy - v * ipd) for n, (u, v) in DEFAULT_TEMPLATE.items()}
    pos.update(moves or {})
    for x, y in pos.values():
        cv2.circle(frame, (round(x * 16), round(y * 16)), round(r * 16), (205, 105, 22), -1, cv2.LINE_AA, 4)
    pupils = {"pupil_l": PointObs(cx + 0.5 * ipd, cy), "pupil_r": PointObs(cx - 0.5 * ipd, cy)}
    return frame, pos, pupils, (cx - 125.0, cy - 100.0, 250.0, 250.0)


@pytest.mark.parametrize(("gap", "angle"), [(1.8, 45.0), (2.1, 20.0), (2.4, -35.0), (2.6, 90.0)])
def test_two_touching_stickers_are_split_and_named(gap: float, angle: float) -> None:
    """Two stickers brought together (a turned head foreshortens the far brow) are one blob of
    twice a sticker's area: it is split in two across its long axis, both named, each centre
    within half a pixel (before, the brows had five markers and the naming shifted across the
    face).  ``gap``: the centres' distance in sticker radii (1.8: overlapping)."""
    outer = (250.0 + 0.88 * 90.0, 200.0 - 0.23 * 90.0)
    a = math.radians(angle)
    mid = (outer[0] - gap * 4.5 * math.cos(a), outer[1] - gap * 4.5 * math.sin(a))
    frame, pos, pupils, box = _sticker_scene({"brow_l_mid": mid})
    tracker = MarkerTracker(load_profile("blue"))
    det = tracker.detect(frame, box, None, pupils)
    assert set(det.points) == set(pos), sorted(det.points)
    for name, (x, y) in pos.items():
        p = det.points[name]
        assert math.hypot(p.x - x, p.y - y) < 0.5, (name, (p.x, p.y), (x, y))
    assert tracker.frames == 1


def test_single_stickers_are_not_split() -> None:
    """A larger sticker (1.4x the area) or an oblique one (elongation 1.5) stays one marker."""
    import cv2

    from server.tracking.markers.blobs import BlobStats, find_blobs

    frame, pos, _, _ = _sticker_scene()
    big = pos["brow_r_mid"]
    cv2.circle(frame, (round(big[0] * 16), round(big[1] * 16)), round(4.5 * math.sqrt(1.4) * 16), (205, 105, 22),
               -1, cv2.LINE_AA, 4)
    obl = pos["mouth_top"]
    cv2.ellipse(frame, (round(obl[0]), round(obl[1])), (7, 5), 30.0, 0, 360, (205, 105, 22), -1, cv2.LINE_AA)
    stats = BlobStats()
    blobs, _ = find_blobs(frame, (0, 0), 250.0, load_profile("blue"), stats)
    assert stats.split == 0 and len(blobs) == len(pos)


def test_pupil_detector_keeps_off_named_brow_stickers_only(blue_actor: SyntheticActor) -> None:
    """``last_stickers`` (the pupil detector's ``avoid`` discs) holds the blobs named as brow
    markers, not every marker-coloured blob: an unnamed one at the eye may be the eye itself (a
    blue iris, a blue light on the face), and keeping the pupils off it put them on the lids."""
    import cv2

    tracker = MarkerTracker(load_profile("blue"))
    frame, truth = blue_actor.render(0)
    frame = frame.copy()
    bx, by = truth.markers["brow_l_mid"]
    colour = tuple(int(v) for v in frame[int(round(by)), int(round(bx))])  # a sticker's own colour
    px, py = truth.points["pupil_r"]
    cv2.circle(frame, (int(round(px)), int(round(py))), 5, colour, -1, lineType=cv2.LINE_AA)
    det = tracker.detect(frame, truth.face_box, None, None)
    _check_exact(truth, det, MARKER_POINTS)
    unnamed = [m for m in det.markers if m.name is None]
    assert any(math.hypot(m.x - px, m.y - py) < 2.0 for m in unnamed)  # the "iris" was seen, not named
    brows = [n for n in truth.markers if n.startswith("brow_")]
    assert len(tracker.last_stickers) == len(brows)
    for x, y, d in tracker.last_stickers:
        assert math.hypot(x - px, y - py) > 2.0 * d  # no disc near the pupil
        assert min(math.hypot(x - truth.markers[n][0], y - truth.markers[n][1]) for n in brows) < TOL_PX
