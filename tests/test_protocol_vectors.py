"""Golden vectors, PROTOCOL.md and the code agree."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path
from typing import Any

import msgpack
import pytest

from protocol import codec, make_vectors
from protocol import messages as m
from protocol.names import ARKIT_NAMES, CHANNELS, POINT_NAMES, STATES

PROTOCOL_DIR = Path(make_vectors.__file__).resolve().parent
SPEC = (PROTOCOL_DIR / "PROTOCOL.md").read_text()
MANIFEST = json.loads((PROTOCOL_DIR / "vectors" / "manifest.json").read_text())


def _from_json(obj: Any) -> Any:
    if isinstance(obj, dict) and set(obj) == {"$bin"}:
        return bytes.fromhex(obj["$bin"])
    if isinstance(obj, dict):
        return {k: _from_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_json(v) for v in obj]
    return obj


def _f32(obj: Any) -> Any:
    if isinstance(obj, float):
        return struct.unpack("<f", struct.pack("<f", obj))[0]
    if isinstance(obj, dict):
        return {k: _f32(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_f32(v) for v in obj]
    return obj


def test_vectors_on_disk_are_up_to_date() -> None:
    assert make_vectors.main(["--check"]) == 0, "run: python -m protocol.make_vectors"


def test_every_message_type_has_a_valid_vector() -> None:
    assert {v["type"] for v in MANIFEST["valid"]} == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("vec", MANIFEST["valid"], ids=lambda v: v["name"])
def test_valid_vector_decodes_to_its_json_twin(vec: dict) -> None:
    data = (PROTOCOL_DIR / "vectors" / vec["file"]).read_bytes()
    twin = _from_json(json.loads((PROTOCOL_DIR / "vectors" / vec["json"]).read_text()))
    assert msgpack.unpackb(data, raw=False) == twin
    msg = codec.decode(data, max_size=codec.MAX_SERVER_MESSAGE)
    assert msg.type == vec["type"]
    # re-encoding the decoded model gives the same bytes (the codec is canonical)
    assert codec.encode(msg) == data
    # and the model's wire form equals the twin at float32 precision
    assert _f32(json.loads(json.dumps(codec.to_wire(msg), default=lambda b: {"$bin": b.hex()}))) == _f32(
        json.loads((PROTOCOL_DIR / "vectors" / vec["json"]).read_text()))


@pytest.mark.parametrize("vec", MANIFEST["invalid"], ids=lambda v: v["name"])
def test_invalid_vector_raises_its_code(vec: dict) -> None:
    data = (PROTOCOL_DIR / "vectors" / vec["file"]).read_bytes()
    with pytest.raises(codec.ProtocolError) as exc:
        codec.decode(data, max_size=vec["max_size"])
    assert exc.value.code == vec["error"]


def test_frame_vectors_fit_a_datagram() -> None:
    for vec in MANIFEST["valid"]:
        if vec["type"] != "preview":
            assert vec["bytes"] <= codec.MAX_DATAGRAM, vec["name"]


# -- PROTOCOL.md documents what the code does ---------------------------------------------------

def _section(kind: str) -> str:
    match = re.search(rf"^### 4\.\d+ `{kind}`.*?(?=^### |^## )", SPEC, re.S | re.M)
    assert match, f"PROTOCOL.md has no section for message type {kind!r}"
    return match.group(0)


@pytest.mark.parametrize("kind", sorted(m.MESSAGE_TYPES))
def test_spec_documents_every_field(kind: str) -> None:
    model = m.MESSAGE_TYPES[kind]
    text = _section(kind) if kind != "unsubscribe" else _section("subscribe")
    for name in model.model_fields:
        if name in ("v", "type"):
            continue
        assert f"`{name}`" in text, f"PROTOCOL.md section for {kind!r} lacks field {name!r}"


def test_spec_lists_points_channels_states_and_arkit_names() -> None:
    for name in POINT_NAMES:
        assert f"`{name}`" in SPEC, name
    for ch in CHANNELS:
        row = re.search(rf"^\| `{ch.name}`[^|]*\| ([^|]+) \| ([^|]+) \| ([^|]+) \|", SPEC, re.M)
        assert row, f"PROTOCOL.md has no channel row for {ch.name}"
        rng, neutral, unit = (g.strip() for g in row.groups())
        assert rng == f"{ch.lo:g}..{ch.hi:g}" and float(neutral) == ch.neutral, ch.name
        assert unit.startswith(ch.unit[:3]), (ch.name, unit)
    for state in STATES:
        assert f"`{state}`" in SPEC, state
    for name in ARKIT_NAMES:
        assert f"`{name}`" in SPEC, name
    for op in m.CONTROL_OPS:
        assert f"`{op}`" in SPEC, op
    for code in m.ErrorCode.__args__:  # type: ignore[attr-defined]
        assert f"`{code}`" in SPEC, code


def test_spec_states_the_limits_the_code_enforces() -> None:
    assert f"{codec.MAX_DATAGRAM} bytes" in SPEC
    assert f"{codec.MAX_CLIENT_MESSAGE // 1024} KiB" in SPEC
    assert f"nesting depth of maps/arrays | {codec.MAX_DEPTH}" in SPEC


def test_make_vectors_into_another_folder_deletes_nothing_of_its_own(tmp_path: Path) -> None:
    """A mistaken --dir used to have every file in it that was not a vector deleted."""
    keep = [tmp_path / "notes.txt", tmp_path / "data.json", tmp_path / "x.msgpack"]
    for p in keep:
        p.write_text("mine")
    assert make_vectors.main(["--dir", str(tmp_path)]) == 0
    assert all(p.read_text() == "mine" for p in keep)
    assert (tmp_path / "hello.msgpack").is_file()
    # a folder of vectors: its stale vectors are cleaned, as before
    (tmp_path / "gone_vector.msgpack").write_bytes(b"\x80")
    assert make_vectors.main(["--dir", str(tmp_path)]) == 0
    assert not (tmp_path / "gone_vector.msgpack").exists() and (tmp_path / "notes.txt").exists()
