"""Generate the golden vectors in protocol/vectors/ (``python -m protocol.make_vectors``).

Valid vectors are encoded with the real codec; their JSON twin is the decoded msgpack map.
Invalid vectors are hand-made byte strings with the error code a receiver must report.
``--check`` regenerates in memory and fails if the files on disk differ.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from pathlib import Path
from typing import Any

import msgpack

from . import codec
from . import messages as m
from .names import ARKIT_MAP, CHANNEL_NAMES, POINT_NAMES

VECTORS_DIR = Path(__file__).resolve().parent / "vectors"
T0 = 1_765_000_000_000_000  # a fixed capture time, µs since the epoch


def _hello() -> m.Hello:
    return m.Hello(
        server_version="0.1.0",
        session="0123456789abcdef",
        streams=[m.StreamInfo(id=0, source="synthetic 640x480@30", width=640, height=480, fps=30.0)],
        points=list(POINT_NAMES),
        channels=list(CHANNEL_NAMES),
        arkit=[(a, CHANNEL_NAMES.index(c), g) for a, c, g in ARKIT_MAP],
    )


def _points(n_valid: int) -> list[Any]:
    out: list[Any] = []
    for i, _ in enumerate(POINT_NAMES):
        if i < n_valid:
            out.append((200.25 + 10 * i, 180.5 + 7 * i, 0.875, i % 5 != 4))
        else:
            out.append(None)
    return out


def valid_messages() -> dict[str, m.Message]:
    channels: list[float | None] = [0.25, -0.125, 0.5, 0.375, 0.0625, 0.0625, 0.0625, -3.5, 0.125, -0.25, 1.125,
                                    0.0, 0.75, 0.5, -0.25]
    assert len(channels) == len(CHANNEL_NAMES)
    return {
        "hello": _hello(),
        "frame_tracking": m.Frame(seq=41, t_cap=T0, t_send=T0 + 2500, t=1.366, size=(640, 480),
                                  face=(220.0, 140.0, 200.0, 200.0), conf=0.9, points=_points(16),
                                  channels=channels),
        "frame_face_lost": m.Frame(seq=42, t_cap=T0 + 33333, t_send=T0 + 35000, t=1.4, state="face_lost",
                                   size=(640, 480), face=None, conf=0.0,
                                   points=[None] * len(POINT_NAMES), channels=[None] * len(CHANNEL_NAMES)),
        "frame_markers_32": m.Frame(seq=0xFFFFFFFF, t_cap=T0, t_send=T0 + 1000, t=7200.0, mode="markers",
                                    size=(1920, 1080), face=(800.5, 300.25, 420.0, 420.0), conf=0.75,
                                    points=_points(len(POINT_NAMES)), channels=channels,
                                    markers=[(i, 1000.0 + 13.5 * i, 500.0 + 2.25 * i) for i in range(32)]),
        "state_face_lost": m.StateMsg(stream=0, seq=42, t_send=T0 + 1_000_000, state="face_lost",
                                      source="camera:0", fps=29.97, track_ms=3.25, dropped=3, text="no face in view"),
        "state_closing": m.StateMsg(seq=100, t_send=T0 + 9_000_000, state="closing", text="server shutting down"),
        "subscribe": m.Subscribe(client="demo/1.0", streams=[0], preview=False),
        "subscribe_minimal": m.Subscribe(),
        "unsubscribe": m.Unsubscribe(),
        "control_calibrate": m.Control(id=7, op="calibrate_neutral", args={"frames": 15}),
        "control_set_option": m.Control(id=8, op="set_option", args={"name": "smoothing", "value": "one_euro"},
                                        token="secret"),
        "control_set_markers": m.Control(id=9, op="set_markers", args={"colors": [
            {"name": "blue", "lo": [100, 120, 60], "hi": [130, 255, 255], "role": "all"}]}),
        "control_record_start": m.Control(id=10, op="record_start", args={"name": "take-1"}),
        "control_sample_marker": m.Control(id=11, op="sample_marker",
                                           args={"x": 321.5, "y": 250.0, "name": "blue", "role": "all"}),
        "ack_sample_marker": m.Ack(id=11, op="sample_marker", result={"color": {
            "name": "blue", "lo": [104, 90, 40], "hi": [124, 255, 255], "role": "all"}, "seq": 42}),
        "ack_calibrate": m.Ack(id=7, op="calibrate_neutral", result={"frames": 15}),
        "error_version": m.Error(code="version_mismatch", message="peer speaks protocol 2.0, this side speaks 1.x",
                                 fatal=True),
        "error_unauthorized": m.Error(code="unauthorized", message="control requires a token", id=8),
        "preview": m.Preview(seq=3, t_cap=T0, width=4, height=2, jpeg=b"\xff\xd8\xff\xe0fake-jpeg\xff\xd9"),
        "preview_mask": m.Preview(seq=4, t_cap=T0 + 33333, width=4, height=2,
                                  jpeg=b"\xff\xd8\xff\xe0fake-jpeg\xff\xd9",
                                  mask=b"\x89PNG\r\n\x1a\nfake-png", mask_roi=(180, 90, 280, 300)),
    }


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def invalid_vectors() -> dict[str, tuple[bytes, str, int]]:
    """name -> (bytes, expected error code, max_size the receiver applies)."""
    good = codec.encode(m.Subscribe(client="x"))
    frame_map = codec.to_wire(valid_messages()["frame_tracking"])
    big = dict(frame_map)
    big["markers"] = [(i, 1.0, 2.0) for i in range(64)]
    big["points"] = [(1.0, 2.0, 0.5, True)] * 40
    big["pad"] = "x" * 200
    deep: Any = 1
    for _ in range(12):
        deep = [deep]
    nan_frame = dict(frame_map)
    nan_frame["face"] = [float("nan"), 0.0, 1.0, 1.0]
    return {
        "empty": (b"", "malformed", codec.MAX_DATAGRAM),
        "not_a_map": (_pack([1, 0, "frame"]), "malformed", codec.MAX_DATAGRAM),
        "reserved_byte": (b"\xc1", "malformed", codec.MAX_DATAGRAM),
        "truncated": (good[:-3], "malformed", codec.MAX_DATAGRAM),
        "trailing_bytes": (good + b"\x00", "malformed", codec.MAX_DATAGRAM),
        "ext_type": (_pack({"v": [1, 0], "type": "subscribe", "x": msgpack.ExtType(5, b"abc")}),
                     "malformed", codec.MAX_DATAGRAM),
        "bad_utf8": (b"\x82\xa1v\x92\x01\x00\xa4type\xa3\xff\xfe\xfd", "malformed", codec.MAX_DATAGRAM),
        "too_deep": (_pack({"v": [1, 0], "type": "subscribe", "x": deep}), "malformed", codec.MAX_DATAGRAM),
        "oversized_datagram": (_pack(big), "too_large", codec.MAX_DATAGRAM),
        "no_version": (_pack({"type": "subscribe"}), "bad_message", codec.MAX_DATAGRAM),
        "version_2": (_pack({"v": [2, 0], "type": "subscribe"}), "version_mismatch", codec.MAX_DATAGRAM),
        "version_0": (_pack({"v": [0, 9], "type": "hello"}), "version_mismatch", codec.MAX_DATAGRAM),
        "unknown_type": (_pack({"v": [1, 0], "type": "teleport"}), "unknown_type", codec.MAX_DATAGRAM),
        "frame_missing_seq": (_pack({k: v for k, v in frame_map.items() if k != "seq"}), "bad_message",
                              codec.MAX_DATAGRAM),
        "frame_nan_face": (_pack(nan_frame), "bad_message", codec.MAX_DATAGRAM),
        "control_unknown_op": (_pack({"v": [1, 0], "type": "control", "id": 1, "op": "self_destruct"}),
                               "unknown_op", codec.MAX_DATAGRAM),
        "seq_negative": (_pack({**frame_map, "seq": -1}), "bad_message", codec.MAX_DATAGRAM),
    }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, bytes):
        return {"$bin": obj.hex()}
    if isinstance(obj, float):
        return struct.unpack("<f", struct.pack("<f", obj))[0] if obj == obj else None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def build() -> dict[str, bytes]:
    """All vector files: relative name -> content."""
    files: dict[str, bytes] = {}
    manifest: dict[str, Any] = {"protocol": list(m.CURRENT_VERSION), "valid": [], "invalid": []}
    for name, msg in valid_messages().items():
        data = codec.encode(msg)
        decoded = msgpack.unpackb(data, raw=False)
        files[f"{name}.msgpack"] = data
        files[f"{name}.json"] = (json.dumps(_jsonable(decoded), indent=1, sort_keys=True) + "\n").encode()
        manifest["valid"].append({"name": name, "file": f"{name}.msgpack", "json": f"{name}.json",
                                  "type": msg.type, "bytes": len(data)})
    for name, (data, code, max_size) in invalid_vectors().items():
        files[f"invalid_{name}.msgpack"] = data
        manifest["invalid"].append({"name": name, "file": f"invalid_{name}.msgpack", "error": code,
                                    "max_size": max_size})
    files["manifest.json"] = (json.dumps(manifest, indent=1) + "\n").encode()
    return files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m protocol.make_vectors", description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="fail if the vectors on disk are out of date")
    ap.add_argument("--dir", type=Path, default=VECTORS_DIR)
    args = ap.parse_args(argv)
    files = build()
    if args.check:
        stale = [n for n, d in files.items() if not (args.dir / n).is_file() or (args.dir / n).read_bytes() != d]
        if stale:
            sys.stderr.write(f"out of date: {', '.join(sorted(stale))}\n")
            return 1
        return 0
    if args.dir == VECTORS_DIR and any(part in ("site-packages", "dist-packages") for part in VECTORS_DIR.parts):
        sys.stderr.write(f"error: {VECTORS_DIR} is an installed copy, not the source tree: run this from a "
                         "checkout of the repository, or give --dir\n")
        return 2
    args.dir.mkdir(parents=True, exist_ok=True)
    # stale vectors go, but only from a folder of vectors: a --dir given by mistake loses nothing
    if (args.dir / "hello.msgpack").is_file():
        for old in args.dir.glob("*"):
            if old.name not in files and old.is_file() and old.suffix in (".msgpack", ".json"):
                old.unlink()
    for name, data in files.items():
        (args.dir / name).write_bytes(data)
    sys.stderr.write(f"wrote {len(files)} files to {args.dir}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
