"""Take file format: write/read round trip, truncation, corruption, naming."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest

from protocol.codec import MAX_SERVER_MESSAGE, decode, encode
from protocol.messages import Frame, StateMsg
from protocol.names import CHANNEL_NAMES, POINT_NAMES
from server.takes import TakeError, TakeHeader, TakeReader, TakeWriter, write_take_from_results
from server.takes.demo import actor_results
from server.takes.format import MAGIC, SUFFIX, encode_prelude
from server.takes.writer import safe_take_name
from server.tracking.result import Marker, PointObs, TrackResult


def make_frames(n: int, *, t0: float = 0.0, dt: float = 1 / 30) -> list[Frame]:
    """Frames of varied content (tracking, face lost, held points, markers) as a receiver decodes
    them (wire floats are float32)."""
    out = []
    for i in range(n):
        t = t0 + i * dt
        lost = i % 7 == 3
        points = [None if lost or (j + i) % 11 == 0 else (10.0 + j + i * 0.25, 20.5 + j * 2 - i * 0.125,
                                                            0.5 + 0.01 * j, j % 3 != 0)
                  for j in range(len(POINT_NAMES))]
        channels = [None if lost or (j == 2 and i % 5 == 0) else math.sin(i * 0.1 + j) * 0.5
                    for j in range(len(CHANNEL_NAMES))]
        out.append(Frame(seq=i, t_cap=1_700_000_000_000_000 + int(t * 1e6), t_send=1_700_000_000_000_100 + int(t * 1e6),
                         t=t, state="face_lost" if lost else "tracking", size=(640, 480),
                         face=None if lost else (100.0 + i, 80.0, 200.0, 240.0), conf=0.0 if lost else 0.875,
                         points=points, channels=channels,
                         markers=[] if i % 4 else [(0, 12.5, 13.25), (1, 40.0, 41.5)]))
    return [decode(encode(f), max_size=MAX_SERVER_MESSAGE) for f in out]  # type: ignore[misc]


def write_take(path: Path, frames: list[Frame], *, states: bool = False, end: bool = True) -> list[bytes]:
    w = TakeWriter.create_at(path, TakeHeader(source="test", width=640, height=480, fps=30.0, start_us=1))
    data = []
    for i, f in enumerate(frames):
        b = encode(f)
        data.append(b)
        w.write_frame(b)
        if states and i == 1:
            w.write_state(encode(StateMsg(t_send=5, state="face_lost", text="gone")))
    if end:
        w.close()
    else:
        w.flush()
        w.abort()
    return data


def test_round_trip_exact_bytes_and_models(tmp_path: Path) -> None:
    frames = make_frames(40)
    data = write_take(tmp_path / "a.frtake", frames, states=True)
    with TakeReader(tmp_path / "a.frtake") as r:
        assert r.header.source == "test" and r.header.points == list(POINT_NAMES)
        recs = [rec for rec in r.records() if rec.kind == 1]
        assert [rec.payload for rec in recs] == data
        back = list(r.frames())
        assert back == frames
        assert r.complete and not r.truncated
        assert r.end is not None and r.end["frames"] == 40 and r.end["states"] == 1
        msgs = list(r.messages())
        assert isinstance(msgs[2], StateMsg) and msgs[2].text == "gone"
        st = r.scan()
        assert st.frames == 40 and st.states == 1
        assert st.duration == pytest.approx(39 / 30, abs=1e-5)
        assert st.state_counts == {"tracking": 34, "face_lost": 6}


def test_truncated_take_reads_whole_records(tmp_path: Path) -> None:
    frames = make_frames(12)
    full = tmp_path / "full.frtake"
    write_take(full, frames, end=False)
    raw = full.read_bytes()
    with TakeReader(full) as r:
        offsets = [rec.offset for rec in r.records()] + [len(raw)]
    # cut inside each of the last three records (head, payload, crc) and exactly at a boundary
    for k, cut_in in ((11, 2), (10, 30), (9, -1)):
        cut = offsets[k] + cut_in if cut_in >= 0 else offsets[k + 1] - 1
        p = tmp_path / f"cut{k}.frtake"
        p.write_bytes(raw[:cut])
        with TakeReader(p) as r:
            got = list(r.frames())
            assert got == frames[:k]
            assert r.truncated and not r.complete
            assert r.valid_size == offsets[k]
    p = tmp_path / "boundary.frtake"
    p.write_bytes(raw[: offsets[8]])
    with TakeReader(p) as r:
        assert list(r.frames()) == frames[:8]
        assert not r.truncated and not r.complete  # whole records, but no clean stop


def test_zero_filled_tail_counts_as_truncation(tmp_path: Path) -> None:
    p = tmp_path / "z.frtake"
    write_take(p, make_frames(5), end=False)
    with open(p, "ab") as f:
        f.write(b"\0" * 300)
    with TakeReader(p) as r:
        assert len(list(r.frames())) == 5 and r.truncated


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty file"),
        (b"hello world, not a take at all", "bad magic"),
        (MAGIC + b"\x02\x00", "truncated inside the take header"),
        (MAGIC + b"\x07\x00\x10\x00\x00\x00", "format version 7"),
    ],
)
def test_bad_headers_give_clear_errors(tmp_path: Path, content: bytes, message: str) -> None:
    p = tmp_path / "bad.frtake"
    p.write_bytes(content)
    with pytest.raises(TakeError, match=message):
        TakeReader(p)


def test_header_checksum_and_protocol_major(tmp_path: Path) -> None:
    good = encode_prelude(TakeHeader())
    p = tmp_path / "h.frtake"
    p.write_bytes(good[:20] + bytes([good[20] ^ 0xFF]) + good[21:])
    with pytest.raises(TakeError, match="corrupt take header"):
        TakeReader(p)
    p.write_bytes(encode_prelude(TakeHeader(protocol=(2, 0))))
    with pytest.raises(TakeError, match="protocol 2.0"):
        TakeReader(p)


def test_garbage_records_give_clear_errors(tmp_path: Path) -> None:
    p = tmp_path / "g.frtake"
    write_take(p, make_frames(6), end=False)
    raw = bytearray(p.read_bytes())
    with TakeReader(p) as r:
        offsets = [rec.offset for rec in r.records()]
    # flip a payload byte of record 3: checksum mismatch, reported with the record and offset
    bad = bytearray(raw)
    bad[offsets[3] + 20] ^= 0x55
    p.write_bytes(bad)
    with TakeReader(p) as r, pytest.raises(TakeError, match=rf"record #3 at byte {offsets[3]}: checksum"):
        list(r.frames())
    # garbage appended after whole records (not all zeros): corrupt, not a silent truncation
    p.write_bytes(bytes(raw) + b"\xff\xff\xff\x7f\x09garbage" * 10)
    with TakeReader(p) as r, pytest.raises(TakeError, match="corrupt record #6"):
        list(r.frames())


def test_skip_corrupt_plays_past_damaged_spots(tmp_path: Path) -> None:
    """What a replay uses: the reader resyncs on the next intact record and notes each span."""
    p = tmp_path / "d.frtake"
    frames = make_frames(40)
    write_take(p, frames)
    raw = bytearray(p.read_bytes())
    with TakeReader(p) as r:
        offsets = [rec.offset for rec in r.records()]
    raw[offsets[5] + 20] ^= 0x55                           # a flipped payload byte
    span = offsets[23] + 7 - (offsets[20] + 2)
    raw[offsets[20] + 2: offsets[23] + 7] = random.Random(3).randbytes(span)  # records 20-23 overwritten
    p.write_bytes(bytes(raw[:offsets[30]]) + b"\x01junk\x02\x03" + bytes(raw[offsets[30]:]))  # garbage inserted
    with TakeReader(p) as r:
        got = [f.seq for f in r.frames(skip_corrupt=True)]
        assert r.complete and r.resumed and len(r.damaged) == 3
        assert [d[0] for d in r.damaged] == [offsets[5], offsets[20], offsets[30]]
    want = [f.seq for i, f in enumerate(frames) if i != 5 and not 20 <= i <= 23]
    assert got == want
    with TakeReader(p) as r, pytest.raises(TakeError, match="record #5"):  # strict by default
        list(r.frames())


def test_record_that_is_not_a_frame(tmp_path: Path) -> None:
    p = tmp_path / "nf.frtake"
    w = TakeWriter.create_at(p, TakeHeader())
    w.write_frame(b"\x93\x01\x02\x03")  # a msgpack array, not a protocol map
    w.close()
    with TakeReader(p) as r, pytest.raises(TakeError, match="record #0 at byte .*expected a frame message"):
        list(r.frames())
    w = TakeWriter.create_at(p, TakeHeader(), overwrite=True)
    w.write_frame(b"\xc1")  # not msgpack at all
    w.write_frame(encode(Frame(seq=0, t_cap=1, t_send=1, size=(4, 4))).replace(b"seq", b"sex"))
    w.close()
    with TakeReader(p) as r, pytest.raises(TakeError, match="record #0 .*not a valid protocol message .malformed"):
        list(r.frames())
    with TakeReader(p) as r:
        recs = list(r.records())
        with pytest.raises(TakeError, match="record #1 .*not a valid protocol message .seq: Field required"):
            r._decode(recs[1])
    w = TakeWriter.create_at(p, TakeHeader(), overwrite=True)
    w.write_frame(encode(StateMsg(t_send=1, state="tracking")))
    w.close()
    with TakeReader(p) as r, pytest.raises(TakeError, match="expected a frame message"):
        list(r.frames())


def test_missing_and_directory(tmp_path: Path) -> None:
    with pytest.raises(TakeError, match="no such take"):
        TakeReader(tmp_path / "nope.frtake")
    with pytest.raises(TakeError, match="directory"):
        TakeReader(tmp_path)


def test_unique_names_never_overwrite(tmp_path: Path) -> None:
    paths = [TakeWriter.create(tmp_path, "scene 1/take", TakeHeader()).path for _ in range(3)]
    assert [p.name for p in paths] == ["scene_1_take" + SUFFIX, "scene_1_take-2" + SUFFIX, "scene_1_take-3" + SUFFIX]
    with pytest.raises(TakeError, match="already exists"):
        TakeWriter.create_at(paths[0], TakeHeader())
    assert safe_take_name("../../etc/passwd") == "etc_passwd"
    assert safe_take_name(None).startswith("take-")
    assert safe_take_name("x" + SUFFIX) == "x"


def test_write_take_from_results_hand_made(tmp_path: Path) -> None:
    results = [
        TrackResult(t=0.0, width=320, height=240, face=(10.0, 20.0, 100.0, 120.0), state="tracking",
                    points={"pupil_l": PointObs(60.5, 50.25, 0.9), "mouth_l": PointObs(40.0, 90.0, 2.0, False),
                            "pupil_r": PointObs(float("nan"), 1.0)},
                    channels={"mouth_open": 0.25, "head_roll": float("inf"), "nonsense": 3.0}),
        TrackResult(t=0.04, width=320, height=240, state="face_lost"),
        TrackResult(t=0.08, width=320, height=240, face=(1.0, 2.0, 3.0, 4.0), state="tracking", mode="markers",
                    markers=[Marker(0, 5.0, 6.0, "brow_l_inner")]),
    ]
    summary = write_take_from_results(tmp_path / "t.frtake", results, fps=25.0, source="clip.mp4",
                                      width=320, height=240, start_us=1_000_000)
    assert summary["frames"] == 3
    with TakeReader(tmp_path / "t.frtake") as r:
        assert r.header.origin == "track" and r.header.fps == 25.0 and r.header.source == "clip.mp4"
        f0, f1, f2 = list(r.frames())
    assert [f.seq for f in (f0, f1, f2)] == [0, 1, 2]
    assert f1.t_cap == 1_000_000 + 40_000 and f1.t_send == f1.t_cap
    pl = POINT_NAMES.index("pupil_l")
    assert f0.points[pl] == pytest.approx((60.5, 50.25, 0.9, True))
    assert f0.points[POINT_NAMES.index("pupil_r")] is None  # NaN -> nil
    assert f0.points[POINT_NAMES.index("mouth_l")][2:] == (1.0, False)  # conf clamped, held flag kept
    assert f0.channels[CHANNEL_NAMES.index("mouth_open")] == 0.25
    assert f0.channels[CHANNEL_NAMES.index("head_roll")] is None
    assert f1.state == "face_lost" and f1.face is None and f1.conf == 0.0
    assert f2.mode == "markers" and f2.markers == [(0, 5.0, 6.0)]


def test_result_writer_takes_size_from_first_result(tmp_path: Path) -> None:
    summary = write_take_from_results(tmp_path / "s.frtake", actor_results(5, width=160, height=120),
                                      fps=30.0, source="synthetic")
    assert summary["frames"] == 5
    with TakeReader(tmp_path / "s.frtake") as r:
        assert (r.header.width, r.header.height) == (160, 120)
        frames = list(r.frames())
    assert all(f.state == "tracking" and f.size == (160, 120) for f in frames)
    assert all(p is not None for p in frames[0].points)
