"""Face tracker on the synthetic actor's exact truth: still box at rest, bounded lag on fast moves,
cheap periodic check for a larger face, bridging of short Haar misses.  No wall-clock assertions:
cost is asserted through what runs (full-frame searches), speed is in bench/bench_tracking.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.sources.synthetic import SyntheticActor
from server.tracking.config import FaceConfig
from server.tracking.face import BoxStabilizer, FaceTracker, area_resize

import cv2

FPS = 30.0


@pytest.fixture(scope="module")
def actor() -> SyntheticActor:
    return SyntheticActor(640, 480, FPS, seed=2)


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def _centre(b) -> np.ndarray:
    return np.array([b[0] + b[2] / 2.0, b[1] + b[3] / 2.0])


def test_still_head_box_is_still(actor: SyntheticActor, haar_every: int = 1) -> None:
    ft = FaceTracker(FaceConfig(haar_every=haar_every))
    boxes = []
    for i in range(50):
        img, _ = actor.render_params({}, i)  # only the sensor noise changes
        obs = ft.update(_gray(img), i / FPS)
        assert obs is not None
        boxes.append(obs.box)
    # after the settling of the first frames (Haar moves the shift-carried box by half its
    # difference every few frames, so the box approaches its rest in sub-pixel steps)
    b = np.array(boxes[15:])
    w = b[0, 2]
    step = np.abs(np.diff(b, axis=0)).max(axis=1)
    assert float(step.max()) < 0.015 * w and float(np.mean(step == 0.0)) >= 0.6


def _lag_on_move(actor: SyntheticActor, speed_px_s: float, cfg: FaceConfig | None = None) -> tuple[float, float]:
    """(median, max) distance of the box centre behind the truth's box centre during a steady move,
    in face widths, after the truth offset at rest is removed."""
    ft = FaceTracker(cfg)
    offsets, lags = [], []
    for i in range(45):
        hx = 220.0 + (0.0 if i < 10 else speed_px_s * (i - 10) / FPS)
        img, truth = actor.render_params({"head_x": hx}, i)
        obs = ft.update(_gray(img), i / FPS)
        assert obs is not None
        d = _centre(obs.box)[0] - _centre(truth.face_box)[0]
        (offsets if i < 10 else lags).append(d / obs.box[2])
    rest = float(np.median(offsets[3:]))
    moving = np.abs(np.array(lags[5:]) - rest)
    return float(np.median(moving)), float(moving.max())


def test_fast_move_is_followed_with_bounded_lag(actor: SyntheticActor) -> None:
    # ~1.3 face widths per second: a brisk head turn
    med, worst = _lag_on_move(actor, 240.0)
    cfg = FaceConfig()
    assert worst < cfg.max_lag + cfg.deadband_pos + 0.03, (med, worst)
    assert med < 0.03


def test_stabilizer_lag_is_bounded_at_any_speed() -> None:
    s = BoxStabilizer(1.0, 8.0, 0.5, 0.01, 0.02, max_lag=0.05)
    for k in range(30):
        s.update((100.0, 100.0, 200.0, 200.0), k / 30)
    for k in range(30, 40):  # 30 px a frame (4.5 face widths per second)
        out = s.update((100.0 + 30.0 * (k - 29), 100.0, 200.0, 200.0), k / 30)
        assert 100.0 + 30.0 * (k - 29) - out[0] <= 200.0 * (0.05 + 0.01) + 1e-6


def test_periodic_check_is_not_a_full_frame_search(actor: SyntheticActor) -> None:
    ft = FaceTracker(FaceConfig(redetect_interval_s=0.5))
    for i in range(60):  # 2 s: four periodic checks
        img, _ = actor.render_params({}, i)
        assert ft.update(_gray(img), i / FPS) is not None
    assert ft.full_searches == 1  # only the acquisition


def test_larger_face_is_found_by_the_coarse_check(actor: SyntheticActor) -> None:
    small, _ = actor.render_params({"head_scale": 0.6, "head_x": 160.0}, 0)
    big, _ = actor.render_params({"head_scale": 1.0, "head_x": 460.0}, 0)
    ft = FaceTracker()
    obs = ft.update(_gray(small), 0.0)
    assert obs is not None
    w_small = obs.raw[2]
    larger = ft.detect_larger(_gray(big), obs.raw)
    assert larger and larger[0][2] > 1.3 * w_small


def test_short_haar_miss_is_bridged_by_appearance(actor: SyntheticActor) -> None:
    ft = FaceTracker()
    for i in range(10):
        img, _ = actor.render_params({"head_x": 300.0}, i)
        ft.update(_gray(img), i / FPS)
    img, truth = actor.render_params({"head_x": 330.0}, 10)
    g = _gray(img)
    # blank the Haar search: with a detector miss the template still finds the moved head
    # (the frame-to-frame shift is blanked too: this is the template's test)
    ft.detect_near = lambda *a, **k: None  # type: ignore[method-assign]
    ft._flow_step = lambda *a, **k: None  # type: ignore[method-assign]
    obs = ft.update(g, 10 / FPS)
    assert obs is not None and not obs.detected
    moved = _centre(obs.box)[0] - 300.0
    assert moved > 10.0  # followed the 30 px move (held boxes would stay put)
    # and a frame with no face at all is not matched (the hold then runs out)
    empty = np.full_like(g, 128)
    obs = ft.update(empty, 11 / FPS)
    assert obs is None or obs.box == pytest.approx(ft._stab.box)
    assert math.isfinite(moved)


def test_prediction_starts_from_the_bridged_box(actor: SyntheticActor) -> None:
    """While Haar misses, the next search window is centred on the appearance-tracked box moved
    on from *its* time, not on the last Haar box extrapolated over the whole miss (which overshot
    a fast move by several face widths' worth of velocity * time)."""
    ft = FaceTracker()
    speed = 10.0  # px per frame, steady
    hx = lambda i: 200.0 + speed * i  # noqa: E731
    for i in range(12):
        img, _ = actor.render_params({"head_x": hx(i)}, i)
        assert ft.update(_gray(img), i / FPS) is not None
    ft.detect_near = lambda *a, **k: None  # type: ignore[method-assign]
    ft._flow_step = lambda *a, **k: None  # type: ignore[method-assign]
    for i in range(12, 16):  # Haar misses; the template follows
        img, _ = actor.render_params({"head_x": hx(i)}, i)
        obs = ft.update(_gray(img), i / FPS)
        assert obs is not None and not obs.detected
    pred = ft._predicted(16 / FPS)
    _, truth = actor.render_params({"head_x": hx(16)}, 16)
    assert pred is not None
    err = abs(_centre(pred)[0] - _centre(truth.face_box)[0]) / pred[2]
    assert err < 0.06, err  # extrapolating from the last Haar box on top would add 4 * 10 px


def test_lost_face_is_found_again_at_its_size_without_a_whole_frame_search(actor: SyntheticActor) -> None:
    ft = FaceTracker()
    for i in range(5):
        img, _ = actor.render_params({}, i)
        assert ft.update(_gray(img), i / FPS) is not None
    g = _gray(img)
    blank = np.full_like(g, 120)
    k = 5
    while ft.update(blank, k / FPS) is not None:  # held, then lost
        k += 1
    assert k / FPS - 5 / FPS < 0.5
    calls = []
    ft.detect_full = lambda *a, **kw: calls.append(1) or []  # type: ignore[method-assign]
    img, truth = actor.render_params({"head_x": 400.0}, k + 1)  # back, somewhere else
    obs = ft.update(_gray(img), (k + 1) / FPS)
    assert obs is not None and obs.detected and obs.full_search
    assert calls == []  # found by the search at the lost face's own size
    assert abs(_centre(obs.box)[0] - _centre(truth.face_box)[0]) < 0.1 * obs.box[2]


def test_box_is_carried_by_the_shift_between_haar_frames(actor: SyntheticActor) -> None:
    """With Haar on every 4th frame only, in between (and over a Haar miss) the box moves with the
    face's measured shift, so a moving head is followed without Haar."""
    ft = FaceTracker(FaceConfig(haar_every=4))
    haar = []
    real = ft.detect_near

    def counting(*a, **k):  # type: ignore[no-untyped-def]
        haar.append(1)
        return real(*a, **k)

    ft.detect_near = counting  # type: ignore[method-assign]
    for i in range(24):
        img, _ = actor.render_params({}, i)
        assert ft.update(_gray(img), i / FPS) is not None
    assert 0 < len(haar) < 24 * 0.5  # most frames without a Haar search
    ft.detect_near = lambda *a, **k: None  # type: ignore[method-assign]
    x0 = _centre(ft._stab.box)[0]
    for k, i in enumerate(range(24, 28)):  # Haar misses from now on; the head moves 8 px a frame
        img, truth = actor.render_params({"head_x": 320.0 + 8.0 * (k + 1)}, i)
        obs = ft.update(_gray(img), i / FPS)
        assert obs is not None
    assert _centre(obs.box)[0] - x0 > 20.0  # followed most of the 32 px (held boxes stay put)
    assert not obs.detected


def test_still_head_box_is_still_with_haar_on_every_4th_frame(actor: SyntheticActor) -> None:
    test_still_head_box_is_still(actor, haar_every=4)


def test_area_resize_equals_opencv_inter_area() -> None:
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((480, 500)) * 255).astype(np.uint8), (0, 0), 1.5)
    for s in (0.0981, 0.137, 0.5, 0.61):
        for crop in (img, img[7:431, 13:460]):
            ref = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            out = area_resize(crop, s)
            assert out.shape == ref.shape and out.dtype == np.uint8
            diff = np.abs(out.astype(int) - ref)
            assert diff.max() <= 1 and float(np.mean(diff > 0)) < 0.001


def test_area_resize_reused_integral_buffer_gives_the_same_result_at_any_size() -> None:
    """The integral image is written into a per-thread buffer that grows: results equal a fresh
    computation whatever the order of sizes, and in another thread."""
    import threading

    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur((rng.random((500, 520)) * 255).astype(np.uint8), (0, 0), 1.5)
    sizes = [(350, 360), (460, 500), (320, 300), (480, 519), (400, 400)]
    ref = [area_resize(img[:h, :w].copy(), 36 / (w / 1.7)) for h, w in sizes]
    for (h, w), r in zip(sizes[::-1], ref[::-1]):
        assert np.array_equal(area_resize(img[:h, :w], 36 / (w / 1.7)), r)
    got: list[np.ndarray] = []
    th = threading.Thread(target=lambda: got.extend(area_resize(img[:h, :w], 36 / (w / 1.7)) for h, w in sizes))
    th.start()
    th.join()
    assert all(np.array_equal(a, b) for a, b in zip(got, ref))


def _stabilizer_numpy_reference(stab: BoxStabilizer, boxes, ts):  # type: ignore[no-untyped-def]
    """The stabiliser as it was written with numpy 3-vectors (the plain-float one must match it bit
    for bit: the box feeds every ROI)."""
    import math

    filt = out = None
    deriv = np.zeros(3)
    t_last = 0.0
    res = []
    for (x, y, w, h), t in zip(boxes, ts):
        meas = np.array([x + w / 2.0, y + h / 2.0, math.log(max(w, 1.0))])
        if filt is None:
            filt, out, t_last = meas.copy(), meas.copy(), t
        else:
            dt = t - t_last
            if dt <= 0:
                dt = 1.0 / 30.0
            t_last = t
            w_ref = math.exp(filt[2])
            raw_d = (meas - filt) / dt
            raw_d[:2] /= w_ref
            deriv += stab._alpha(1.0, dt) * (raw_d - deriv)
            speed = float(np.hypot(deriv[0], deriv[1]))
            a_pos = stab._alpha(stab.min_cutoff + stab.beta * speed, dt)
            a_scale = stab._alpha(stab.scale_cutoff + stab.beta * abs(deriv[2]), dt)
            filt[:2] += a_pos * (meas[:2] - filt[:2])
            filt[2] += a_scale * (meas[2] - filt[2])
            lag = meas[:2] - filt[:2]
            dist_lag = float(np.hypot(lag[0], lag[1]))
            bound = stab.max_lag * w_ref
            if dist_lag > bound:
                filt[:2] += lag * ((dist_lag - bound) / dist_lag)
            w_out = math.exp(out[2])
            d = filt[:2] - out[:2]
            dist = float(np.hypot(d[0], d[1]))
            band = stab.db_pos * w_out
            if dist > band:
                out[:2] += d * ((dist - band) / dist)
            ds = float(filt[2] - out[2])
            if abs(ds) > stab.db_scale:
                out[2] += ds - math.copysign(stab.db_scale, ds)
        cx, cy, lw = out
        ww = math.exp(lw)
        res.append((float(cx - ww / 2.0), float(cy - ww / 2.0), float(ww), float(ww)))
    return res


def test_box_stabilizer_matches_its_numpy_formulation_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    n = 400
    walk = np.cumsum(rng.normal(0, 3, (n, 2)), axis=0) + 200
    jumps = (np.arange(n) % 97 == 50)[:, None] * 40.0  # fast moves too
    xy = walk + np.cumsum(jumps * rng.choice([-1, 1], (n, 1)), axis=0)
    w = 150 + np.cumsum(rng.normal(0, 1.5, n))
    boxes = [(float(a), float(b), float(c), float(c)) for (a, b), c in zip(xy, w)]
    ts = [i / 30.0 for i in range(n)]
    ts[100] = ts[99]  # a repeated timestamp
    stab = BoxStabilizer(1.0, 8.0, 0.5, 0.01, 0.02, 0.03)
    got = [stab.update(b, t) for b, t in zip(boxes, ts)]
    assert got == _stabilizer_numpy_reference(stab, boxes, ts)


def test_a_face_that_left_the_search_windows_is_found_again_in_the_same_frame(actor: SyntheticActor) -> None:
    """Haar, the wide window and the appearance all miss after a jump: the lost face is searched for
    at its own size at once instead of holding the box where the face was."""
    ft = FaceTracker()
    for i in range(6):
        img, _ = actor.render_params({"head_x": 180.0}, i)
        assert ft.update(_gray(img), i / FPS) is not None
    img, truth = actor.render_params({"head_x": 470.0}, 6)
    obs = ft.update(_gray(img), 6 / FPS)
    assert obs is not None and obs.detected and obs.full_search
    assert abs(_centre(obs.raw)[0] - _centre(truth.face_box)[0]) < 0.1 * obs.raw[2]


def _clip_boxes(path, fps_default: float = 25.0):  # type: ignore[no-untyped-def]
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS) or fps_default
    ft = FaceTracker()
    boxes = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        obs = ft.update(_gray(frame), len(boxes) / fps)
        boxes.append(None if obs is None else obs.box)
    cap.release()
    return boxes


@pytest.mark.parametrize("clip", ["lp_d0", "lp_d3", "lp_d12", "lp_d18"])
def test_real_clip_face_is_kept_and_every_box_is_on_the_face(shared_data, clip: str) -> None:
    """The face tracker alone on the dev clips: the face is found on >= 0.989 of the reference's face
    frames (lp_d12: glasses and ~60 px/frame head moves, where Haar misses blurred frames) and every
    box holds the reference face's centre (eye inner corners and mouth corners): no box left where
    the face was, no false face."""
    import json

    ref = json.loads((shared_data / "reference" / f"{clip}.json").read_text())
    boxes = _clip_boxes(shared_data / "clips" / f"{clip}.mp4")
    face_frames = [f for f in ref["frames"] if f["face"] is not None and f["i"] < len(boxes)]
    assert len(face_frames) > 50
    found = off = 0
    for f in face_frames:
        box = boxes[f["i"]]
        if box is None:
            continue
        found += 1
        p = f["points"]
        cx, cy = np.mean([p[n] for n in ("eye_l_inner", "eye_r_inner", "mouth_l", "mouth_r")], axis=0)
        x, y, w, h = box
        off += not (x < cx < x + w and y < cy < y + h)
    assert found / len(face_frames) >= 0.989, (clip, found, len(face_frames))
    assert off == 0, (clip, off)


@pytest.mark.parametrize("frame", [79, 174])
def test_a_new_face_the_tracking_size_look_misses_is_confirmed_by_the_closer_look(shared_data, frame: int) -> None:
    """lp_d12 frames 79 and 174 (glasses, the head pitched and moving): the whole-range search finds
    the face, but the confirming window search at the tracking size (36 px) does not; the second
    look at 48 px does, so a fresh tracker has the face on its first frame, and the box holds the
    reference face's centre."""
    import json

    ref = json.loads((shared_data / "reference" / "lp_d12.json").read_text())
    cap = cv2.VideoCapture(str(shared_data / "clips" / "lp_d12.mp4"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
    ok, img = cap.read()
    cap.release()
    assert ok
    ft = FaceTracker()
    g = _gray(img)
    cands = ft.detect_full(g)
    assert cands and ft._confirm(g, cands[0]) is None  # the case this covers: the 36 px look misses
    obs = ft.update(g, 0.0)
    assert obs is not None
    f = next(f for f in ref["frames"] if f["i"] == frame)
    p = f["points"]
    cx, cy = np.mean([p[n] for n in ("eye_l_inner", "eye_r_inner", "mouth_l", "mouth_r")], axis=0)
    x, y, w, h = obs.box
    assert x < cx < x + w and y < cy < y + h


# -- the idle gate: an empty scene is not searched on every frame ------------------------------

def _empty(actor: SyntheticActor, i: int) -> np.ndarray:
    img, _ = actor.render_params({"head_x": 4000.0}, i)  # the actor has left the frame
    return _gray(img)


def test_empty_scene_is_searched_every_frame_for_a_second_then_rarely(actor: SyntheticActor) -> None:
    cfg = FaceConfig()
    ft = FaceTracker(cfg)
    n = 120  # 4 s
    for i in range(n):
        assert ft.update(_empty(actor, i), i / FPS) is None
    grace = int(cfg.idle_after_s * FPS) + 1            # frames 0..30: every one searched
    later = (n / FPS - cfg.idle_after_s) / cfg.idle_interval_s  # then one per idle_interval_s
    assert grace <= ft.full_searches <= grace + math.ceil(later) + 1, ft.full_searches
    assert ft.idle_skips == n - ft.full_searches
    assert ft.idle_skips >= 80


def test_face_entering_an_idle_scene_is_found_on_its_first_frame(actor: SyntheticActor) -> None:
    ft = FaceTracker()
    for i in range(60):
        ft.update(_empty(actor, i), i / FPS)
    skips = ft.idle_skips
    assert skips > 0  # the gate is on
    img, truth = actor.render_params({}, 60)
    obs = ft.update(_gray(img), 60 / FPS)  # the scene changed: searched at once
    assert obs is not None and ft.idle_skips == skips
    assert abs(_centre(obs.box)[0] - _centre(truth.face_box)[0]) < 0.1 * truth.face_box[2]


def test_idle_gate_waits_for_its_minimum_gap_even_when_the_scene_keeps_changing(actor: SyntheticActor) -> None:
    # a busy faceless scene (the light flickers every frame): searched at most every idle_min_gap_s
    cfg = FaceConfig(idle_min_gap_s=0.2)
    ft = FaceTracker(cfg)
    for i in range(90):
        img, _ = actor.render_params({"head_x": 4000.0, "light_gain": 0.7 if i % 2 else 1.3}, i)
        ft.update(_gray(img), i / FPS)
    grace = int(cfg.idle_after_s * FPS) + 1
    assert grace < ft.full_searches <= grace + math.ceil(2.0 / 0.2) + 1, ft.full_searches


def test_idle_gate_off_and_new_source_grace(actor: SyntheticActor) -> None:
    off = FaceTracker(FaceConfig(idle_interval_s=0.0))
    for i in range(60):
        off.update(_empty(actor, i), i / FPS)
    assert off.full_searches == 60 and off.idle_skips == 0
    ft = FaceTracker()
    for i in range(60):
        ft.update(_empty(actor, i), i / FPS)
    before = ft.full_searches
    ft.reset()  # a new source: a second of searching on every frame again
    for i in range(10):
        ft.update(_empty(actor, i), 100.0 + i / FPS)
    assert ft.full_searches == before + 10


def test_window_past_edge_repeats_the_border() -> None:
    from server.tracking.face import window_past_edge

    g = np.arange(50, dtype=np.uint8).reshape(5, 10)
    inside = window_past_edge(g, 2, 1, 6, 4)
    assert inside.base is g or np.shares_memory(inside, g)  # a view, no copy
    out = window_past_edge(g, 7, -2, 13, 3)
    assert out.shape == (5, 6)
    assert (out[2:, :3] == g[:3, 7:10]).all()
    assert (out[:2, :3] == g[0, 7:10]).all() and (out[2:, 3:] == g[:3, 9:10]).all()


def _lean_out(monkeypatch: pytest.MonkeyPatch | None) -> tuple[int, int, list[float]]:
    """The synthetic actor leans right until the face box is ~20 % past the frame's edge; faces
    found, faces found only past the edge, the visible (image-left) pupil's errors / IPD."""
    from server.tracking import face as face_mod
    from server.tracking.pipeline import Tracker

    if monkeypatch is not None:
        monkeypatch.setattr(face_mod, "EDGE_NEAR", -1e9)  # never near the edge: the old search
    actor = SyntheticActor(640, 480, 30.0, seed=0)
    tracker = Tracker()
    found, errs = 0, []
    for i in range(40):
        p = actor.script_params(i)
        p["head_x"] = 377.0 + 205.0 * min(1.0, i / 24.0)
        img, truth = actor.render_params(p, i)
        r = tracker.process(img, i / 30.0)
        found += r.face is not None
        if i >= 30 and r.face is not None and "pupil_r" in r.points:
            (tx, ty), (ux, uy) = truth.points["pupil_r"], truth.points["pupil_l"]
            ipd = math.hypot(tx - ux, ty - uy)
            errs.append(math.hypot(r.points["pupil_r"].x - tx, r.points["pupil_r"].y - ty) / ipd)
    return found, tracker.face.past_edge, errs


def test_a_face_partly_out_of_the_frame_stays_tracked(monkeypatch: pytest.MonkeyPatch) -> None:
    """A lean to the side puts the face's box past the frame's edge.  The cascade needs the whole
    face in its window; the window searches now look past the edge (the border repeated) when
    the face is not found inside it.  Before (twenty-fifth session) the face was lost for
    good once its box was about a tenth of its width past the edge."""
    found, past, errs = _lean_out(None)
    assert found == 40 and past > 0
    assert errs and max(errs) < 0.1, errs
    found_before, past_before, _ = _lean_out(monkeypatch)
    assert past_before == 0 and found_before < 35
