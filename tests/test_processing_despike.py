"""despike_mouth: a lip edge wrong for one frame is taken out; a steady change, head motion and
marker mode pass unchanged.  And TwoWaySmoother (offline track, --lookahead) applies it.

Hand-built raw results (``server.tracking.processing.testing.make_face``: exact geometry, no pixels).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from server.tracking.config import TrackerConfig
from server.tracking.offline import TwoWaySmoother
from server.tracking.processing.despike import MOUTH_POINTS, TOLERANCE_W, despike_brows, despike_mouth
from server.tracking.processing.testing import make_face
from server.tracking.result import PointObs

FPS = 30.0


def _moved(r, name: str, dx: float = 0.0, dy: float = 0.0):
    p = r.points[name]
    return replace(r, points={**r.points, name: PointObs(p.x + dx, p.y + dy, p.conf, p.valid)})


def _xy(r, name: str) -> tuple[float, float]:
    return r.points[name].x, r.points[name].y


def test_a_bottom_lip_wrong_for_one_frame_is_brought_back_to_its_neighbours() -> None:
    a, b, c = (make_face(t=i / FPS, mouth_open=0.3) for i in range(3))
    spiked = _moved(b, "mouth_bottom", dy=30.0)                  # the chin's edge: ~0.37 IPD below
    out = despike_mouth(a, spiked, c)
    tol = TOLERANCE_W * b.face[2]
    assert out.points["mouth_bottom"].y == pytest.approx(b.points["mouth_bottom"].y + tol)
    assert out.points["mouth_bottom"].x == pytest.approx(b.points["mouth_bottom"].x)
    for name in ("mouth_l", "mouth_r", "mouth_top"):               # the others were right: unchanged
        assert _xy(out, name) == pytest.approx(_xy(b, name))
    assert out.points["mouth_bottom"].conf == spiked.points["mouth_bottom"].conf
    assert spiked.points["mouth_bottom"].y == b.points["mouth_bottom"].y + 30.0   # the input is not changed


def test_a_steady_opening_and_a_small_peak_pass_unchanged() -> None:
    frames = [make_face(t=i / FPS, mouth_open=0.1 + 0.1 * i) for i in range(3)]
    out = despike_mouth(*frames)
    for name in MOUTH_POINTS:
        assert _xy(out, name) == pytest.approx(_xy(frames[1], name))
    # a peak that stands out of its neighbours by less than the tolerance is a real motion
    a, c = make_face(t=0.0, mouth_open=0.30), make_face(t=2 / FPS, mouth_open=0.30)
    peak = _moved(make_face(t=1 / FPS, mouth_open=0.30), "mouth_bottom", dy=0.9 * TOLERANCE_W * a.face[2])
    assert _xy(despike_mouth(a, peak, c), "mouth_bottom") == pytest.approx(_xy(peak, "mouth_bottom"))


def test_head_motion_is_not_delayed() -> None:
    # the whole face moves 40 px a frame: only the offsets from the corners' midpoint are filtered
    frames = [make_face(t=i / FPS, cx=200.0 + 40.0 * i, cy=240.0 + 25.0 * (i % 2), mouth_open=0.3)
              for i in range(3)]
    out = despike_mouth(*frames)
    for name in MOUTH_POINTS:
        assert _xy(out, name) == pytest.approx(_xy(frames[1], name))


def test_it_needs_both_neighbours_a_markerless_face_and_both_corners() -> None:
    a, b, c = (make_face(t=i / FPS, mouth_open=0.3) for i in range(3))
    spiked = _moved(b, "mouth_bottom", dy=30.0)
    assert despike_mouth(None, spiked, c) is spiked
    assert despike_mouth(a, spiked, None) is spiked
    assert despike_mouth(replace(a, mode="markers"), replace(spiked, mode="markers"), replace(c, mode="markers")) \
        .points["mouth_bottom"].y == spiked.points["mouth_bottom"].y    # marker centres do not jump between edges
    no_corner = make_face(t=0.0, mouth_open=0.3, drop=("mouth_l",))
    assert despike_mouth(no_corner, spiked, c) is spiked
    lost = replace(a, face=None)
    assert despike_mouth(lost, spiked, c) is spiked
    # a point missing in a neighbour keeps its own place, the others are still filtered
    no_bottom = make_face(t=0.0, mouth_open=0.3, drop=("mouth_bottom",))
    top_spiked = _moved(spiked, "mouth_top", dy=-30.0)
    out = despike_mouth(no_bottom, top_spiked, c)
    assert out.points["mouth_bottom"].y == spiked.points["mouth_bottom"].y
    assert out.points["mouth_top"].y == pytest.approx(b.points["mouth_top"].y - TOLERANCE_W * b.face[2])


def _run(raws, **processing):
    sm = TwoWaySmoother(TrackerConfig(processing=processing))
    out = []
    for i, r in enumerate(raws):
        out += sm.push(i, r)
    out += sm.flush()
    return [r for _, r in out]


def test_the_two_way_smoothing_despikes_the_mouth_before_it_smooths() -> None:
    truth = [make_face(t=i / FPS, mouth_open=0.3 + 0.1 * math.sin(2 * math.pi * i / FPS)) for i in range(120)]
    raws = list(truth)
    spikes = (20, 47, 81, 82 + 20)
    for k in spikes:                                                 # single-frame wrong lower-lip edges
        raws[k] = _moved(raws[k], "mouth_bottom", dy=30.0)
    on = np.array([r.points["mouth_bottom"].y for r in _run(raws)])
    off = np.array([r.points["mouth_bottom"].y for r in _run(raws, mouth_despike=False)])
    clean = np.array([r.points["mouth_bottom"].y for r in _run(truth)])
    for k in spikes:
        err_on, err_off = abs(on[k] - clean[k]), abs(off[k] - clean[k])
        assert err_off > 10.0                                        # smoothing alone keeps most of it
        assert err_on < 0.2 * err_off, (k, err_on, err_off)
    # away from the spikes, and on a clean input, the despike changes next to nothing
    calm = np.ones(len(raws), bool)
    for k in spikes:
        calm[max(0, k - 8):k + 9] = False
    assert np.max(np.abs(on[calm] - off[calm])) < 0.3
    clean_off = np.array([r.points["mouth_bottom"].y for r in _run(truth, mouth_despike=False)])
    assert np.max(np.abs(clean - clean_off)) < 0.3


def test_mouth_despike_is_a_live_option_and_smoothing_none_turns_it_off() -> None:
    raws = [make_face(t=i / FPS, mouth_open=0.3) for i in range(9)]
    raws[4] = _moved(raws[4], "mouth_bottom", dy=30.0)
    sm = TwoWaySmoother(TrackerConfig())
    sm._forward.set_option("mouth_despike", False)
    out = [r for i, raw in enumerate(raws) for _, r in sm.push(i, raw)] + [r for _, r in sm.flush()]
    sm2 = TwoWaySmoother(TrackerConfig())
    out2 = [r for i, raw in enumerate(raws) for _, r in sm2.push(i, raw)] + [r for _, r in sm2.flush()]
    assert out[4].points["mouth_bottom"].y > out2[4].points["mouth_bottom"].y + 5.0
    raw_out = _run(raws, smoothing="none")
    assert raw_out[4].points["mouth_bottom"].y == pytest.approx(raws[4].points["mouth_bottom"].y)


# -- the brows, from the pupils ---------------------------------------------------------------

def _raise(r, side: str = "l") -> float:
    """Brow mid height above the pupils' midpoint, px (image y down)."""
    m = 0.5 * (r.points["pupil_l"].y + r.points["pupil_r"].y)
    return m - r.points[f"brow_{side}_mid"].y


def test_a_brow_wrong_for_one_frame_is_brought_back_from_the_pupils() -> None:
    a, b, c = (make_face(t=i / FPS, brow_l=0.2) for i in range(3))
    spiked = _moved(b, "brow_l_mid", dy=25.0)                        # onto the eyelid crease
    out = despike_brows(a, spiked, c)
    tol = TOLERANCE_W * b.face[2]
    assert out.points["brow_l_mid"].y == pytest.approx(b.points["brow_l_mid"].y + tol)
    for name in ("brow_l_inner", "brow_l_outer", "brow_r_mid", "pupil_l", "mouth_bottom"):
        assert _xy(out, name) == pytest.approx(_xy(b, name))


def test_pupils_off_for_one_frame_leave_the_brow_raise_steady() -> None:
    a, b, c = (make_face(t=i / FPS, brow_l=0.2, brow_r=0.2) for i in range(3))
    low = _moved(_moved(b, "pupil_l", dy=12.0), "pupil_r", dy=12.0)   # both pupils 12 px low, still vouched
    raw_error = abs(_raise(low) - _raise(b))
    out = despike_brows(a, low, c)
    assert raw_error == pytest.approx(12.0)
    assert abs(_raise(out) - _raise(b)) <= TOLERANCE_W * b.face[2] + 1e-9
    assert _xy(out, "pupil_l") == _xy(low, "pupil_l")                # the pupils themselves are not moved


def test_the_brows_are_left_alone_without_vouched_pupils_in_all_three_frames() -> None:
    a, b, c = (make_face(t=i / FPS, brow_l=0.2) for i in range(3))
    spiked = _moved(b, "brow_l_mid", dy=25.0)
    p = a.points["pupil_r"]
    blink = replace(a, points={**a.points, "pupil_r": PointObs(p.x, p.y, p.conf, False)})
    assert despike_brows(blink, spiked, c) is spiked                 # a blink's pupils would drag the brows
    assert despike_brows(None, spiked, c) is spiked
    assert despike_brows(replace(a, mode="markers"), replace(spiked, mode="markers"),
                         replace(c, mode="markers")).points["brow_l_mid"].y == spiked.points["brow_l_mid"].y
    assert despike_brows(a, spiked, make_face(t=0.1, brow_l=0.2, drop=("pupil_l",))) is spiked


def test_the_two_way_smoothing_despikes_the_brows_and_brow_despike_turns_it_off() -> None:
    truth = [make_face(t=i / FPS, brow_l=0.15 + 0.1 * math.sin(2 * math.pi * i / FPS)) for i in range(90)]
    raws = list(truth)
    for k in (30, 61):
        raws[k] = _moved(raws[k], "brow_l_mid", dy=25.0)
    clean = np.array([r.points["brow_l_mid"].y for r in _run(truth)])
    on = np.array([r.points["brow_l_mid"].y for r in _run(raws)])
    off = np.array([r.points["brow_l_mid"].y for r in _run(raws, brow_despike=False)])
    for k in (30, 61):
        assert abs(off[k] - clean[k]) > 5.0
        assert abs(on[k] - clean[k]) < 0.2 * abs(off[k] - clean[k]), k


def test_a_non_finite_neighbour_spreads_nothing() -> None:
    a, b, c = (make_face(t=i / FPS, mouth_open=0.3, brow_l=0.2) for i in range(3))
    nan_corner = _moved(a, "mouth_l", dx=float("nan"))
    assert despike_mouth(nan_corner, b, c) is b                         # the anchor is not finite
    nan_bottom = _moved(a, "mouth_bottom", dy=float("nan"))
    out = despike_mouth(nan_bottom, _moved(b, "mouth_bottom", dy=30.0), c)
    assert math.isfinite(out.points["mouth_bottom"].y)                   # kept as it was
    nan_brow = _moved(c, "brow_l_mid", dy=float("inf"))
    out = despike_brows(a, b, nan_brow)
    assert all(math.isfinite(p.x) and math.isfinite(p.y) for p in out.points.values())
