"""C4D plugin core: the pure-Python msgpack decoder/encoder and message validation.

Checked against protocol/vectors (valid vectors decode to their JSON twin, invalid ones raise the
listed error code) and against the real ``msgpack`` package (test-only dependency).
"""

from __future__ import annotations

import json
import struct

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fake_c4d.paths import VECTORS, core_on_path

core_on_path()

from facerelay_c4d_core import messages as M  # noqa: E402
from facerelay_c4d_core.msgpack_lite import DecodeError, float32, packb, unpackb  # noqa: E402

MANIFEST = json.loads((VECTORS / "manifest.json").read_text())
VALID = MANIFEST["valid"]
INVALID = MANIFEST["invalid"]


def _from_json(obj):
    if isinstance(obj, dict):
        if set(obj) == {"$bin"}:
            return bytes.fromhex(obj["$bin"])
        return {k: _from_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_json(v) for v in obj]
    return obj


def _same(a, b) -> bool:
    """Equal with types: bool is not int, int is not float."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("vec", VALID, ids=[v["name"] for v in VALID])
def test_valid_vectors_decode_to_their_json_twin(vec):
    data = (VECTORS / vec["file"]).read_bytes()
    expected = _from_json(json.loads((VECTORS / vec["json"]).read_text()))
    got = unpackb(data, max_size=2 ** 20)
    assert _same(got, expected)
    msg = M.parse_message(data, max_size=2 ** 20)
    assert msg.type == vec["type"]


@pytest.mark.parametrize("vec", INVALID, ids=[v["name"] for v in INVALID])
def test_invalid_vectors_raise_the_listed_code(vec):
    data = (VECTORS / vec["file"]).read_bytes()
    with pytest.raises(DecodeError) as info:
        M.parse_message(data, max_size=vec["max_size"])
    assert info.value.code == vec["error"]
    if vec["error"] == "version_mismatch":
        assert isinstance(info.value, M.IncompatibleVersion)


def test_frame_vector_fields():
    f = M.parse_message((VECTORS / "frame_tracking.msgpack").read_bytes())
    assert isinstance(f, M.Frame)
    assert f.seq == 41 and f.size == (640, 480) and f.state == "tracking"
    assert f.channels[7] == -3.5 and f.points[16] is None and f.points[4][3] is False
    f32 = M.parse_message((VECTORS / "frame_markers_32.msgpack").read_bytes())
    assert f32.seq == 0xFFFFFFFF and len(f32.markers) == 32


@pytest.mark.parametrize("vec", VALID, ids=[v["name"] for v in VALID])
def test_every_truncation_is_a_decode_error(vec):
    data = (VECTORS / vec["file"]).read_bytes()
    for cut in range(len(data)):
        with pytest.raises(DecodeError):
            unpackb(data[:cut], max_size=2 ** 20)
    with pytest.raises(DecodeError) as info:
        unpackb(data + b"\xc0", max_size=2 ** 20)
    assert "trailing" in info.value.message


def test_depth_limit_and_container_lengths():
    ok = {"a": 1}
    for _ in range(7):
        ok = [ok]
    assert unpackb(msgpack.packb(ok)) == ok  # 8 levels: 7 arrays + the map
    with pytest.raises(DecodeError, match="deeper"):
        unpackb(msgpack.packb([ok]))
    # an array32 / map32 claiming far more entries than bytes left fails at once
    with pytest.raises(DecodeError, match="cannot fit"):
        unpackb(b"\xdd" + struct.pack(">I", 0xFFFFFFFF) + b"\x00" * 8)
    with pytest.raises(DecodeError, match="cannot fit"):
        unpackb(b"\xdf" + struct.pack(">I", 5) + b"\x00" * 8)
    with pytest.raises(DecodeError, match="truncated"):
        unpackb(b"\xdb" + struct.pack(">I", 100) + b"abc")
    with pytest.raises(DecodeError, match="map key"):
        unpackb(b"\x81\xca\x3f\xc0\x00\x00\x01")  # {1.5: 1}: float keys are not allowed
    with pytest.raises(DecodeError, match="too_large|exceeds"):
        unpackb(b"\xc0" * 1201)
    with pytest.raises(DecodeError):
        unpackb("not bytes")  # type: ignore[arg-type]


# ------------------------------------------------------------------------- random round trips

_leaf = (st.none() | st.booleans() | st.integers(-(2 ** 63), 2 ** 64 - 1)
         | st.floats(allow_nan=False) | st.text(max_size=40) | st.binary(max_size=300))


def _tree(max_leaves: int = 30):
    return st.recursive(
        _leaf,
        lambda kids: st.lists(kids, max_size=5)
        | st.dictionaries(st.text(max_size=10) | st.integers(-1000, 1000), kids, max_size=5),
        max_leaves=max_leaves,
    )


def _depth(obj) -> int:
    if isinstance(obj, dict):
        return 1 + max((_depth(v) for v in obj.values()), default=0)
    if isinstance(obj, list):
        return 1 + max((_depth(v) for v in obj), default=0)
    return 0


@settings(max_examples=300, deadline=None)
@given(_tree())
def test_round_trip_through_real_msgpack(obj):
    if _depth(obj) > 8:
        return
    data = msgpack.packb(obj, use_bin_type=True, strict_types=False)
    assert _same(unpackb(data, max_size=len(data)), msgpack.unpackb(data, raw=False, strict_map_key=False))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=False, width=32), max_size=20))
def test_float32_round_trip(values):
    data = msgpack.packb(values, use_single_float=True)
    assert unpackb(data) == [float32(v) for v in values]


@settings(max_examples=300, deadline=None)
@given(_tree(max_leaves=20))
def test_our_encoder_is_read_by_real_msgpack(obj):
    if _depth(obj) > 8:
        return
    data = packb(obj, double=True)
    assert _same(msgpack.unpackb(data, raw=False, strict_map_key=False), unpackb(data, max_size=len(data)))
    assert data == msgpack.packb(obj, use_bin_type=True)  # same smallest encodings, byte for byte


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200))
def test_garbage_only_ever_raises_decode_error(data):
    try:
        M.parse_message(data)
    except DecodeError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 504), st.integers(0, 255))
def test_mutated_frames_never_crash(pos, byte):
    data = bytearray((VECTORS / "frame_tracking.msgpack").read_bytes())
    data[pos % len(data)] = byte
    try:
        msg = M.parse_message(bytes(data))
    except DecodeError:
        return
    assert msg.type in ("frame", "hello", "state", "ack", "error", "subscribe", "unsubscribe", "control",
                        "preview")


# ----------------------------------------------------------------------- client messages


def test_client_messages_are_byte_identical_to_the_vectors():
    assert M.encode_subscribe("demo/1.0", [0]) == (VECTORS / "subscribe.msgpack").read_bytes()
    assert M.encode_subscribe() == (VECTORS / "subscribe_minimal.msgpack").read_bytes()
    assert M.encode_unsubscribe() == (VECTORS / "unsubscribe.msgpack").read_bytes()
    assert M.encode_control(7, "calibrate_neutral", {"frames": 15}) == \
        (VECTORS / "control_calibrate.msgpack").read_bytes()
    assert M.encode_control(10, "record_start", {"name": "take-1"}) == \
        (VECTORS / "control_record_start.msgpack").read_bytes()


def test_client_messages_validate_with_the_protocol_codec():
    from protocol import codec

    for data in (M.encode_subscribe("c4d-plugin/0.1", [0], token="t"), M.encode_unsubscribe(),
                 M.encode_control(5, "set_option", {"name": "smoothing", "value": "none"})):
        assert len(data) <= codec.MAX_DATAGRAM
        codec.decode(data)


def test_version_checks():
    hello = msgpack.unpackb((VECTORS / "hello.msgpack").read_bytes())
    hello["v"] = [1, 7]  # any minor of major 1 is accepted, unknown keys ignored
    hello["future_key"] = {"x": 1}
    msg = M.parse_message(msgpack.packb(hello, use_single_float=True))
    assert isinstance(msg, M.Hello) and msg.version == (1, 7)
    for bad in ([2, 0], [0, 9], [3, 1]):
        hello["v"] = bad
        with pytest.raises(M.IncompatibleVersion) as info:
            M.parse_message(msgpack.packb(hello, use_single_float=True))
        assert "%d.%d" % tuple(bad) in info.value.message
    hello["v"] = [1, 2, 3]  # a longer array: the extra trailing elements are ignored (PROTOCOL.md 1)
    assert M.parse_message(msgpack.packb(hello, use_single_float=True)).version == (1, 2)
    for bad in (None, [1], ["1", 0], [256, 0], [True, 0], [1, "x", 3][1:]):
        hello["v"] = bad
        with pytest.raises(DecodeError) as info:
            M.parse_message(msgpack.packb(hello, use_single_float=True))
        assert info.value.code == "bad_message"


def test_longer_arrays_are_accepted():
    frame = msgpack.unpackb((VECTORS / "frame_tracking.msgpack").read_bytes())
    frame["points"][0] = frame["points"][0] + [1.0, "extra"]
    frame["size"] = frame["size"] + [3]
    msg = M.parse_message(msgpack.packb(frame, use_single_float=True))
    assert msg.points[0][:2] == (200.25, 180.5) and msg.size == (640, 480)


def test_control_ops_match_the_protocol() -> None:
    """The plugin cannot import protocol/ (Cinema 4D ships no third-party packages), so its copy is checked here."""
    from protocol.messages import CONTROL_OPS

    assert tuple(M.CONTROL_OPS) == tuple(CONTROL_OPS)
