"""Fixation through the PostProcessor: hold with decaying conf, expiry, jump rejection, conf floor."""

from __future__ import annotations

import math

import pytest

from server.tracking.processing import PostProcessor, ProcessingConfig
from server.tracking.processing.testing import make_face
from server.tracking.result import PointObs

DT = 1 / 30


def _pp(**kw) -> PostProcessor:
    return PostProcessor(ProcessingConfig(smoothing="none", **kw))


def test_dropout_holds_then_expires():
    pp = _pp(hold_frames=4, hold_seconds=10.0)
    first = pp.process(make_face(t=0.0))
    x0 = first.points["pupil_l"].x
    confs = []
    for k in range(1, 5):
        r = pp.process(make_face(t=k * DT, drop=("pupil_l",)))
        p = r.points["pupil_l"]
        assert not p.valid and p.x == pytest.approx(x0)
        confs.append(p.conf)
        assert r.channels["gaze_x_l"] is not None  # the held point still feeds channels
    assert all(a > b for a, b in zip(confs, confs[1:])) and confs[0] <= 0.5 and confs[-1] > 0
    r = pp.process(make_face(t=5 * DT, drop=("pupil_l",)))
    assert "pupil_l" not in r.points  # past the hold limit
    assert pp.stats["expired"] == 1 and pp.stats["held"] == 4
    # it comes back as soon as the detector sees it again
    r = pp.process(make_face(t=6 * DT, gaze=0.5))
    assert r.points["pupil_l"].valid


def test_hold_seconds_limit_uses_timestamps():
    pp = _pp(hold_frames=100, hold_seconds=0.2, mouth_hold_seconds=None)  # the mouth held like the rest
    pp.process(make_face(t=0.0))
    assert "mouth_l" in pp.process(make_face(t=0.1, drop=("mouth_l",))).points
    assert "mouth_l" not in pp.process(make_face(t=0.25, drop=("mouth_l",))).points


def test_mouth_is_held_briefly_by_default_then_dropped():
    """Fixation bridges a brief mouth dropout (marked not valid); the mouth's hold is short (0.1 s)."""
    pp = _pp()
    pp.process(make_face(t=0.0))
    r = pp.process(make_face(t=DT, drop=("mouth_l", "mouth_r", "brow_l_mid")))
    assert not r.points["mouth_l"].valid and not r.points["mouth_r"].valid  # held, not valid
    assert not r.points["brow_l_mid"].valid  # held
    assert r.points["mouth_top"].valid  # the points the detector gave are kept
    t = DT
    while t < 0.1 + DT:  # still missing past the mouth's hold limit: dropped, brows still held
        t += DT
        r = pp.process(make_face(t=t, drop=("mouth_l", "mouth_r", "brow_l_mid")))
    assert "mouth_l" not in r.points and "mouth_r" not in r.points
    assert not r.points["brow_l_mid"].valid
    r = pp.process(make_face(t=t + DT))
    assert r.points["mouth_l"].valid  # back at once


def test_mouth_hold_zero_never_holds_the_mouth():
    pp = _pp(mouth_hold_seconds=0.0)
    pp.process(make_face(t=0.0))
    r = pp.process(make_face(t=DT, drop=("mouth_l", "brow_l_mid")))
    assert "mouth_l" not in r.points and not r.points["brow_l_mid"].valid


def test_mouth_hold_seconds_shortens_only_the_mouth_hold():
    pp = _pp(hold_frames=100, hold_seconds=1.0, mouth_hold_seconds=0.1)
    pp.process(make_face(t=0.0))
    r = pp.process(make_face(t=0.05, drop=("mouth_l", "pupil_l")))
    assert not r.points["mouth_l"].valid and not r.points["pupil_l"].valid
    r = pp.process(make_face(t=0.15, drop=("mouth_l", "pupil_l")))
    assert "mouth_l" not in r.points and not r.points["pupil_l"].valid
    pp.set_option("mouth_hold_seconds", None)  # the common limit again
    pp.process(make_face(t=0.2))
    r = pp.process(make_face(t=0.5, drop=("mouth_l",)))
    assert not r.points["mouth_l"].valid


def test_held_point_follows_the_face_box():
    pp = _pp()
    a = pp.process(make_face(t=0.0, cx=320))
    b = pp.process(make_face(t=DT, cx=330, drop=("brow_l_mid",)))
    assert not b.points["brow_l_mid"].valid
    assert b.points["brow_l_mid"].x == pytest.approx(a.points["brow_l_mid"].x + 10)


def test_low_confidence_counts_as_dropout():
    pp = _pp(conf_floor=0.3, mouth_hold_seconds=None)
    pp.process(make_face(t=0.0))
    raw = make_face(t=DT, mouth_open=0.2)
    raw.points["mouth_bottom"] = PointObs(raw.points["mouth_bottom"].x, raw.points["mouth_bottom"].y, 0.1, True)
    r = pp.process(raw)
    assert not r.points["mouth_bottom"].valid and pp.stats["low_conf"] == 1


def test_invalid_and_nan_points_are_dropouts_not_crashes():
    pp = _pp(mouth_hold_seconds=None)
    pp.process(make_face(t=0.0))
    raw = make_face(t=DT)
    raw.points["mouth_top"] = PointObs(math.nan, 5.0)
    raw.points["mouth_l"] = PointObs(1.0, 2.0, 1.0, False)
    raw.points["nose_tip"] = PointObs(1.0, 2.0)
    r = pp.process(raw)
    assert not r.points["mouth_top"].valid and not r.points["mouth_l"].valid
    assert "nose_tip" not in r.points
    assert pp.stats["bad_points"] == 1 and pp.stats["unknown_points"] == 1


def test_single_frame_jump_is_rejected_and_a_lasting_move_is_accepted():
    pp = _pp(jump_max=0.2, jump_confirm=2, mouth_hold_seconds=None)
    a = pp.process(make_face(t=0.0))
    x0 = a.points["mouth_l"].x
    fw = a.face[2]
    raw = make_face(t=DT)
    p = raw.points["mouth_l"]
    raw.points["mouth_l"] = PointObs(p.x + 0.5 * fw, p.y)  # glitch: half a face width in one frame
    r = pp.process(raw)
    assert r.points["mouth_l"].x == pytest.approx(x0) and not r.points["mouth_l"].valid
    assert pp.stats["jumps"] == 1
    r = pp.process(make_face(t=2 * DT))  # back to normal: accepted
    assert r.points["mouth_l"].valid and r.points["mouth_l"].x == pytest.approx(x0)
    # the same far position twice in a row is a real relocation
    for k in (3, 4):
        raw = make_face(t=k * DT)
        raw.points["mouth_l"] = PointObs(p.x + 0.5 * fw, p.y)
        r = pp.process(raw)
    assert r.points["mouth_l"].valid and r.points["mouth_l"].x == pytest.approx(p.x + 0.5 * fw)
    assert pp.stats["relocations"] == 1


def test_whole_face_motion_is_not_a_jump():
    pp = _pp(jump_max=0.2)
    pp.process(make_face(t=0.0, cx=320, ipd=80))
    r = pp.process(make_face(t=DT, cx=420, ipd=100))  # fast head move and approach
    assert all(p.valid for p in r.points.values()) and pp.stats["jumps"] == 0


def test_face_lost_gives_no_points_and_all_channels_none():
    pp = _pp()
    pp.process(make_face(t=0.0))
    raw = make_face(t=DT)
    raw.face, raw.points = None, {}
    r = pp.process(raw)
    assert r.state == "face_lost" and r.points == {} and r.face is None
    assert set(r.channels) and all(v is None for v in r.channels.values())
    # back within the hold limit: tracking resumes normally
    r = pp.process(make_face(t=2 * DT))
    assert r.state == "tracking" and r.points["pupil_l"].valid


def test_reset_forgets_held_points_but_keeps_the_neutral():
    pp = _pp()
    pp.calibrate_neutral(1)
    pp.process(make_face(t=0.0, mouth_wide=0.5))
    neutral = pp.neutral
    pp.reset()
    r = pp.process(make_face(t=DT, drop=("pupil_l",)))
    assert "pupil_l" not in r.points
    assert pp.neutral == neutral and neutral.source == "calibrated"


def test_return_after_an_accepted_glitch_is_accepted_at_once():
    """A glitch under jump_max passes; the detector's return to the right place is a 'jump'
    from the glitch but agrees with the state before it: accepted, not held at the glitch."""
    pp = _pp(jump_max=0.2, jump_confirm=2)
    a = pp.process(make_face(t=0.0))
    x0, fw = a.points["pupil_l"].x, a.face[2]
    raw = make_face(t=DT)
    p = raw.points["pupil_l"]
    raw.points["pupil_l"] = PointObs(p.x + 0.15 * fw, p.y)  # under jump_max: accepted
    assert pp.process(raw).points["pupil_l"].valid
    raw = make_face(t=2 * DT)
    raw.points["pupil_l"] = PointObs(p.x - 0.15 * fw, p.y)  # 0.3 W from the glitch, 0.15 W from before it
    r = pp.process(raw)
    assert r.points["pupil_l"].valid and r.points["pupil_l"].x == pytest.approx(x0 - 0.15 * fw)
    assert pp.stats["returns"] == 1 and pp.stats["jumps"] == 0


def _blink(r, names=("pupil_l", "pupil_r"), dx=0.0, dy=0.0):
    """``r`` with the named pupils moved by (dx, dy) and marked not valid (the detector does not vouch)."""
    pts = dict(r.points)
    for n in names:
        p = pts[n]
        pts[n] = PointObs(p.x + dx, p.y + dy, p.conf, False)
    r.points = pts
    return r


@pytest.mark.parametrize("follow", [True, False])
def test_a_blink_s_held_pupils_follow_the_detections_common_sideways_offset(follow: bool):
    """Both pupils not vouched for (a blink): held, but with ``blink_gaze`` (the default) the held pair
    moves sideways by the detections' mean horizontal offset (a saccade made during the blink), while
    their distance and heights stay held (the detections' own spread and lid-line heights do not enter)."""
    pp = _pp(blink_gaze=follow)
    assert ProcessingConfig().blink_gaze  # on by default (the live, causal post-processing)
    first = pp.process(make_face(t=0.0))
    l0, r0 = first.points["pupil_l"], first.points["pupil_r"]
    # both detections 12 px to the image right on average (l +16, r +8), 9 px up onto the lash line
    raw = _blink(make_face(t=DT), ("pupil_l",), dx=16.0, dy=-9.0)
    raw = _blink(raw, ("pupil_r",), dx=8.0, dy=-9.0)
    r = pp.process(raw)
    pl, pr = r.points["pupil_l"], r.points["pupil_r"]
    assert not pl.valid and not pr.valid  # held
    shift = 12.0 if follow else 0.0
    assert pl.x == pytest.approx(l0.x + shift) and pr.x == pytest.approx(r0.x + shift)
    assert pl.y == pytest.approx(l0.y) and pr.y == pytest.approx(r0.y)  # heights held
    assert pl.x - pr.x == pytest.approx(l0.x - r0.x)  # the pupil distance held


def test_one_unvouched_pupil_is_held_where_it_was():
    """Only one pupil not vouched for (the weaker eye of an inconsistent pair): a plain hold."""
    pp = _pp()
    l0 = pp.process(make_face(t=0.0)).points["pupil_l"]
    r = pp.process(_blink(make_face(t=DT), ("pupil_l",), dx=15.0, dy=-9.0))
    assert not r.points["pupil_l"].valid and r.points["pupil_l"].x == pytest.approx(l0.x)
    assert r.points["pupil_r"].valid


def test_two_way_smoothing_holds_a_blink_s_pupils():
    """The offline / look-ahead smoother marks its post-processors ``two_way``, which ignore
    ``blink_gaze`` (a blink is filled from both sides there, which measured better than following
    the blink's detections)."""
    from server.tracking.config import TrackerConfig
    from server.tracking.offline import TwoWaySmoother

    sm = TwoWaySmoother(TrackerConfig(), chunk=1, margin=2)
    assert sm._forward.two_way and sm._backward().two_way
    live = PostProcessor()
    assert not live.two_way
    TwoWaySmoother(TrackerConfig(), chunk=1, margin=2, forward=live)  # --lookahead: the tracker's own
    assert live.two_way and live.config.blink_gaze  # the option itself is left as it was
    pp = PostProcessor(ProcessingConfig(smoothing="none"), two_way=True)
    first = pp.process(make_face(t=0.0))
    r = pp.process(_blink(make_face(t=DT), dx=12.0, dy=-9.0))
    assert not r.points["pupil_l"].valid and r.points["pupil_l"].x == pytest.approx(first.points["pupil_l"].x)


def test_mouth_corners_have_their_own_lower_jump_threshold():
    # a corner 0.1 W off for one frame (the lip colour's extreme on a cheek patch) is a jump for the
    # corners (0.05 W a frame) but not for the top / bottom or the brows (jump_max 0.2 W)
    pp = _pp(mouth_hold_seconds=None)
    a = pp.process(make_face(t=0.0))
    fw = a.face[2]
    raw = make_face(t=DT)
    moved = {n: raw.points[n] for n in ("mouth_l", "mouth_top", "brow_l_mid")}
    for n, p in moved.items():
        raw.points[n] = PointObs(p.x + 0.1 * fw, p.y)
    r = pp.process(raw)
    assert not r.points["mouth_l"].valid and r.points["mouth_l"].x == pytest.approx(a.points["mouth_l"].x)
    assert r.points["mouth_top"].valid and r.points["mouth_top"].x == pytest.approx(moved["mouth_top"].x + 0.1 * fw)
    assert r.points["brow_l_mid"].valid
    # a real fast move: accepted on its second frame
    for k in (2, 3):
        raw = make_face(t=k * DT)
        raw.points["mouth_l"] = PointObs(moved["mouth_l"].x + 0.1 * fw, moved["mouth_l"].y)
        r = pp.process(raw)
    assert r.points["mouth_l"].valid and r.points["mouth_l"].x == pytest.approx(moved["mouth_l"].x + 0.1 * fw)
    # None = the common jump_max; the option is live
    assert _pp(mouth_corner_jump_max=None)._fix.jump_max == pytest.approx(0.2)
    pp.set_option("mouth_corner_jump_max", None)
    assert pp._fix.jump_max == pytest.approx(0.2)
    pp.set_option("jump_max", 0.3)
    pp.set_option("mouth_corner_jump_max", 0.04)
    assert sorted(set(pp._fix.jump_max.tolist())) == pytest.approx([0.04, 0.3])
