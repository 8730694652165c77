"""C4D plugin core, QA findings: looping source time in the bake, ARKit values equal to the SDK's,
channel range checks, the "incompatible server" status, counting each dropped message once, control
requests that always end (timeout / connection lost / stopped), and the UDP "nothing listens" status."""

from __future__ import annotations

import socket
import threading

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fake_c4d.fake_server import T0, FakeUdpServer, frame_map, hello_map, pack, wait_for
from fake_c4d.paths import core_on_path

core_on_path()

from facerelay_c4d_core import bake, mapping as mp  # noqa: E402
from facerelay_c4d_core.frames import RANGE_SLACK, ArkitSpec, Schema  # noqa: E402
from facerelay_c4d_core.messages import Error, parse_message, parse_obj  # noqa: E402
from facerelay_c4d_core.msgpack_lite import DecodeError, packb  # noqa: E402
from facerelay_c4d_core.receiver import Receiver, ReceiverConfig  # noqa: E402
from facerelay_c4d_core.seqnum import SeqTracker  # noqa: E402
from facerelay_c4d_core.status import format_status  # noqa: E402
from protocol import names  # noqa: E402

try:  # the Python SDK, the reference for the ARKit values
    from facerelay.frame import Layout as SdkLayout
except ImportError:  # pragma: no cover - the SDK is installed in the dev venv
    SdkLayout = None

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def server():
    s = FakeUdpServer()
    yield s
    s.close()

ROW = mp.MappingRow("mouth_open", mp.Target("userdata", "u"))


def make_schema(channels=None) -> Schema:
    return Schema(parse_obj(hello_map(channels=channels)))


def make_frame(schema: Schema, seq: int, ch: dict, t_cap=None, t=None, state="tracking"):
    return schema.named(parse_obj(frame_map(seq, ch, t_cap=t_cap, names=schema.channels, t=t, state=state)))


# ------------------------------------------------------------------------ bake: source time loops


def test_bake_source_time_loop_continues_the_timeline():
    """120 recorded frames of a looping 2 s source (t wraps from 1.967 to 0): 120 keys, in recording order."""
    schema = make_schema()
    frames = [make_frame(schema, i, {"mouth_open": i / 119}, t_cap=T0 + i * 33_333, t=(i % 60) / 30)
              for i in range(120)]
    plan = bake.plan_bake(frames, [ROW], doc_fps=30, time_source="t")
    keys = plan.tracks[ROW.target]
    assert [f for f, _ in keys] == list(range(120))
    for f, v in keys:  # each key holds its own frame's value: nothing from the other pass interleaved
        assert v == pytest.approx(f / 119, abs=1e-6)
    assert plan.discontinuities == 1 and plan.frames_used == 120 and plan.last_frame == 119
    # match fps reads the rate over the joined timeline
    matched = bake.plan_bake(frames, [ROW], doc_fps=24, time_source="t", match_fps=True)
    assert matched.fps == 30 and matched.discontinuities == 1 and len(matched.tracks[ROW.target]) == 120


def test_bake_source_restarts_join_segments_one_interval_apart():
    schema = make_schema()
    # three runs of the source: t = 5.0.., then restart at 0, then at 0.5 (each 10 frames at 10 fps)
    starts = (5.0, 0.0, 0.5)
    frames = []
    for run, t_start in enumerate(starts):
        for i in range(10):
            n = run * 10 + i
            frames.append(make_frame(schema, n, {"mouth_open": 0.1 * run}, t_cap=T0 + n * 100_000,
                                     t=t_start + i / 10))
    plan = bake.plan_bake(frames, [ROW], doc_fps=10, start_frame=3, time_source="t")
    keys = plan.tracks[ROW.target]
    assert plan.discontinuities == 2
    assert [f for f, _ in keys] == list(range(3, 33))  # 30 frames, one frame interval between runs
    assert [round(v, 6) for _, v in keys] == [0.0] * 10 + [0.1] * 10 + [0.2] * 10


def test_bake_monotonic_source_time_has_no_discontinuity_and_capture_time_ignores_t():
    schema = make_schema()
    frames = [make_frame(schema, i, {"mouth_open": i / 30}, t_cap=T0 + i * 33_333, t=2.0 + i / 30)
              for i in range(31)]
    by_t = bake.plan_bake(frames, [ROW], doc_fps=30, time_source="t")
    assert by_t.discontinuities == 0 and [f for f, _ in by_t.tracks[ROW.target]] == list(range(31))
    # a repeated t (a held source frame) is no discontinuity either
    held = frames[:10] + [make_frame(schema, 10, {"mouth_open": 0.3}, t_cap=T0 + 10 * 33_333, t=frames[9].t)]
    assert bake.plan_bake(held, [ROW], doc_fps=30, time_source="t").discontinuities == 0
    # capture time: the same looping recording is placed by t_cap, which loops do not reset
    looped = [make_frame(schema, i, {"mouth_open": i / 59}, t_cap=T0 + i * 33_333, t=(i % 30) / 30) for i in range(60)]
    by_cap = bake.plan_bake(looped, [ROW], doc_fps=30)
    assert by_cap.discontinuities == 0 and len(by_cap.tracks[ROW.target]) == 60


# --------------------------------------------------------------------------------- ARKit values


def test_brow_inner_up_uses_the_server_gain_and_needs_both_brows():
    spec = ArkitSpec((("browInnerUp", "brow_l_raise", 0.4),))
    assert spec.values({"brow_l_raise": 0.6, "brow_r_raise": 0.2})["browInnerUp"] == pytest.approx(0.32)
    assert spec.values({"brow_l_raise": 0.6}) == {}
    assert spec.values({"brow_r_raise": 0.6}) == {}
    assert ArkitSpec((("browInnerUp", "brow_l_raise", 2.0),)).values(
        {"brow_l_raise": 0.6, "brow_r_raise": 0.2})["browInnerUp"] == 1.0  # clamp(gain * (l + r))


_CHANNEL_VALUE = st.one_of(st.none(), st.floats(-1.5, 1.5, allow_nan=False), st.sampled_from([0.0, -0.0, 1.0, -1.0]))


@pytest.mark.skipif(SdkLayout is None, reason="SDK not installed: pip install ./clients/python_sdk")
@settings(max_examples=300, deadline=None)
@given(values=st.fixed_dictionaries({n: _CHANNEL_VALUE for n in names.CHANNEL_NAMES}),
       gains=st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=len(names.ARKIT_MAP),
                      max_size=len(names.ARKIT_MAP)))
def test_arkit_values_equal_the_sdk_for_every_name(values, gains):
    """The plugin's ARKit values equal the Python SDK's ``Layout.arkit_values`` on the same hello and channels."""
    chans = list(names.CHANNEL_NAMES)
    arkit = [(a, chans.index(c), g) for (a, c, _), g in zip(names.ARKIT_MAP, gains)]
    hello = hello_map()
    hello["arkit"] = [list(r) for r in arkit]
    plugin = Schema(parse_obj(hello)).arkit.values({k: v for k, v in values.items() if v is not None})
    layout = SdkLayout(points=tuple(names.POINT_NAMES), channels=tuple(chans), arkit=tuple(arkit))
    sdk = layout.arkit_values(values)
    assert plugin == sdk  # exactly: same names present, same floats


def test_arkit_values_with_the_protocol_gains_equal_the_spec():
    schema = make_schema()
    ch = {"mouth_open": 0.7, "mouth_wide": -0.4, "brow_l_raise": 0.6, "brow_r_raise": 0.2, "gaze_x_l": 0.3,
          "gaze_x_r": -0.5, "eye_blink_l": 0.9, "eye_blink_r": 0.1, "mouth_smile_l": 0.5, "mouth_smile_r": -0.25}
    f = make_frame(schema, 1, ch)
    assert f.arkit() == pytest.approx(names.arkit_values(dict(f.channels)))
    assert f.arkit()["browInnerUp"] == pytest.approx(0.5 * (0.6 + 0.2))
    del ch["brow_r_raise"]
    assert "browInnerUp" not in make_frame(schema, 2, ch).arkit()


# ------------------------------------------------------------------------------ channel ranges


def test_channels_far_outside_their_range_reject_the_frame():
    schema = make_schema(list(names.CHANNEL_NAMES) + ["future_channel"])
    for name, value in (("mouth_open", 1e30), ("mouth_open", -0.5), ("head_roll", 120.0), ("head_scale", 0.1),
                        ("brow_l_raise", -1.5), ("future_channel", 1e30)):
        with pytest.raises(DecodeError) as info:
            make_frame(schema, 1, {name: value})
        assert info.value.code == "bad_message" and name in info.value.message
    # rounding just past an end is clamped into the range; values inside pass unchanged
    f = make_frame(schema, 2, {"mouth_open": 1.0 + RANGE_SLACK / 2, "head_roll": -90.5, "head_scale": 4.0,
                               "brow_r_raise": -0.75, "future_channel": 250.0})
    assert f.channels["mouth_open"] == 1.0 and f.channels["head_roll"] == -90.0 and f.channels["head_scale"] == 4.0
    assert f.channels["brow_r_raise"] == -0.75 and f.channels["future_channel"] == 250.0


def test_a_huge_channel_never_reaches_a_position_target(server):
    rx = Receiver(ReceiverConfig(port=server.port))
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        server.send(frame_map(1, {"mouth_open": 0.5}))
        assert wait_for(lambda: rx.status().last_seq == 1)
        server.send(frame_map(2, {"mouth_open": 1e30}))
        assert wait_for(lambda: rx.status().bad_messages == 1)
        server.send(frame_map(3, {"mouth_open": 0.25}))
        assert wait_for(lambda: rx.status().last_seq == 3)
        st_ = rx.status()
        assert (st_.bad_messages, st_.lost, st_.dropped) == (1, 0, 1)
        mapper = mp.Mapper(mp.parse_mapping("mouth_open -> pos.y:Jaw gain=2")[0])
        assert mapper.evaluate(rx.latest().frame) == {mp.Target("psr", "Jaw", "pos.y"): 0.5}
    finally:
        rx.stop()


def test_a_point_or_box_a_frame_size_off_the_frame_rejects_the_frame():
    """Points drive nulls: a 1e30 point would throw a null that far (QA follow-up to the channel
    ranges). Up to a frame's size off the frame passes (a held point, a face half out of view)."""
    for points, face in (({"pupil_l": (1e30, 200.0)}, None), ({"mouth_l": (300.0, -5000.0)}, None),
                         ({}, [220.0, 140.0, 1e9, 200.0])):
        m = frame_map(1, {"mouth_open": 0.5}, points=points)
        if face is not None:
            m["face"] = face
        with pytest.raises(DecodeError) as info:
            parse_obj(m)
        assert info.value.code == "bad_message" and ("points" in info.value.message or "face" in info.value.message)
    ok = parse_obj(frame_map(1, {"mouth_open": 0.5}, points={"pupil_l": (-600.0, 900.0)}))
    assert ok is not None


# ------------------------------------------------------------------ status and counting once


def test_tracker_excused_seq_is_no_gap():
    t = SeqTracker()
    assert t.accept(10)
    t.excuse(11)  # arrived, rejected
    assert t.accept(12) and t.lost == 0
    t.excuse(14)
    assert t.accept(16) and t.lost == 2  # 13 and 15 are really missing
    t.excuse(9)  # behind: nothing to excuse any more
    assert t.accept(17) and t.lost == 2
    t.excuse(18)
    assert t.accept(18) and t.lost == 2  # the excused seq itself arrived fine
    t.reset()
    t.excuse(100)
    assert t.accept(50) and t.accept(101) and t.lost == 2 + 49  # 51..99 lost, 100 excused


def test_stray_v2_datagram_and_bad_frames_are_counted_once_and_do_not_stick(server):
    rx = Receiver(ReceiverConfig(port=server.port))
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        server.send(frame_map(10, {"mouth_open": 0.1}))
        assert wait_for(lambda: rx.status().last_seq == 10)
        v2 = frame_map(11, {"mouth_open": 0.2})
        v2["v"] = [2, 0]
        server.send(v2)
        assert wait_for(lambda: rx.status().bad_messages == 1)
        assert rx.status().phase == "connected" and rx.incompatible is None
        server.send(frame_map(12, {"mouth_open": 0.3}))
        assert wait_for(lambda: rx.status().last_seq == 12)
        nan = frame_map(13, {"mouth_open": 0.4})
        nan["channels"][0] = float("nan")
        server.send(nan)
        assert wait_for(lambda: rx.status().bad_messages == 2)
        server.send(frame_map(14, {"mouth_open": 0.5}))
        assert wait_for(lambda: rx.status().last_seq == 14)
        server.send(frame_map(16, {"mouth_open": 0.5}))  # 15 really lost
        assert wait_for(lambda: rx.status().last_seq == 16)
        s = rx.status()
        assert (s.bad_messages, s.lost, s.duplicates, s.out_of_order) == (2, 1, 0, 0)
        assert s.dropped == 3 and "dropped 3" in format_status(s)
        assert format_status(s).startswith("connected (udp")
    finally:
        rx.stop()


def test_incompatible_hello_sets_the_status_and_a_compatible_hello_clears_it():
    server = FakeUdpServer(version=(2, 0))
    rx = Receiver(ReceiverConfig(port=server.port))
    rx.start()
    try:
        assert wait_for(lambda: rx.status().phase == "incompatible server")
        assert "2.0" in format_status(rx.status()) and rx.schema is None
        server.version = (1, 0)  # the server was upgraded: its next hello is compatible
        assert wait_for(lambda: rx.status().phase == "connected", timeout=10)
        assert rx.incompatible is None
        server.send(frame_map(1, {"mouth_open": 0.5}))
        assert wait_for(lambda: rx.latest().frame is not None and rx.latest().frame.seq == 1)
        assert rx.status().phase == "connected"
    finally:
        rx.stop()
        server.close()


def test_v2_error_version_mismatch_is_a_handshake_answer():
    err = packb({"v": [2, 0], "type": "error", "code": "version_mismatch", "message": "speak 2", "fatal": True})
    with pytest.raises(DecodeError) as info:
        parse_message(err)
    assert (info.value.message_type, info.value.error_code) == ("error", "version_mismatch")
    frame = frame_map(7, {"mouth_open": 0.1})
    frame["v"] = [2, 0]
    with pytest.raises(DecodeError) as info:
        parse_message(pack(frame))
    assert (info.value.message_type, info.value.stream, info.value.seq) == ("frame", 0, 7)


def test_waiting_status_when_nothing_listens_on_the_udp_port():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens there now: the kernel answers port unreachable
    rx = Receiver(ReceiverConfig(port=port))
    rx.start()
    try:
        want = "waiting for server (udp 127.0.0.1:%d): nothing listens on the server's UDP port" % port
        assert wait_for(lambda: format_status(rx.status()) == want, timeout=10), format_status(rx.status())
    finally:
        rx.stop()


# ------------------------------------------------------------------------------ control requests


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_control_times_out_without_a_running_receiver():
    clock = FakeClock()
    rx = Receiver(ReceiverConfig(port=9), clock=clock)
    rid = rx.request_control("get_status", timeout=2.0)
    assert rx.control_answer(rid) is None and rx.pending_controls == 1
    clock.now += 2.5
    answer = rx.control_answer(rid)
    assert isinstance(answer, Error) and answer.local and answer.code == "timeout" and answer.id == rid
    assert "get_status" in answer.message and "2 s" in answer.message
    assert rx.pending_controls == 0 and rx.control_answer(rid) is answer
    assert "get_status: no answer within 2 s" in format_status(rx.status())
    # the status alone expires overdue requests too (the tag only reads the status)
    rid2 = rx.request_control("calibrate_neutral")
    clock.now += rx.CONTROL_TIMEOUT + 0.1
    assert "calibrate_neutral: no answer" in format_status(rx.status()) and rx.control_answer(rid2).code == "timeout"
    with pytest.raises(ValueError):
        rx.request_control("get_status", timeout=0)


def test_udp_control_without_answer_ends_with_a_timeout():
    seen = []
    server = FakeUdpServer(on_control=lambda msg: seen.append(msg["id"]))  # never answers
    rx = Receiver(ReceiverConfig(port=server.port))
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        rid = rx.request_control("get_status", timeout=1.2)
        assert wait_for(lambda: rx.control_answer(rid) is not None, timeout=10)
        answer = rx.control_answer(rid)
        assert answer.code == "timeout" and answer.local
        assert len(seen) >= 2 and set(seen) == {rid}  # re-sent with the same id until then
        assert "get_status: no answer within 1.2 s" in format_status(rx.status())
    finally:
        rx.stop()
        server.close()


def test_pending_control_fails_when_the_receiver_stops(server):
    rx = Receiver(ReceiverConfig(port=server.port))
    rx.start()
    try:
        assert wait_for(lambda: rx.schema is not None)
        rid = rx.request_control("get_status", timeout=60.0)
        assert wait_for(lambda: bool(server.messages("control")))
    finally:
        assert rx.stop()
    answer = rx.control_answer(rid)
    assert answer.code == "stopped" and answer.local and rx.pending_controls == 0


def test_websocket_control_fails_visibly_when_the_connection_drops():
    from websockets.sync.server import serve

    controls = []
    lock = threading.Lock()

    def handler(conn):
        with lock:
            first = not controls
        conn.send(pack(hello_map(session="ws-ctl")))
        msgpack.unpackb(conn.recv(timeout=5))  # subscribe
        if not first:
            conn.recv(timeout=10)
            return
        controls.append(msgpack.unpackb(conn.recv(timeout=10)))  # the control request ...
        # ... and the connection closes before any answer

    with serve(handler, "127.0.0.1", 0) as srv:
        port = srv.socket.getsockname()[1]
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        rx = Receiver(ReceiverConfig(transport="ws", port=port))
        rx.start()
        try:
            assert wait_for(lambda: rx.schema is not None)
            rid = rx.request_control("get_status", timeout=30.0)
            assert wait_for(lambda: rx.control_answer(rid) is not None, timeout=10)
            answer = rx.control_answer(rid)
            assert answer.code == "connection_lost" and answer.local and "get_status" in answer.message
            assert controls and controls[0]["id"] == rid
            assert "connection lost" in rx.status().control
        finally:
            rx.stop()
            srv.shutdown()


def test_answer_after_timeout_is_ignored():
    clock = FakeClock()
    rx = Receiver(ReceiverConfig(port=9), clock=clock)
    rid = rx.request_control("get_status", timeout=1.0)
    clock.now += 1.5
    assert rx.control_answer(rid).code == "timeout"
    late = parse_obj({"v": [1, 1], "type": "ack", "id": rid, "op": "get_status", "result": {}})
    rx._on_answer(late)  # the server's late ack does not replace the timeout
    assert rx.control_answer(rid).code == "timeout"


# ------------------------------------------------------------------ a second QA pass (session 28)


def test_a_pending_udp_request_with_no_server_does_not_restart_the_session():
    """Set Neutral during an outage: the request's datagram was refused (ICMP from an earlier one),
    the send raised, and the session restarted over and over ("retrying ... UDP send failed")."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    rx = Receiver(ReceiverConfig(port=port))
    rx.start()
    try:
        rx.request_control("calibrate_neutral", timeout=4.0)
        want = "waiting for server (udp 127.0.0.1:%d): nothing listens on the server's UDP port" % port
        assert wait_for(lambda: format_status(rx.status()).startswith(want), timeout=10), format_status(rx.status())
        assert wait_for(lambda: rx.pending_controls == 0, timeout=10)   # it timed out, as it should
        assert rx.connections == 1 and rx.status().reconnects == 0
        assert "retrying" not in format_status(rx.status())
    finally:
        rx.stop()


def test_a_late_frame_and_server_skips_are_counted_once():
    t = SeqTracker()
    for s in (1, 2, 4, 3, 5):
        t.accept(s)
    assert (t.lost, t.out_of_order) == (0, 1)                # 3: late, one unused frame, counted once
    from facerelay_c4d_core.status import StatusInfo

    s = StatusInfo(phase="connected", last_seq=100, lost=40, server_dropped=37)
    assert s.dropped == 40                                   # the server's skips are gaps already
    assert "dropped 40 (37 skipped by the server)" in format_status(s)


def test_a_calibration_with_nan_or_infinity_never_reaches_the_rig():
    from facerelay_c4d_core.calibration import Calibration

    c = Calibration.from_text('{"neutral": {"mouth_open": NaN, "brow_l_raise": 0.1}, '
                              '"ranges": {"mouth_open": [0, Infinity], "mouth_wide": [-0.2, 0.8]}}')
    assert c.neutral == {"brow_l_raise": 0.1} and c.ranges == {"mouth_wide": (-0.2, 0.8)}
    schema = make_schema()
    frame = make_frame(schema, 1, {"mouth_open": 0.4, "brow_l_raise": 0.3})
    rows = [mp.MappingRow("mouth_open", mp.Target("psr", "", "pos.y")), mp.MappingRow("mouth_open", mp.Target("morph", "Jaw"), lo=0, hi=1)]
    values = mp.Mapper(rows, c).evaluate(frame)
    assert all(v == v and abs(v) < 1e6 for v in values.values())


def test_mapping_typos_are_named():
    with pytest.raises(ValueError, match="unknown option 'gian'"):
        mp.parse_row("mouth_open -> morph:Jaw gian=2")
    rows, errors = mp.parse_mapping("mouth_open -> morph:Jaw gian=2\nmouth_open -> morph:Jaw gain=2\n")
    assert len(rows) == 1 and errors == ["line 1: unknown option 'gian' (options: gain, offset, min, max, smooth)"]
    with pytest.raises(ValueError, match="below 1"):
        mp.parse_row("mouth_open -> morph:Jaw smooth=1")
    assert mp.parse_row("mouth_open -> userdata:Mouth Open  gain=2").target.name == "Mouth Open"
    # a source the server has no channel or ARKit name for is named, with the nearest one
    schema = make_schema()
    mapper = mp.Mapper([mp.MappingRow("mouht_open", mp.Target("morph", "Jaw")), ROW])
    mapper.evaluate(make_frame(schema, 1, {"mouth_open": 0.4}))
    assert mapper.unknown_sources == ["mouht_open (mouth_open?)"]
    mapper = mp.Mapper([ROW, mp.MappingRow("mouth_wide", mp.Target("morph", "W"))])
    mapper.evaluate(make_frame(schema, 2, {"mouth_open": 0.4}))   # mouth_wide: known, just not this frame
    assert mapper.unknown_sources == [] and mapper.missing_sources == ["mouth_wide"]


def test_the_recording_says_how_many_frames_it_lacks():
    from facerelay_c4d_core.store import RecordBuffer

    schema = make_schema()
    rec = RecordBuffer()
    rec.arm()
    for seq in (10, 11, 14, 15, 20, 0, 1):                   # 2 + 4 missing, then a server restart
        rec.add(make_frame(schema, seq, {"mouth_open": 0.1}))
    assert rec.stop() == 7 and rec.missing() == 6


def test_the_local_neutral_divides_the_head_scale():
    """The head's scale is a ratio (1 = the neutral's size): a neutral of 2.0 made 1.0 read as 0.0."""
    from facerelay_c4d_core.calibration import Calibration

    c = Calibration({"head_scale": 2.0, "mouth_open": 0.1})
    out = c.apply({"head_scale": 1.0, "mouth_open": 0.1})
    assert out["head_scale"] == pytest.approx(0.5) and out["mouth_open"] == pytest.approx(0.0)
    assert c.apply({"head_scale": 2.0})["head_scale"] == pytest.approx(1.0)
