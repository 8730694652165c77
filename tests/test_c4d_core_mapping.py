"""C4D plugin core: frames with names, mapping maths, smoothing, calibration, defaults, bake plan."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fake_c4d.fake_server import T0, hello_map
from fake_c4d.paths import core_on_path

core_on_path()

from facerelay_c4d_core import bake, calibration as cal, mapping as mp  # noqa: E402
from facerelay_c4d_core.frames import Schema  # noqa: E402
from facerelay_c4d_core.messages import parse_obj  # noqa: E402
from protocol import names  # noqa: E402

NAMES = list(names.CHANNEL_NAMES)


def make_schema(channels=None) -> Schema:
    return Schema(parse_obj(hello_map(channels=channels)))


def make_frame(schema: Schema, seq: int, ch: dict, t_cap=None, state="tracking", points=None, t=None):
    from fake_c4d.fake_server import frame_map

    obj = frame_map(seq, ch, t_cap=t_cap, state=state, names=schema.channels, points=points, t=t)
    return schema.named(parse_obj(obj))


# ------------------------------------------------------------------------------ frames / ARKit


def test_names_come_from_hello_not_from_a_fixed_order():
    shuffled = list(reversed(NAMES)) + ["future_channel"]
    schema = make_schema(shuffled)
    values = {n: 0.01 * i for i, n in enumerate(NAMES)}
    values["head_scale"] = 1.5  # within its documented range 0.25..4
    values["future_channel"] = 0.5
    f = make_frame(schema, 1, values)
    for n in NAMES:
        assert f.channels[n] == pytest.approx(values[n], abs=1e-6)
    assert f.channels["future_channel"] == 0.5
    # ARKit rows follow the hello's channel indices
    f2 = make_frame(schema, 2, {"mouth_open": 0.5, "brow_l_raise": 0.4, "brow_r_raise": 0.2, "mouth_wide": -0.6})
    ak = f2.arkit()
    assert ak["jawOpen"] == pytest.approx(0.5)
    assert ak["mouthClose"] == 0.0
    assert ak["browInnerUp"] == pytest.approx(0.3)  # 0.5 * (l + r), PROTOCOL.md 5.3
    assert ak["mouthPucker"] == pytest.approx(0.6) and ak["mouthFunnel"] == pytest.approx(0.3)
    assert "eyeLookInLeft" not in ak  # gaze channels were nil


def test_arkit_matches_protocol_reference():
    schema = make_schema()
    ch = {"mouth_open": 0.7, "mouth_wide": 0.3, "brow_l_raise": -0.5, "brow_r_raise": 0.9, "gaze_x_l": 0.25,
          "gaze_x_r": -0.75}
    f = make_frame(schema, 1, ch)
    ref = names.arkit_values(dict(f.channels))
    assert f.arkit() == pytest.approx(ref)
    assert tuple(schema.arkit.names) == mp.ARKIT_V1 == names.ARKIT_NAMES


def test_channel_specs_match_protocol_names():
    assert cal.CHANNEL_SPECS == {c.name: (c.lo, c.hi, c.neutral) for c in names.CHANNELS}


# ----------------------------------------------------------------------------- mapping text


def test_parse_rows_and_round_trip():
    text = """
    # comment line
    jawOpen      -> morph:jawOpen
    mouth_open   -> userdata:Mouth Open  gain=2 max=1.5   # trailing comment
    head_roll    -> rot.b:Head  gain=-1 smooth=0.5
    brow_l_raise -> pos.y  gain=2 offset=10 min=-5
    bad line without arrow
    x -> teleport:y
    y -> morph:z smooth=1.5
    """
    rows, errors = mp.parse_mapping(text)
    assert [r.source for r in rows] == ["jawOpen", "mouth_open", "head_roll", "brow_l_raise"]
    assert rows[0].target == mp.Target("morph", "jawOpen") and (rows[0].lo, rows[0].hi) == (0.0, 1.0)
    assert rows[1].target == mp.Target("userdata", "Mouth Open") and rows[1].gain == 2 and rows[1].hi == 1.5
    assert rows[1].lo is None
    assert rows[2].target == mp.Target("psr", "Head", "rot.b") and rows[2].smooth == 0.5
    assert rows[3].target == mp.Target("psr", "", "pos.y") and rows[3].offset == 10 and rows[3].lo == -5
    assert len(errors) == 3
    assert errors[0].startswith("line 7:") and "SOURCE -> TARGET" in errors[0]
    assert "unknown target kind" in errors[1] and "smooth" in errors[2]
    again, errs = mp.parse_mapping(mp.format_mapping(rows))
    assert again == rows and not errs


def test_row_maths_gain_offset_clamp():
    row = mp.MappingRow("mouth_open", mp.Target("userdata", "u"), gain=2.0, offset=-0.5, lo=-0.25, hi=1.0)
    assert row.shape(0.5) == pytest.approx(0.5)
    assert row.shape(0.0) == -0.25  # -0.5 clamped
    assert row.shape(2.0) == 1.0  # 3.5 clamped
    morph = mp.parse_row("mouth_wide -> morph:wide gain=3")
    assert morph.shape(-1) == 0.0 and morph.shape(0.1) == pytest.approx(0.3) and morph.shape(1) == 1.0


def test_smoothing_steps_once_per_frame_and_holds_without_face():
    schema = make_schema()
    row = mp.MappingRow("mouth_open", mp.Target("userdata", "u"), smooth=0.5)
    m = mp.Mapper([row])
    t = row.target
    assert m.evaluate(make_frame(schema, 1, {"mouth_open": 0.0}))[t] == 0.0
    expected = 0.0
    for seq in range(2, 8):
        f = make_frame(schema, seq, {"mouth_open": 1.0})
        expected += 0.5 * (1.0 - expected)
        assert m.evaluate(f)[t] == pytest.approx(expected)
        assert m.evaluate(f)[t] == pytest.approx(expected)  # same frame again: no extra step
    assert expected == pytest.approx(1 - 0.5 ** 6)
    lost = make_frame(schema, 8, {}, state="face_lost")
    assert m.evaluate(lost)[t] == pytest.approx(expected)  # held


def test_mapper_uses_calibrated_channels_for_arkit_too():
    schema = make_schema()
    calib = cal.Calibration(neutral={"mouth_open": 0.2})
    rows = [mp.MappingRow("jawOpen", mp.Target("morph", "jawOpen"), lo=0.0, hi=1.0),
            mp.MappingRow("mouth_open", mp.Target("userdata", "raw"))]
    m = mp.Mapper(rows, calib)
    out = m.evaluate(make_frame(schema, 1, {"mouth_open": 0.5}))
    assert out[mp.Target("morph", "jawOpen")] == pytest.approx(0.3)
    assert out[mp.Target("userdata", "raw")] == pytest.approx(0.3)
    m2 = mp.Mapper([mp.MappingRow("nope", mp.Target("userdata", "x"))])
    m2.evaluate(make_frame(schema, 1, {"mouth_open": 0.5}))
    assert m2.missing_sources == ["nope"]


# ---------------------------------------------------------------------------- calibration


def test_neutral_and_range_calibration_maths():
    c = cal.Calibration()
    c.set_neutral({"mouth_open": 0.1, "brow_l_raise": 0.2, "head_scale": 1.2})
    c.set_ranges({"mouth_open": (0.05, 0.6), "brow_l_raise": (-0.3, 0.7), "head_x": (-0.5, 0.5)})
    assert "head_x" not in c.ranges  # head pose is not range-calibrated
    out = c.apply({"mouth_open": 0.6, "brow_l_raise": 0.7, "head_scale": 1.2})
    assert out["mouth_open"] == pytest.approx(1.0)  # the actor's widest reads the nominal max
    assert out["brow_l_raise"] == pytest.approx(1.0)
    assert out["head_scale"] == pytest.approx(1.0)  # neutral reads the nominal neutral
    assert c.apply({"brow_l_raise": -0.3})["brow_l_raise"] == pytest.approx(-1.0)
    assert c.apply({"brow_l_raise": 0.2})["brow_l_raise"] == pytest.approx(0.0)
    assert c.apply({"mouth_open": 0.35})["mouth_open"] == pytest.approx(0.5)
    # a range too small to trust is ignored (no huge gains)
    c2 = cal.Calibration(ranges={"mouth_wide": (-0.01, 0.01)})
    assert c2.scales("mouth_wide") == (1.0, 1.0)
    back = cal.Calibration.from_text(c.to_text())
    assert back.neutral == c.neutral and back.ranges == c.ranges
    assert cal.Calibration.from_text("{not json").is_empty()
    assert cal.Calibration.from_text("").is_empty() and cal.Calibration().to_text() == ""


# ------------------------------------------------------------------------------- defaults


def test_default_rows_from_arkit_morph_names():
    # (eyeBlinkLeft is a v1.1 ARKit name: a rig's blink morph now maps with no setup; eyeSquintLeft
    # is not produced and stays unmapped)
    morphs = ["jawOpen", "Face.browInnerUp", "FR_mouth_open", "eyeblinkleft", "eyeSquintLeft", "mouthpucker", "Base"]
    rows = mp.default_rows(morphs, ["Mouth Open", "Unrelated"])
    got = {(r.source, r.target.kind, r.target.name) for r in rows}
    assert got == {("jawOpen", "morph", "jawOpen"), ("browInnerUp", "morph", "Face.browInnerUp"),
                   ("mouth_open", "morph", "FR_mouth_open"), ("mouthPucker", "morph", "mouthpucker"),
                   ("eyeBlinkLeft", "morph", "eyeblinkleft"), ("mouth_open", "userdata", "Mouth Open")}
    assert all(r.lo == 0.0 and r.hi == 1.0 for r in rows if r.target.kind == "morph")


def test_points_drive_nulls():
    schema = make_schema()
    f = make_frame(schema, 1, {}, points={"pupil_l": (420.0, 200.0), "mouth_top": (320.0, 340.0)})
    pc = mp.PointsConfig(enabled=True, scale=0.5)
    out = pc.targets(f)
    assert out[mp.Target("psr", "FR_pupil_l", "pos.x")] == pytest.approx(50.0)
    assert out[mp.Target("psr", "FR_pupil_l", "pos.y")] == pytest.approx(20.0)
    assert out[mp.Target("psr", "FR_mouth_top", "pos.y")] == pytest.approx(-50.0)
    mirrored = mp.PointsConfig(enabled=True, scale=0.5, mirror=True).targets(f)
    assert mirrored[mp.Target("psr", "FR_pupil_l", "pos.x")] == pytest.approx(-50.0)
    assert mp.PointsConfig().targets(f) == {}


# ------------------------------------------------------------------------------ bake plan


def _ramp_recording(schema, n=61, fps=30.0, jitter_us=0):
    frames = []
    for i in range(n):
        t_cap = T0 + int(round(i * 1e6 / fps)) + (jitter_us if i % 2 else 0)
        frames.append(make_frame(schema, 100 + i, {"mouth_open": i / (n - 1)}, t_cap=t_cap))
    return frames


def test_bake_plan_keys_at_document_frames_from_capture_times():
    schema = make_schema()
    frames = _ramp_recording(schema)  # 2 s at 30 fps, mouth_open ramps 0 -> 1
    rows = [mp.MappingRow("mouth_open", mp.Target("userdata", "u"))]
    plan = bake.plan_bake(frames, rows, doc_fps=24, start_frame=10)
    keys = plan.tracks[mp.Target("userdata", "u")]
    assert plan.fps == 24 and plan.set_document_fps is None
    assert [k[0] for k in keys] == list(range(10, 10 + 49))  # frames 0..48 = 0..2 s at 24 fps
    for frame, v in keys:
        t = (frame - 10) / 24.0
        assert v == pytest.approx(t / 2.0, abs=1e-5)  # ramp value at that document time
    assert plan.first_frame == 10 and plan.last_frame == 58 and plan.frames_used == 61


def test_bake_plan_match_fps_and_skips_untracked_frames():
    schema = make_schema()
    frames = _ramp_recording(schema, n=31, fps=30.0, jitter_us=900)
    frames[5] = make_frame(schema, 105, {}, t_cap=frames[5].t_cap, state="face_lost")
    rows = [mp.MappingRow("jawOpen", mp.Target("morph", "jawOpen"), lo=0.0, hi=1.0)]
    plan = bake.plan_bake(frames, rows, doc_fps=25, match_fps=True)
    assert plan.fps == 30 and plan.set_document_fps == 30
    keys = plan.tracks[mp.Target("morph", "jawOpen")]
    assert len(keys) == 31 and keys[0] == (0, 0.0)
    assert plan.frames_used == 30
    # the face-lost frame holds the value before it, as live playback does (it was interpolated
    # from its neighbours: motion that was never seen live)
    assert keys[5][1] == pytest.approx(4 / 30, abs=0.01) and keys[6][1] == pytest.approx(6 / 30, abs=0.01)
    assert plan.held_gaps == 1


def test_bake_holds_across_a_face_loss_and_an_outage_and_keeps_the_last_frame():
    """QA: a 2 s face loss between mouth_open 0 and 1 baked as a ramp through 0.5 where live showed 0
    throughout; a recording whose last capture time came 1.5 ms early lost its final key."""
    schema = make_schema()
    frames = []
    for i in range(121):
        lost = 30 <= i < 90
        value = 0.0 if i < 30 else 1.0
        t_cap = 1_000_000 + int(i * 1e6 / 30) - (1500 if i == 120 else 0)
        frames.append(make_frame(schema, i, {} if lost else {"mouth_open": value}, t_cap=t_cap,
                                 state="face_lost" if lost else "tracking"))
    rows = [mp.MappingRow("mouth_open", mp.Target("userdata", "u"))]
    plan = bake.plan_bake(frames, rows, doc_fps=30)
    keys = dict(plan.tracks[mp.Target("userdata", "u")])
    assert max(keys) == 120 and keys[120] == pytest.approx(1.0)   # the final pose is there
    assert all(keys[k] == pytest.approx(0.0) for k in range(0, 89))   # held through the loss
    assert keys[90] == pytest.approx(1.0) and plan.held_gaps == 1
    # an outage: no frames at all for 10 s (capture time), then frames again
    gap = frames[:30] + [make_frame(schema, 300 + i, {"mouth_open": 1.0}, t_cap=11_000_000 + int(i * 1e6 / 30))
                         for i in range(30)]
    keys = dict(bake.plan_bake(gap, rows, doc_fps=30).tracks[mp.Target("userdata", "u")])
    assert keys[200] == pytest.approx(0.0) and keys[299] == pytest.approx(0.0) and keys[300] == pytest.approx(1.0)


def test_bake_plan_source_time_and_empty():
    schema = make_schema()
    frames = [make_frame(schema, i, {"mouth_open": 0.5}, t_cap=T0 + 5, t=10.0 + i / 10.0) for i in range(11)]
    plan = bake.plan_bake(frames, [mp.MappingRow("mouth_open", mp.Target("userdata", "u"))], doc_fps=10,
                          time_source="t")
    assert [k[0] for k in plan.tracks[mp.Target("userdata", "u")]] == list(range(11))
    empty = bake.plan_bake([], [], doc_fps=30)
    assert empty.tracks == {} and empty.key_count == 0
    with pytest.raises(ValueError):
        bake.plan_bake(frames, [], doc_fps=0)


def test_key_reduction():
    line = [(i, 0.5 * i) for i in range(100)]
    assert bake.reduce_keys(line, 1e-6) == [line[0], line[-1]]
    flat = [(i, 1.0) for i in range(5000)]
    assert len(bake.reduce_keys(flat, 0.01)) == 2
    assert bake.reduce_keys(line, 0.0) == line


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=3, max_size=80), st.floats(0.001, 2.0))
def test_reduced_keys_reproduce_all_keys_within_tolerance(values, tol):
    keys = [(i, v) for i, v in enumerate(values)]
    kept = bake.reduce_keys(keys, tol)
    assert kept[0] == keys[0] and kept[-1] == keys[-1]
    for f, v in keys:  # linear interpolation between the kept keys
        j = max(i for i, k in enumerate(kept) if k[0] <= f)
        if kept[j][0] == f:
            assert kept[j][1] == v
            continue
        (f0, v0), (f1, v1) = kept[j], kept[j + 1]
        assert abs(v0 + (v1 - v0) * (f - f0) / (f1 - f0) - v) <= tol + 1e-9


def test_bake_with_reduction_and_points():
    schema = make_schema()
    frames = [make_frame(schema, i, {"mouth_open": 0.25}, t_cap=T0 + i * 33_333,
                         points={"pupil_l": (320.0 + i, 240.0)}) for i in range(30)]
    plan = bake.plan_bake(frames, [mp.MappingRow("mouth_open", mp.Target("userdata", "u"))], doc_fps=30,
                          points=mp.PointsConfig(enabled=True, scale=1.0), tolerance=1e-3)
    assert plan.tracks[mp.Target("userdata", "u")] == [(0, 0.25), (29, 0.25)]  # frames 0..29 at 30 fps
    xs = plan.tracks[mp.Target("psr", "FR_pupil_l", "pos.x")]
    assert len(xs) == 2 and xs[0][1] == pytest.approx(0.0) and plan.keys_before_reduction > plan.key_count
    assert xs[-1][0] == 29 and math.isclose(xs[-1][1], 29.0, rel_tol=1e-3)  # 1 px per frame
