"""The Python SDK against the golden vectors in protocol/vectors/ (manifest.json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

facerelay = pytest.importorskip("facerelay", reason="SDK not installed: pip install ./clients/python_sdk")
from facerelay import ClientConnection, VersionMismatch  # noqa: E402
from facerelay._wire import SERVER_TYPES, decode_server  # noqa: E402
from facerelay.connection import Fatal, FrameReceived, HelloReceived  # noqa: E402
from facerelay.protocol import codec  # noqa: E402

VECTORS = Path(__file__).resolve().parent.parent / "protocol" / "vectors"
MANIFEST = json.loads((VECTORS / "manifest.json").read_text())
VALID = MANIFEST["valid"]
INVALID = MANIFEST["invalid"]


def _plain(obj: Any) -> Any:
    """A decoded message as JSON-comparable data (tuples -> lists, bytes -> {"$bin": hex})."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, bytes):
        return {"$bin": obj.hex()}
    return obj


def _read(name: str) -> bytes:
    return (VECTORS / name).read_bytes()


def test_manifest_is_complete() -> None:
    assert MANIFEST["protocol"] == list(facerelay.PROTOCOL_VERSION)
    assert {v["type"] for v in VALID} >= SERVER_TYPES
    for v in VALID + INVALID:
        assert (VECTORS / v["file"]).is_file(), v["file"]


@pytest.mark.parametrize("vec", VALID, ids=[v["name"] for v in VALID])
def test_valid_vector_decodes_to_its_json_twin(vec: dict[str, Any]) -> None:
    data = _read(vec["file"])
    assert len(data) == vec["bytes"]
    expected = json.loads((VECTORS / vec["json"]).read_text())
    # the packaged copy of the shared codec (facerelay.protocol) decodes every vector
    msg = codec.decode(data, max_size=codec.MAX_SERVER_MESSAGE)
    assert msg.type == vec["type"]
    assert _plain(codec.to_wire(msg)) == expected
    if vec["type"] in SERVER_TYPES:
        # the SDK's receive path (with forward-compatible trimming) gives the same message
        sdk = decode_server(data, codec.MAX_SERVER_MESSAGE)
        assert _plain(codec.to_wire(sdk)) == expected
    else:  # a server never sends client messages; the SDK rejects them
        with pytest.raises(codec.ProtocolError) as exc:
            decode_server(data, codec.MAX_SERVER_MESSAGE)
        assert exc.value.code == "unknown_type"


@pytest.mark.parametrize("vec", INVALID, ids=[v["name"] for v in INVALID])
def test_invalid_vector_raises_expected_code(vec: dict[str, Any]) -> None:
    data = _read(vec["file"])
    with pytest.raises(codec.ProtocolError) as exc:
        codec.decode(data, max_size=vec["max_size"])
    assert exc.value.code == vec["error"]
    expected_sdk = "unknown_type" if vec["error"] == "unknown_op" else vec["error"]  # control is client->server
    with pytest.raises(codec.ProtocolError) as exc2:
        decode_server(data, vec["max_size"])
    assert exc2.value.code == expected_sdk


@pytest.mark.parametrize("vec", INVALID, ids=[v["name"] for v in INVALID])
def test_connection_drops_invalid_vectors_without_crashing(vec: dict[str, Any]) -> None:
    conn = ClientConnection("udp")
    conn.connection_made(now=0.0)
    conn.receive(_read("hello.msgpack"), now=0.0)
    events = conn.receive(_read(vec["file"]), now=0.1)
    if vec["error"] == "version_mismatch":
        assert len(events) == 1 and isinstance(events[0], Fatal)
        assert isinstance(events[0].error, VersionMismatch)
        assert "protocol" in str(events[0].error)
    else:
        assert events == []
        assert conn.stats.malformed == 1


def _frame_vectors() -> list[dict[str, Any]]:
    return [v for v in VALID if v["type"] == "frame"]


@pytest.mark.parametrize("vec", _frame_vectors(), ids=[v["name"] for v in _frame_vectors()])
def test_frame_vectors_become_typed_frames(vec: dict[str, Any]) -> None:
    hello = json.loads((VECTORS / "hello.json").read_text())
    expected = json.loads((VECTORS / vec["json"]).read_text())
    conn = ClientConnection("ws")
    conn.connection_made(now=0.0)
    (ev,) = conn.receive(_read("hello.msgpack"), now=0.0)
    assert isinstance(ev, HelloReceived) and ev.layout.session == hello["session"]
    (fev,) = conn.receive(_read(vec["file"]), now=0.1, received=expected["t_cap"] * 1e-6 + 0.004)
    assert isinstance(fev, FrameReceived)
    frame = fev.frame
    assert frame.seq == expected["seq"]
    assert frame.t_cap_us == expected["t_cap"]
    assert frame.t_cap == pytest.approx(expected["t_cap"] * 1e-6)
    assert frame.latency == pytest.approx(0.004, abs=1e-5)
    assert frame.state == expected["state"] and frame.mode == expected["mode"]
    assert frame.face == (None if expected["face"] is None else tuple(expected["face"]))
    assert list(frame.points) == hello["points"]
    for name, wire in zip(hello["points"], expected["points"]):
        p = frame.points[name]
        assert (p is None) == (wire is None)
        if p is not None:
            assert [p.x, p.y, p.conf, p.valid] == wire
    for name, value in zip(hello["channels"], expected["channels"]):
        assert frame.channels[name] == value
        assert getattr(frame.channels, name) == value
    assert [list(m) for m in frame.markers] == expected["markers"]
    # ARKit values per PROTOCOL.md 5.3 from hello.arkit
    ch = dict(zip(hello["channels"], expected["channels"]))
    for name, index, gain in hello["arkit"]:
        if name == "browInnerUp":
            if ch["brow_l_raise"] is None:
                assert name not in frame.arkit
                continue
            want = min(1.0, max(0.0, 0.5 * (ch["brow_l_raise"] + ch["brow_r_raise"])))
        else:
            value = expected["channels"][index]
            if value is None:
                assert name not in frame.arkit
                continue
            want = min(1.0, max(0.0, gain * value))
        assert frame.arkit[name] == pytest.approx(want)
