"""The upright frame for a tilted head (server/tracking/upright.py) and the face tracker's turned
searches, against the synthetic actor's exact truth; one data check that the dev clips never use it."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import TrackerConfig
from server.tracking.face import ACQUIRE_ROLL, FaceTracker
from server.tracking.pipeline import Tracker
from server.tracking.result import PointObs
from server.tracking import upright
from server.tracking.upright import (MOUTH_HINT_MAX_AGE_S, MOUTH_HINT_SIGMA_DEG, MOUTH_OFFSET_MIN, MOUTH_ON, REGION, ROLL_OFF, ROLL_ON,
                                      RollTracker, Turn, UprightCanvas, turn_point)

FPS = 30.0
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(640, 480, FPS, seed=4)


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


# -- the geometry ------------------------------------------------------------------------------

def test_turn_levels_a_tilted_line_and_maps_back_exactly() -> None:
    box = (200.0, 100.0, 200.0, 200.0)
    roll = math.radians(30.0)
    turn = Turn.about(box, roll)
    c = np.array([box[0] + 0.5 * box[2] - 0.5, box[1] + 0.5 * box[3] - 0.5])
    # a pupil line at +30 deg (the actor's left pupil lower) through the face centre
    d = 60.0 * np.array([math.cos(roll), math.sin(roll)])
    pl, pr = c + d, c - d
    m = turn.m
    ul, ur = (m[:, :2] @ p + m[:, 2] for p in (pl, pr))
    assert abs(ul[1] - ur[1]) < 1e-9 and ul[0] > ur[0]        # level, left pupil still image-right
    np.testing.assert_allclose(m[:, :2] @ c + m[:, 2], c, atol=1e-9)  # the face centre stays
    for p, u in ((pl, ul), (pr, ur)):
        np.testing.assert_allclose(turn.to_image(*u), p, atol=1e-9)
    q = turn.point_to_image(PointObs(float(ul[0]), float(ul[1]), 0.7, False))
    assert (q.conf, q.valid) == (0.7, False) and math.hypot(q.x - pl[0], q.y - pl[1]) < 1e-9
    # a rectangle keeps its size; its centre is turned back
    r = (250, 150, 40, 30)
    back = turn.rect_to_image(r)
    assert back[2:] == (40, 30)
    cx, cy = turn.to_image(r[0] + 19.5, r[1] + 14.5)
    assert abs(back[0] + 19.5 - cx) <= 0.5 and abs(back[1] + 14.5 - cy) <= 0.5


def test_canvas_holds_the_turned_region_in_image_coordinates() -> None:
    rng = np.random.default_rng(1)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 2.0)
    box = (220.0, 120.0, 180.0, 180.0)
    turn = Turn.about(box, math.radians(-20.0))
    canvas = UprightCanvas()
    bgr, gray = canvas.warp(frame, box, turn)
    assert bgr.shape == frame.shape and gray.shape == frame.shape[:2]
    whole = cv2.warpAffine(frame, turn.m, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    x0, y0 = int(math.floor(box[0] + REGION[0] * box[2])), int(math.floor(box[1] + REGION[1] * box[2]))
    x1, y1 = int(math.ceil(box[0] + REGION[2] * box[2])), int(math.ceil(box[1] + REGION[3] * box[2]))
    np.testing.assert_array_equal(bgr[y0:y1, x0:x1], whole[y0:y1, x0:x1])
    np.testing.assert_array_equal(gray[y0:y1, x0:x1], cv2.cvtColor(whole[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY))
    # the canvases are reused, not reallocated, frame after frame
    again, _ = canvas.warp(frame, box, turn)
    assert again is bgr


# -- the roll estimate and its hysteresis --------------------------------------------------------

def test_roll_tracker_enters_only_when_the_mouth_agrees_and_leaves_below_roll_off() -> None:
    rt = RollTracker()
    for k in range(10):  # a wrong pupil line at -16 deg, the mouth level: never turned
        rt.update(math.radians(-16.0), math.radians(-4.0), k / FPS)
    assert not rt.upright and rt.detect_roll == 0.0
    rt.reset()
    for k in range(10):  # a tilted head: pupils and mouth both at 25 deg
        rt.update(math.radians(25.0), math.radians(25.0), k / FPS)
    assert rt.upright and abs(rt.detect_roll - math.radians(25.0)) < math.radians(0.5)
    for k in range(10, 20):  # no mouth: the pupils keep it
        rt.update(math.radians(25.0), None, k / FPS)
    assert rt.upright and abs(math.degrees(rt.roll) - 25.0) < 0.5
    # the head comes back upright: the frame is dropped once the roll is under ROLL_OFF
    seen_between = False
    for k in range(20, 60):
        line = math.radians(max(0.0, 25.0 - (k - 20)))  # the pupil line: 25 -> 0 deg
        rt.update(line, line, k / FPS)
        seen_between |= rt.upright and abs(rt.roll) < ROLL_ON
    assert seen_between and not rt.upright  # hysteresis: kept between ROLL_OFF and ROLL_ON
    assert ROLL_OFF < MOUTH_ON < ROLL_ON


def test_roll_tracker_forgets_a_face_gone_for_a_second() -> None:
    rt = RollTracker()
    rt.found_at(ACQUIRE_ROLL, 0.0)
    assert rt.upright and rt.detect_roll == ACQUIRE_ROLL
    rt.lost(0.5)
    assert rt.upright
    rt.lost(1.6)
    assert not rt.upright and rt.roll == 0.0


# -- the mouth corners' line as a second opinion on the pupil line ----------------------------------

def test_roll_hint_is_the_mouth_line_plus_the_learnt_offset() -> None:
    rt = RollTracker()
    assert rt.hint(0.0, 0.0) is None  # nothing seen
    for k in range(MOUTH_OFFSET_MIN - 1):  # this face's mouth line sits 2 deg below its pupil line
        rt.update(math.radians(3.0), math.radians(1.0), k / FPS)
    assert rt.hint(0.0, MOUTH_OFFSET_MIN / FPS) is None  # the offset is not learnt yet
    now = MOUTH_OFFSET_MIN / FPS
    rt.update(math.radians(3.0), math.radians(1.0), now)
    hint = rt.hint(0.0, now)
    assert hint is not None
    assert math.degrees(hint[0]) == pytest.approx(3.0, abs=1e-6)
    assert math.degrees(hint[1]) == pytest.approx(MOUTH_HINT_SIGMA_DEG)
    # in a detection frame turned by 20 deg, the same line reads 20 deg less
    turned = rt.hint(math.radians(20.0), now)
    assert turned is not None and math.degrees(turned[0]) == pytest.approx(-17.0, abs=1e-6)
    # a frame without an accepted pair (a blink) leaves the offset; the mouth line moves on (it
    # follows each line by half: 1 -> 3 deg), and the hint with it (3 + the offset 2)
    rt.update(None, math.radians(5.0), now + 1.0 / FPS)
    moved = rt.hint(0.0, now + 2.0 / FPS)
    assert moved is not None and math.degrees(moved[0]) == pytest.approx(5.0, abs=1e-6)
    # frames without a mouth line (a hand over the mouth): the hint lasts MOUTH_HINT_MAX_AGE_S,
    # then a stale line gives none, whatever the head does meanwhile
    last = now + 1.0 / FPS
    for k in range(2, 30):
        rt.update(math.radians(10.0), None, now + k / FPS)
    assert rt.hint(0.0, last + 0.5 * MOUTH_HINT_MAX_AGE_S) is not None
    assert rt.hint(0.0, last + 1.5 * MOUTH_HINT_MAX_AGE_S) is None
    rt.update(math.radians(10.0), math.radians(8.0), now + 30 / FPS)  # the mouth is back
    assert rt.hint(0.0, now + 30 / FPS) is not None


def test_roll_hint_offset_ignores_a_lopsided_mouth_and_follows_a_slow_change() -> None:
    rt = RollTracker()
    k = 0
    for k in range(30):
        rt.update(0.0, 0.0, k / FPS)
    # one frame of a lopsided smile (the mouth line 25 deg off the pupil line): beyond 3 sigma,
    # not learnt as this face's offset
    rt.update(0.0, math.radians(-25.0), (k + 1) / FPS)
    assert rt._offset == 0.0
    # a slow change of the face's offset (4 deg, within 3 sigma) is followed in a few seconds
    for j in range(k + 2, k + 2 + int(8 * FPS)):
        rt.update(math.radians(4.0), 0.0, j / FPS)
    hint = rt.hint(0.0, j / FPS)
    assert hint is not None and math.degrees(hint[0]) == pytest.approx(4.0, abs=0.1)
    rt.reset()
    assert rt.hint(0.0, j / FPS) is None


def test_roll_hint_off_and_without_a_mouth(monkeypatch: pytest.MonkeyPatch) -> None:
    rt = RollTracker()
    for k in range(20):  # pupils only (marker-less mouth not found): no mouth line, no hint
        rt.update(0.0, None, k / FPS)
    assert rt.hint(0.0, 20 / FPS) is None
    for k in range(20, 40):
        rt.update(0.0, 0.0, k / FPS)
    assert rt.hint(0.0, 40 / FPS) is not None
    monkeypatch.setattr(upright, "MOUTH_HINT_SIGMA_DEG", 0.0)
    assert rt.hint(0.0, 40 / FPS) is None


def test_tracker_passes_the_mouth_hint_to_the_pupil_pair_check(actor: SyntheticActor,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    hints: list[tuple[float, float] | None] = []
    tracker = Tracker(TrackerConfig())
    pair = tracker.pupils.detect_pair

    def spy(gray, rois, box, avoid=None, roll_hint=None):  # type: ignore[no-untyped-def]
        hints.append(roll_hint)
        return pair(gray, rois, box, avoid, roll_hint)

    monkeypatch.setattr(tracker.pupils, "detect_pair", spy)
    for i in range(MOUTH_OFFSET_MIN + 10):
        img, _ = actor.render_params({}, i)
        tracker.process(img, i / FPS)
    assert hints[0] is None  # the first frames: no offset learnt yet
    late = [h for h in hints[-5:] if h is not None]
    assert len(late) == 5  # once learnt, every frame with a mouth has one
    for angle, sigma in late:  # an upright synthetic head: the pupil line is level
        assert abs(math.degrees(angle)) < 2.0 and math.degrees(sigma) == pytest.approx(MOUTH_HINT_SIGMA_DEG)


# -- the face tracker's turned searches -----------------------------------------------------------

@pytest.mark.parametrize("tilt", [35.0, -35.0])
def test_a_face_tilted_beyond_the_cascade_is_acquired_by_the_turned_search(actor: SyntheticActor, tilt: float) -> None:
    upright_only = 0
    ft = FaceTracker()
    found_at = None
    for i in range(8):
        img, truth = actor.render_params({"head_roll": tilt}, i)
        gray = _gray(img)
        upright_only += bool(ft.search_band(gray, 60.0, 480.0))
        obs = ft.update(gray, i / FPS)
        if obs is not None and found_at is None:
            found_at = i
            roll = ft.search_roll
            c = (obs.box[0] + obs.box[2] / 2, obs.box[1] + obs.box[3] / 2)
            tc = (truth.face_box[0] + truth.face_box[2] / 2, truth.face_box[1] + truth.face_box[3] / 2)
    assert upright_only == 0  # the upright cascade does not see a 35 deg head at all
    # the first fruitless search tries both turns: a head tilted either way at the start is
    # found on the first frame (later ones turn one way on every 4th search)
    assert found_at == 0, found_at
    assert roll == pytest.approx(math.copysign(ACQUIRE_ROLL, tilt))
    assert math.hypot(c[0] - tc[0], c[1] - tc[1]) < 0.15 * truth.face_box[2]


def test_window_search_turned_by_the_roll_keeps_a_tilted_face(actor: SyntheticActor) -> None:
    img, _ = actor.render_params({"head_roll": 0.0}, 0)
    ft = FaceTracker()
    obs = ft.update(_gray(img), 0.0)
    assert obs is not None
    box = obs.box
    misses_upright = misses_turned = 0
    for i in range(1, 20):
        img, _ = actor.render_params({"head_roll": 35.0}, i)
        gray = _gray(img)
        misses_upright += ft.detect_near(gray, box, roll=0.0) is None
        misses_turned += ft.detect_near(gray, box, roll=math.radians(35.0)) is None
    assert misses_upright >= 15 and misses_turned == 0


# -- the whole pipeline on a tilting head ---------------------------------------------------------

def _track(actor: SyntheticActor, rolls: list[float]) -> tuple[int, dict[str, list[float]], Tracker, list[float]]:
    tracker = Tracker(TrackerConfig(postprocess=False))
    found, errs, est = 0, {}, []
    for i, roll in enumerate(rolls):
        img, truth = actor.render_params({"head_roll": roll, "mouth_open": 0.4 * (i % 40 >= 20)}, i)
        r = tracker.process(img, i / FPS)
        est.append(math.degrees(tracker.roll.roll))
        if r.face is None:
            continue
        found += 1
        ipd = math.dist(truth.points["pupil_l"], truth.points["pupil_r"])
        for name, p in r.points.items():
            if name in truth.points and i >= 10:
                errs.setdefault(name.split("_")[0], []).append(math.dist((p.x, p.y), truth.points[name]) / ipd)
    return found, errs, tracker, est


def test_a_head_tilting_to_40_degrees_and_back_is_tracked_throughout(actor: SyntheticActor) -> None:
    rolls = [40.0 * math.sin(math.pi * k / 150.0) for k in range(151)]  # 0 -> 40 -> 0 deg over 5 s
    found, errs, tracker, est = _track(actor, rolls)
    assert found == len(rolls)
    upright = {g: float(np.median(v)) for g, v in _track(actor, [0.0] * 60)[1].items()}
    tilted = {g: float(np.median(v)) for g, v in errs.items()}
    # as accurate as the upright head (measured: pupil 0.012-0.013, brow 0.06-0.07, mouth 0.03)
    for g in ("pupil", "brow", "mouth"):
        assert tilted[g] < upright[g] + 0.02, (g, tilted, upright)
    # the estimate follows the head within a few degrees, and the frame is dropped at the end
    assert max(abs(e - r) for e, r in zip(est[10:], rolls[10:])) < 6.0
    assert not tracker.roll.upright


def test_an_upright_head_never_uses_the_turned_frame(actor: SyntheticActor) -> None:
    _, _, tracker, est = _track(actor, [0.0] * 40)
    assert not tracker.roll.upright and max(abs(e) for e in est) < 3.0


@pytest.mark.data
def test_dev_clip_with_a_shadowed_wrong_pupil_never_turns(shared_data: Path) -> None:
    # lp_d3 frames 257-270: the detected pupil line reads -14..-17 deg while the head is at -5
    clip = shared_data / "clips" / "lp_d3.mp4"
    cap = cv2.VideoCapture(str(clip))
    tracker = Tracker(TrackerConfig())
    i, turned = 0, 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        tracker.process(frame, i / 30.0)
        turned += tracker.roll.upright
        i += 1
    cap.release()
    assert i > 300 and turned == 0


def test_marker_mode_turns_only_the_pupils_of_a_tilted_head() -> None:
    actor = SyntheticActor(markers="blue", seed=3)
    tracker = Tracker(TrackerConfig(mode="markers", markers="blue", postprocess=False))
    errs: dict[str, list[float]] = {}
    for i in range(60):
        img, truth = actor.render_params({"head_roll": 30.0}, i)
        r = tracker.process(img, i / FPS)
        assert r.face is not None or i < 8
        if r.face is None or i < 15:
            continue
        ipd = math.dist(truth.points["pupil_l"], truth.points["pupil_r"])
        for name in ("pupil_l", "pupil_r", "brow_l_mid", "brow_r_outer", "mouth_l", "mouth_bottom"):
            p = r.points.get(name)
            assert p is not None, (i, name)
            errs.setdefault(name, []).append(math.dist((p.x, p.y), truth.markers.get(name, truth.points[name])) / ipd)
    assert tracker.roll.upright and abs(math.degrees(tracker.roll.roll) - 30.0) < 3.0
    # the eye ROIs the pupils used are reported turned back, as in marker-less mode
    from server.tracking.rois import select_rois
    upright_rois = select_rois(r.face, img.shape[1], img.shape[0])
    turn = Turn.about(r.face, r.turn)
    assert r.rois["eye_l"] == turn.rect_to_image(upright_rois["eye_l"]) != upright_rois["eye_l"]
    med = {n: float(np.median(v)) for n, v in errs.items()}
    assert med["pupil_l"] < 0.03 and med["pupil_r"] < 0.03, med    # turned, found and turned back
    assert all(med[n] < 0.01 for n in ("brow_l_mid", "brow_r_outer", "mouth_l", "mouth_bottom")), med


def test_turn_point_matches_the_canvas_turn() -> None:
    box = (200.0, 100.0, 200.0, 200.0)
    turn = Turn.about(box, math.radians(20.0))
    c = (box[0] + 0.5 * box[2] - 0.5, box[1] + 0.5 * box[3] - 0.5)
    for p in ((250.0, 160.0), (330.0, 290.0)):
        exp = turn.m[:, :2] @ np.array(p) + turn.m[:, 2]
        np.testing.assert_allclose(turn_point(p[0], p[1], math.radians(20.0), c), exp, atol=1e-9)


def test_detectors_turn_their_position_priors_with_the_frame() -> None:
    from server.tracking.brows import BrowDetector
    from server.tracking.mouth import MouthDetector

    c = (300.0, 200.0)
    a = math.radians(15.0)
    brows = BrowDetector()
    brows._pair = (340.0, 180.0, 260.0, 180.0)
    brows.turn(a, c)
    lx, ly, rx, ry = brows._pair
    # the pupil vector turns with the image (a 15 deg turn is no "jumped pupil" any more)
    assert math.degrees(math.atan2(ly - ry, lx - rx)) == pytest.approx(-15.0)
    assert math.hypot(lx - rx, ly - ry) == pytest.approx(80.0)
    mouth = MouthDetector()
    mouth._last = (300.0, 260.0, 270.0, 330.0)
    mouth.turn(a, c)
    nx, ny = turn_point(300.0, 260.0, a, c)
    assert mouth._last == pytest.approx((nx, ny, 270.0 + nx - 300.0, 330.0 + nx - 300.0))
    mouth.reset()
    mouth.turn(a, c)  # nothing to turn
    assert mouth._last is None


def test_entering_the_upright_frame_is_no_jumped_pupil_for_the_brows(actor: SyntheticActor) -> None:
    # a head at 16 deg from the first frame: the frame turns a few frames in; the brow detector's
    # pupil-jump check must not take that turn for a mis-detected pupil (it would hang a brow on
    # a made-up pupil for JUMP_HOLD frames: lp_d18 rotated -15 deg, brow errors 0.25 IPD)
    tracker = Tracker(TrackerConfig(postprocess=False))
    held = []
    for i in range(20):
        img, _ = actor.render_params({"head_roll": 16.0}, i)
        tracker.process(img, i / FPS)
        held.append(tracker.brows._held)
    assert tracker.roll.upright
    assert max(held) == 0, held


def test_results_carry_the_turn_through_post_processing(actor: SyntheticActor) -> None:
    tracker = Tracker(TrackerConfig())
    for i in range(20):
        img, _ = actor.render_params({"head_roll": 25.0}, i)
        r = tracker.process(img, i / FPS)
    assert r.state == "tracking" and math.degrees(r.turn) == pytest.approx(25.0, abs=2.0)
    assert r.channels["head_roll"] is not None
    img, _ = actor.render_params({}, 20)
    assert Tracker(TrackerConfig()).process(img, 0.0).turn == 0.0


def test_a_head_tilting_on_to_80_degrees_is_followed(actor: SyntheticActor) -> None:
    # beyond the turned acquisition's reach (about 40 deg), the window search follows the roll
    rolls = [80.0 * min(1.0, k / 90.0) for k in range(120)]
    found, errs, tracker, est = _track(actor, rolls)
    assert found == len(rolls) and abs(est[-1] - 80.0) < 3.0
    assert float(np.median(errs["pupil"])) < 0.03


def test_the_mouth_gets_the_images_black_level_not_the_canvas(actor: SyntheticActor) -> None:
    # a lifted black (contrast halved about mid-grey): the mouth corrects its colours by the
    # frame's black level; on the upright canvas the unwritten zeros would read as black 0
    from server.tracking.frames import black_level

    tracker = Tracker(TrackerConfig(postprocess=False))
    seen: list[int | None] = []
    real = tracker.mouth.detect

    def spy(frame, roi, face, black=None):  # type: ignore[no-untyped-def]
        seen.append(black if black is not None else black_level(frame))
        return real(frame, roi, face, black)

    tracker.mouth.detect = spy  # type: ignore[method-assign]
    for i in range(20):
        img, _ = actor.render_params({"head_roll": 25.0}, i)
        img = (img // 2 + 64).astype(np.uint8)
        tracker.process(img, i / FPS)
    assert tracker.roll.upright
    expected = black_level((actor.render_params({"head_roll": 25.0}, 19)[0] // 2 + 64).astype(np.uint8))
    assert expected >= 64 and seen[-1] == expected


def test_turn_maps_points_both_ways() -> None:
    from server.tracking.upright import Turn, face_centre

    box = (100.0, 80.0, 200.0, 200.0)
    turn = Turn.about(box, math.radians(33.0))
    for x, y in [(0.0, 0.0), (150.0, 260.0), (412.5, 37.25)]:
        assert turn.to_image(*turn.to_upright(x, y)) == pytest.approx((x, y), abs=1e-9)
    # the face centre is the turn's fixed point; another point turns about it
    assert turn.to_upright(*face_centre(box)) == pytest.approx(face_centre(box), abs=1e-9)
    assert turn.to_upright(0.0, 0.0) != pytest.approx((0.0, 0.0), abs=1.0)
