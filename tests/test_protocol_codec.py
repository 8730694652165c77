"""Protocol v1 codec: round trips, size bounds, strict validation, fuzzing."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import codec
from protocol import messages as m
from protocol.names import ARKIT_MAP, CHANNEL_NAMES, CHANNELS, POINT_NAMES, arkit_values


def full_frame(markers: int) -> m.Frame:
    """The largest frame v1.0 produces: every point known, every channel, ``markers`` markers."""
    return m.Frame(
        seq=0xFFFFFFFF, t_cap=0xFFFFFFFFFFFFFFF, t_send=0xFFFFFFFFFFFFFFF, t=86400.123,
        mode="markers", size=(7680, 4320), face=(1234.567, 2345.678, 3456.789, 3456.789), conf=0.123456,
        points=[(7000.123, 4000.456, 0.654321, False)] * len(POINT_NAMES),
        channels=[-123.456] * len(CHANNEL_NAMES),
        markers=[(i, 7000.123 + i, 4000.456 + i) for i in range(markers)],
    )


@pytest.mark.parametrize("markers", [0, 1, 16, 32])
def test_every_frame_fits_one_datagram(markers: int) -> None:
    data = codec.encode(full_frame(markers))
    assert len(data) <= codec.MAX_DATAGRAM, len(data)
    back = codec.decode(data, max_size=codec.MAX_DATAGRAM)
    assert isinstance(back, m.Frame)
    assert len(back.markers) == markers and back.seq == 0xFFFFFFFF


def test_hello_state_and_errors_fit_one_datagram() -> None:
    hello = m.Hello(
        server_version="0.1.0-very-long-version-string", session="f" * 32,
        streams=[m.StreamInfo(source="camera:/dev/v4l/by-id/usb-Some_Long_Webcam_Name-video-index0",
                              width=1920, height=1080, fps=60.0)],
        points=list(POINT_NAMES), channels=list(CHANNEL_NAMES),
        arkit=[(a, CHANNEL_NAMES.index(c), g) for a, c, g in ARKIT_MAP],
    )
    assert len(codec.encode(hello)) <= codec.MAX_DATAGRAM
    state = m.StateMsg(t_send=2**63, state="source_lost", source="s" * 512, text="t" * 512, dropped=2**63)
    assert len(codec.encode(state)) <= codec.MAX_DATAGRAM
    err = m.Error(code="bad_message", message="x" * 512, id=2**32 - 1, fatal=True)
    assert len(codec.encode(err)) <= codec.MAX_DATAGRAM


def test_round_trip_keeps_values_at_float32_precision() -> None:
    f = m.Frame(seq=5, t_cap=1_700_000_000_123_456, t_send=1_700_000_000_124_000, t=12.5, size=(640, 480),
                face=(10.5, 20.25, 100.0, 110.0), conf=0.5,
                points=[(100.1, 200.2, 0.9, True), None] + [None] * (len(POINT_NAMES) - 2),
                channels=[0.1] + [None] * (len(CHANNEL_NAMES) - 1))
    back = codec.decode(codec.encode(f), max_size=codec.MAX_DATAGRAM)
    assert isinstance(back, m.Frame)
    assert back.t_cap == f.t_cap  # timestamps are exact integers
    assert back.points[0] is not None and math.isclose(back.points[0][0], 100.1, rel_tol=1e-6)
    assert back.points[1] is None and back.channels[1] is None
    assert math.isclose(back.channels[0] or 0.0, 0.1, rel_tol=1e-6)


def test_unknown_fields_are_ignored_and_minor_versions_accepted() -> None:
    wire = codec.to_wire(m.Subscribe(client="x"))
    wire["v"] = [1, 7]
    wire["future_field"] = {"nested": [1, 2, 3]}
    msg = codec.decode(msgpack.packb(wire))
    assert isinstance(msg, m.Subscribe) and msg.client == "x" and msg.v == (1, 7)


def test_wrong_major_raises_version_error() -> None:
    wire = codec.to_wire(m.Subscribe())
    wire["v"] = [2, 0]
    with pytest.raises(codec.VersionError) as exc:
        codec.decode(msgpack.packb(wire))
    assert exc.value.code == "version_mismatch" and "2.0" in str(exc.value)


def test_oversized_message_rejected_before_parsing() -> None:
    data = msgpack.packb({"v": [1, 0], "type": "subscribe", "client": "x", "pad": "y" * 5000})
    with pytest.raises(codec.ProtocolError) as exc:
        codec.decode(data, max_size=codec.MAX_DATAGRAM)
    assert exc.value.code == "too_large"


def test_encode_refuses_messages_over_the_limit() -> None:
    big = m.Preview(seq=0, t_cap=0, width=1, height=1, jpeg=b"\0" * 5000)
    with pytest.raises(codec.ProtocolError) as exc:
        codec.encode(big, max_size=codec.MAX_DATAGRAM)
    assert exc.value.code == "too_large"


@pytest.mark.parametrize("value", [1e300, -1e300, 2 ** 64, object()])
def test_encode_reports_content_msgpack_cannot_carry(value) -> None:
    # beyond float32 (floats go out as float32), beyond 64 bits, or no msgpack type at all:
    # a ProtocolError like every other refusal, not msgpack's OverflowError / TypeError
    msg = m.Control(id=1, op="set_option", args={"name": "beta", "value": value})
    with pytest.raises(codec.ProtocolError) as exc:
        codec.encode(msg)
    assert exc.value.code == "bad_message" and "control cannot be encoded" in exc.value.message


def test_unknown_control_op_reports_its_request_id() -> None:
    data = msgpack.packb({"v": [1, 0], "type": "control", "id": 99, "op": "warp_drive"})
    with pytest.raises(codec.ProtocolError) as exc:
        codec.decode(data)
    assert exc.value.code == "unknown_op" and exc.value.request_id == 99


def test_every_rejected_control_reports_its_request_id() -> None:
    """A third-party client (QA): bad args or another major answered with id null, so a UDP client
    retrying until it gets the ack or error for its id (section 3.2) retried forever."""
    cases = [({"v": [1, 1], "type": "control", "id": 5, "op": "get_status", "args": None}, "bad_message"),
             ({"v": [1, 1], "type": "control", "id": 6, "op": 7}, "bad_message"),
             ({"v": [2, 0], "type": "control", "id": 108, "op": "get_status"}, "version_mismatch"),
             ({"v": "1.1", "type": "control", "id": 9, "op": "get_status"}, "bad_message")]
    for wire, code in cases:
        with pytest.raises(codec.ProtocolError) as exc:
            codec.decode(msgpack.packb(wire))
        assert exc.value.code == code and exc.value.request_id == wire["id"]
    # no readable id (absent, negative, not an int), or not a control: no id to report
    for wire in ({"v": [1, 1], "type": "control", "op": 7}, {"v": [1, 1], "type": "control", "id": -1, "op": 7},
                 {"v": [1, 1], "type": "control", "id": "5", "op": 7}, {"v": [1, 1], "type": "subscribe", "id": 5,
                                                                          "client": 7}):
        with pytest.raises(codec.ProtocolError) as exc:
            codec.decode(msgpack.packb(wire))
        assert exc.value.request_id is None


def test_a_longer_version_array_is_accepted() -> None:
    """Section 1: receivers accept longer arrays and ignore extra trailing elements; v is one."""
    wire = codec.to_wire(m.Subscribe(client="x"))
    wire["v"] = [1, 1, 7]
    msg = codec.decode(msgpack.packb(wire))
    assert isinstance(msg, m.Subscribe) and msg.v == (1, 1)
    wire["v"] = [2, 0, 1]
    with pytest.raises(codec.VersionError):
        codec.decode(msgpack.packb(wire))


def test_not_bytes_is_malformed() -> None:
    with pytest.raises(codec.ProtocolError) as exc:
        codec.decode("text message")  # type: ignore[arg-type]
    assert exc.value.code == "malformed"


def test_arkit_values_follow_the_documented_formula() -> None:
    ch = {c.name: c.neutral for c in CHANNELS}
    ch.update(mouth_open=0.6, mouth_wide=-0.4, brow_l_raise=0.8, brow_r_raise=-0.2, gaze_x_l=0.5, gaze_x_r=-0.3)
    a = arkit_values(ch)
    assert a["jawOpen"] == pytest.approx(0.6)
    assert a["mouthClose"] == 0.0
    assert a["mouthPucker"] == pytest.approx(0.4) and a["mouthStretchLeft"] == 0.0
    assert a["browInnerUp"] == pytest.approx(0.3)
    assert a["browOuterUpLeft"] == pytest.approx(0.8) and a["browDownRight"] == pytest.approx(0.2)
    assert a["eyeLookOutLeft"] == pytest.approx(0.5) and a["eyeLookOutRight"] == pytest.approx(0.3)
    assert all(0.0 <= v <= 1.0 for v in a.values())
    assert "jawOpen" not in arkit_values({"mouth_open": None})


# -- fuzzing: any bytes at all give a message or a ProtocolError, nothing else ------------------

VALID = [codec.encode(full_frame(8)), codec.encode(m.Subscribe(client="fuzz")),
         codec.encode(m.Control(id=3, op="set_option", args={"name": "beta", "value": 0.1})),
         codec.encode(m.StateMsg(t_send=1, state="tracking"))]


def _decode_or_protocol_error(data: bytes) -> None:
    try:
        msg = codec.decode(data, max_size=codec.MAX_DATAGRAM)
    except codec.ProtocolError as exc:
        assert exc.code in m.ErrorCode.__args__  # type: ignore[attr-defined]
    else:
        assert isinstance(msg, m.Message)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=1500))
def test_fuzz_random_bytes(data: bytes) -> None:
    _decode_or_protocol_error(data)


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(VALID), st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=8),
       st.integers(0, 2000))
def test_fuzz_mutated_valid_messages(base: bytes, flips: list[tuple[int, int]], cut: int) -> None:
    data = bytearray(base)
    for pos, value in flips:
        if data:
            data[pos % len(data)] = value
    _decode_or_protocol_error(bytes(data[: max(0, len(data) - cut % (len(data) + 1))]))


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=30,
)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(m.MESSAGE_TYPES)), st.dictionaries(st.text(max_size=10), json_like, max_size=8))
def test_fuzz_structured_maps(kind: str, fields: dict) -> None:
    fields.update(v=[1, 0], type=kind)
    _decode_or_protocol_error(msgpack.packb(fields, use_bin_type=True))


def test_longer_arrays_from_a_newer_minor_are_accepted() -> None:
    wire = codec.to_wire(full_frame(2))
    wire["v"] = [1, 3]
    wire["points"] = [list(p) + [42, "extra"] for p in wire["points"]]
    wire["face"] = list(wire["face"]) + [0.5]
    wire["size"] = list(wire["size"]) + [3]
    wire["markers"] = [list(mk) + [7] for mk in wire["markers"]]
    msg = codec.decode(msgpack.packb(wire, use_single_float=True), max_size=codec.MAX_DATAGRAM * 2)
    assert isinstance(msg, m.Frame)
    assert len(msg.points[0] or ()) == 4 and len(msg.face or ()) == 4 and msg.size == (7680, 4320)
    assert len(msg.markers[0]) == 3
